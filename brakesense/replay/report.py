"""Replay report: PNG plots of what the estimator said (and the truth, where the file carries it) +
summary."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from brakesense.evaluation.metrics import frame_series
from brakesense.units import WHEELS

if TYPE_CHECKING:  # matplotlib itself is imported when a report is written (it is slow to load)
    from matplotlib.axes import Axes

COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def _series(decoded: list, name: str, keys: list[str]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """:func:`~brakesense.evaluation.metrics.frame_series` with the time in seconds (the plots')."""
    t_us, v = frame_series(decoded, name, keys)
    return t_us * 1e-6, v


def _shade(ax, t: np.ndarray, on: np.ndarray) -> None:
    """Shade where ``on`` (BrakeActive in the estimate frames: where the car braked; the accuracy
    is scored on the truth's commanded braking,
    :func:`brakesense.evaluation.metrics.run_braking_phase`)."""
    on = np.nan_to_num(on) > 0.5
    if not len(t) or not on.any():
        return
    edges = np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.85", zorder=0, lw=0)


def write_report(
    decoded: list, summary, truth, out_dir: Path, inputs: dict | None = None
) -> list[str]:
    """Writes overview.png and summary.md/json into ``out_dir``; returns the paths. ``inputs``: the
    log's own vehicle speed and master pressure (``t_s``, ``vx_mps``, ``p_Pa``), drawn where the
    file has them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(4, 1, figsize=(12, 12), sharex=True)
    t, v = _series(decoded, "BS_Mass", ["Mass", "MassValid", "BrakeActive", "V0"])
    for a in ax:
        _shade(a, t, v["BrakeActive"])
    dashed = " (dashed: truth)" if truth is not None else ""
    _plot_speed(ax[0], inputs, truth)
    _plot_mu(ax[1], decoded, truth, dashed)
    _plot_brake_force(ax[2], decoded, truth, dashed)
    _plot_mass(ax[3], t, v, truth)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(f"brakesense replay: {Path(summary.path).name}")
    fig.tight_layout()
    png = out_dir / "overview.png"
    fig.savefig(png, dpi=90)
    plt.close(fig)
    (out_dir / "summary.json").write_text(
        json.dumps(summary.as_dict(), indent=2, default=str) + "\n"
    )
    md = out_dir / "summary.md"
    md.write_text(summary_markdown(summary) + "\n![overview](overview.png)\n")
    return [str(png), str(md), str(out_dir / "summary.json")]


def _plot_speed(ax: Axes, inputs: dict | None, truth) -> None:
    """The log's own vehicle speed and master pressure, and the true speed."""
    if inputs is not None and len(inputs.get("t_s", ())):
        ax.plot(
            inputs["t_s"], inputs["vx_mps"] * 3.6, "b", lw=1, label="vehicle speed (log) [km/h]"
        )
        if np.isfinite(inputs["p_Pa"]).any():
            ax.plot(
                inputs["t_s"],
                inputs["p_Pa"] / 1e5,
                "m",
                lw=0.8,
                label="master pressure (log) [bar]",
            )
    if truth is not None:
        ax.plot(truth.t_s, truth.truth["vx_mps"] * 3.6, "k--", lw=1, label="speed (truth) [km/h]")
    ax.set_title("speed and brake (shaded: braking, BrakeActive)")
    if ax.get_legend_handles_labels()[0]:  # a log without speed and no truth: nothing to label
        ax.legend(fontsize=8, loc="upper right")


def _plot_mu(ax: Axes, decoded: list, truth, dashed: str) -> None:
    tm, vm = _series(
        decoded, "BS_Mu", [f"Mu_{w}" for w in WHEELS] + [f"MuValid_{w}" for w in WHEELS]
    )
    for i, w in enumerate(WHEELS):
        # only what the frames claim valid
        mu = np.where(vm[f"MuValid_{w}"] > 0.5, vm[f"Mu_{w}"], np.nan)
        ax.plot(tm, mu, color=COLORS[i], lw=1, label=f"mu {w}")
        if truth is not None:
            ax.plot(truth.t_s, truth.truth["mu"][:, i], "--", color=COLORS[i], lw=0.8)
    ax.set_ylim(0, 1.1)
    ax.set_title(f"road friction per wheel, valid estimates{dashed}")
    ax.legend(fontsize=8, ncol=4)


def _plot_brake_force(ax: Axes, decoded: list, truth, dashed: str) -> None:
    tf, vf = _series(decoded, "BS_BrakeForce", [f"Fx_{w}" for w in WHEELS])
    for i, w in enumerate(WHEELS):
        ax.plot(tf, vf[f"Fx_{w}"] * 1e-3, color=COLORS[i], lw=1, label=f"Fx {w}")
        if truth is not None:  # the brake force only: a drive force is not what is estimated
            ax.plot(
                truth.t_s,
                np.minimum(truth.truth["fx_N"][:, i], 0.0) * 1e-3,
                "--",
                color=COLORS[i],
                lw=0.6,
            )
    ax.set_title(f"brake force per wheel [kN]{dashed}")
    ax.legend(fontsize=8, ncol=4)


def _plot_mass(ax: Axes, t: np.ndarray, v: dict[str, np.ndarray], truth) -> None:
    """The mass measured from the struts, the nominal mass the frames carry otherwise, and the
    truth."""
    measured = v["MassValid"] > 0.5
    ax.plot(t, np.where(measured, v["Mass"], np.nan), "b", lw=1, label="estimate (from the struts)")
    if (~measured).any():
        ax.plot(
            t,
            np.where(measured, np.nan, v["Mass"]),
            color="0.5",
            ls=":",
            lw=1,
            label="nominal (not measured)",
        )
    if truth is not None:
        ax.plot(truth.t_s, truth.truth["mass_kg"], "k--", lw=1, label="truth")
    ax.set_title("vehicle mass [kg]")
    ax.legend(fontsize=8)
    ax.set_xlabel("data time [s]")


def _cell(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else str(v)


def summary_markdown(s) -> str:
    lines = [
        f"# Replay of {Path(s.path).name}",
        "",
        f"- {s.frames_in} frames in ({s.data_s} s of data) in {s.wall_s} s: {s.realtime_factor}x "
        "real time",
        f"- {s.frames_out} frames out; skipped input lines/records: {s.skipped}"
        + ("; the file is damaged (read up to the damage)" if s.damaged else ""),
    ]
    e = s.estimates
    if e.get("mass_kg") is not None:
        lines.append(f"- mass: {e['mass_kg']} kg (measured from the struts)")
    else:
        lines.append("- mass: not measured (the frames carry the configured nominal mass)")
    lines += ["", "| wheel | mu mean | mu min | mu max | peak Fx [N] |", "|---|---|---|---|---|"]
    for w in WHEELS:
        d = e.get(w, {})
        lines.append(
            f"| {w} | {_cell(d.get('mu_mean'))} | {_cell(d.get('mu_min'))} | "
            f"{_cell(d.get('mu_max'))} | "
            f"{_cell(d.get('fx_peak_N'))} |"
        )
    if s.accuracy:
        a = s.accuracy
        lines += ["", "Accuracy against the file's ground truth (braking phase):", ""]
        if "mass_error_pct" in a:
            after = _cell(a.get("mass_valid_after_s"))
            lines.append(f"- mass error {a['mass_error_pct']:+.2f} % (valid after {after} s)")
        lines += ["", "| wheel | Fx correlation | Fx NRMSE | mu MAE |", "|---|---|---|---|"]
        for w in WHEELS:
            d = a.get("wheels", {}).get(w, {})
            lines.append(
                f"| {w} | {_cell(d.get('fx_corr'))} | {_cell(d.get('fx_nrmse'))} | "
                f"{_cell(d.get('mu_mae'))} |"
            )
    return "\n".join(lines) + "\n"
