"""Write and read simulated runs: CSV (one row per sample) and MCAP (JSON messages Foxglove can
plot).

CSV columns (SI units, wheel signals suffixed ``_fl _fr _rl _rr``)::

    run, t_s,
    vx_mps, ax_mps2, ay_mps2, yaw_rate_radps, swa_rad, omega_radps_*, p_master_Pa, p_wheel_Pa_*,
    defl_m_*, true_vx_mps, true_ax_mps2, true_ay_mps2, true_fx_N_*, true_fy_N_*, true_fz_N_*,
    true_mu_*, true_slip_*, true_kappa_*, true_x_m, true_abs_active_*, true_mass_kg, true_p_cmd_Pa

The first group is what an ESC would report (the sensors, with the scenario's noise); ``true_*`` is
ground truth. A user's own CarSim-style export with these columns (at any fixed sample rate) can be
read back by ``read_csv`` and used for training and evaluation.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from brakesense.errors import ConfigError
from brakesense.io.mcap_log import McapFrameWriter
from brakesense.io.recorder import DBC_MEDIA_TYPE
from brakesense.service.codec import DBC_DIR
from brakesense.sim.engine import RunResult
from brakesense.sim.traffic import frames_for_results

SUFFIX = ("fl", "fr", "rl", "rr")


def _columns(groups: dict[str, np.ndarray], prefix: str) -> list[tuple[str, np.ndarray]]:
    cols = []
    for name, arr in groups.items():
        if arr.ndim == 2:
            cols += [(f"{prefix}{name}_{s}", arr[:, j]) for j, s in enumerate(SUFFIX)]
        else:
            cols.append((f"{prefix}{name}", arr))
    return cols


def write_csv(results: list[RunResult], path: str | Path) -> None:
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        header_written = False
        for i, r in enumerate(results):
            cols = [("t_s", r.t_s)] + _columns(r.sensors, "") + _columns(r.truth, "true_")
            if not header_written:
                w.writerow(["run"] + [c for c, _ in cols])
                header_written = True
            table = np.column_stack(
                [np.full(r.n, i)] + [np.asarray(a, dtype=float) for _, a in cols]
            )
            fmt = ["%d", "%.4f"] + ["%.7g"] * (len(cols) - 1)
            np.savetxt(fh, table, delimiter=",", fmt=fmt)


def read_csv(path: str | Path) -> list[dict[str, np.ndarray]]:
    """Read a CSV in the format above into one dict per run (wheel columns regrouped into [T,
    4])."""
    path = Path(path)
    try:
        with path.open() as fh:
            header = next(csv.reader(fh))
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, StopIteration, ValueError) as exc:
        raise ConfigError(
            f"{path}: cannot read as a brakesense CSV ({exc}); write one with "
            "`brakesense simulate SCENARIO --out run.csv`"
        ) from exc
    if "run" not in header or "t_s" not in header:
        raise ConfigError(
            f"{path}: missing 'run'/'t_s' columns; see brakesense.sim.io for the format"
        )
    col = {name: data[:, i] for i, name in enumerate(header)}
    runs = []
    for run_id in np.unique(col["run"]):
        sel = col["run"] == run_id
        out: dict[str, np.ndarray] = {}
        for name in header:
            if name == "run":
                continue
            base, _, suffix = name.rpartition("_")
            if suffix in SUFFIX:
                if base not in out:
                    out[base] = np.column_stack([col[f"{base}_{s}"][sel] for s in SUFFIX])
            else:
                out[name] = col[name][sel]
        runs.append(out)
    return runs


def _schema(fields: dict[str, np.ndarray]) -> dict:
    props = {"run": {"type": "integer"}, "t_s": {"type": "number"}}
    for name, arr in fields.items():
        props[name] = (
            {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}
            if arr.ndim == 2
            else {"type": "number"}
        )
    return {"type": "object", "properties": props}


def write_mcap(results: list[RunResult], path: str | Path) -> None:
    """The runs' CAN sensor frames on ``/can/rx`` (as the service records them, so ``brakesense
    replay`` reads the file like a recording), plus one ``/sim/sensors`` and one ``/sim/truth`` JSON
    message per sample, all stamped with data time. Runs follow each other on the bus
    ``traffic.RUN_GAP_S`` apart."""
    dbc = DBC_DIR / "brakesense.dbc"  # the frames' DBC travels with them
    writer = McapFrameWriter(path, attachments=((dbc.name, DBC_MEDIA_TYPE, dbc.read_bytes()),))
    try:
        for f in frames_for_results(results):
            writer.write(f)
        channels = {
            key: writer.add_json_channel(
                topic, {"title": f"brakesense.{key}", **_schema(getattr(results[0], key))}
            )
            for topic, key in (("/sim/sensors", "sensors"), ("/sim/truth", "truth"))
        }
        for i, r in enumerate(results):
            writer.add_metadata(
                f"run{i}",
                {
                    "name": r.spec.name,
                    "mass_kg": str(r.spec.mass_kg),
                    "vehicle": r.spec.vehicle.name,
                },
            )
            _write_samples(writer, channels, i, r)
    finally:
        writer.close()


def _write_samples(writer, channels: dict[str, int], i: int, r: RunResult) -> None:
    lists = {
        key: {k: np.asarray(v, dtype=float).tolist() for k, v in getattr(r, key).items()}
        for key in channels
    }
    for k, t in enumerate(r.t_s.tolist()):
        stamp = int(round(t * 1e9))
        for key, cid in channels.items():
            msg = {"run": i, "t_s": t}
            msg.update({name: vals[k] for name, vals in lists[key].items()})
            writer.write_json(cid, stamp, msg)
