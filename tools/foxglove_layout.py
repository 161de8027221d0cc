"""The shipped Foxglove layout of brakesense's channels, built with the Foxglove SDK's layout types.

    .venv/bin/python tools/foxglove_layout.py            # writes foxglove/brakesense.json

Import it in Foxglove (Layouts > Import from file) with a recording open or `brakesense serve
--foxglove 8765` connected: brake force, friction and wheel load per wheel, mass, the estimator's
mode, input faults and the service's state and bus health. Every path is checked against the
recording's JSON Schemas by tests/test_foxglove_live.py.
"""

from __future__ import annotations

from pathlib import Path

import foxglove.layouts as fl

OUT = Path(__file__).resolve().parent.parent / "foxglove" / "brakesense.json"
WHEELS = ("FL", "FR", "RL", "RR")
EST = "/brakesense/estimate"


def per_wheel(field: str, title: str) -> fl.PlotPanel:
    return fl.PlotPanel(
        title=title,
        config=fl.PlotConfig(
            show_legend=True,
            paths=[
                fl.PlotSeries(value=f"{EST}.{field}[{i}]", label=w, timestamp_method="logTime")
                for i, w in enumerate(WHEELS)
            ],
        ),
    )


def one(path: str, label: str, title: str) -> fl.PlotPanel:
    return fl.PlotPanel(
        title=title,
        config=fl.PlotConfig(
            show_legend=True,
            paths=[fl.PlotSeries(value=path, label=label, timestamp_method="logTime")],
        ),
    )


def layout() -> fl.Layout:
    def col(*panels):
        return fl.SplitContainer(
            direction="column", items=[fl.SplitItem(content=p) for p in panels]
        )

    left = col(
        per_wheel("fx_N", "brake force Fx [N] (< 0 braking)"),
        per_wheel("mu", "road friction mu"),
        per_wheel("fz_N", "wheel load Fz [N]"),
    )
    right = col(
        one(f"{EST}.mass_kg", "mass", "mass [kg]"),
        fl.StateTransitionsPanel(
            title="mode and faults",
            config=fl.StateTransitionsConfig(
                paths=[
                    # state: an enum in the protobuf records (Foxglove shows the mode names), the
                    # number in JSON
                    fl.StateTransitionsSeries(
                        value=f"{EST}.state", label="estimator mode", timestamp_method="logTime"
                    ),
                    fl.StateTransitionsSeries(
                        value=f"{EST}.input_faults",
                        label="input faults (bits)",
                        timestamp_method="logTime",
                    ),
                    fl.StateTransitionsSeries(
                        value="/brakesense/health.state",
                        label="service state",
                        timestamp_method="logTime",
                    ),
                    fl.StateTransitionsSeries(
                        value="/brakesense/health.bus_state",
                        label="bus",
                        timestamp_method="logTime",
                    ),
                ]
            ),
        ),
        fl.PlotPanel(
            title="bus health (counts)",
            config=fl.PlotConfig(
                show_legend=True,
                paths=[
                    fl.PlotSeries(
                        value="/brakesense/health.missed_frames",
                        label="missed frames",
                        timestamp_method="logTime",
                    ),
                    fl.PlotSeries(
                        value="/brakesense/health.foreign_frames",
                        label="foreign frames",
                        timestamp_method="logTime",
                    ),
                ],
            ),
        ),
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(content=left, proportion=2),
                fl.SplitItem(content=right, proportion=1),
            ],
        )
    )


def main() -> None:
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(layout().to_json() + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
