"""Regenerate the golden replay (tests/data/golden/): a shipped scenario's CAN log, and the estimate
frames and 10 ms estimates the service gives for it today. tests/test_golden.py replays the log and
fails on any change.

    .venv/bin/python tools/golden.py   # after an intended change of the estimates, reason in git

Regenerate only for a change that is meant to move estimates (a retrained model, a new filter),
never to make the test pass: its diff is the record of what moved.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from brakesense.io.logs import write_frames
from brakesense.service.config import load_config
from brakesense.service.core import ServiceCore
from brakesense.sim.engine import simulate
from brakesense.sim.scenario import load_scenario
from brakesense.sim.traffic import frames_for_results

SCENARIO = "fig16_split_mu_03_05"  # split mu, ABS on every wheel, a stop and the mass at rest
OUT = ROOT / "tests" / "data" / "golden"
CONFIG = "c_class_can"
EVERY_US = 10_000
FIELDS = ("mass_kg", "mu", "mu_used", "fx_N", "fz_N", "slip")  # floats: [n] or [n, 4]
CODES = ("state", "input_faults", "wheel_flags")  # integers


def replay(frames, cfg):
    """(sent frames, {field: array} of the estimate every EVERY_US) of ``frames`` through a fresh
    core."""
    rows: dict[str, list] = {k: [] for k in ("t_us", *FIELDS, *CODES, "mu_valid", "fx_valid")}

    def sink(t_us, _s, e):
        if t_us % EVERY_US == 0:
            rows["t_us"].append(t_us)
            for k in (*FIELDS, *CODES, "mu_valid", "fx_valid"):
                v = getattr(e, k)
                rows[k].append(v.copy() if isinstance(v, np.ndarray) else v)

    core = ServiceCore(cfg, tick_sink=sink)
    out: list = []
    for f in frames:
        core.process(f, out)
    return out, {k: np.asarray(v) for k, v in rows.items()}


def _write_log(path: Path, frames) -> None:
    """A candump .log.gz whose bytes depend on the frames only (brakesense.io.logs writes gzip
    without a time): a regeneration that moves nothing leaves no diff."""
    write_frames(path, frames)


def main() -> None:
    cfg = load_config(CONFIG)
    frames = frames_for_results(simulate(load_scenario(SCENARIO)), cfg)
    OUT.mkdir(parents=True, exist_ok=True)
    _write_log(OUT / "input.log.gz", frames)
    from brakesense.io.logs import read_frames

    # from the file as stored, as the test reads it
    sent, est = replay(read_frames(OUT / "input.log.gz"), cfg)
    _write_log(OUT / "expected_tx.log.gz", sent)
    np.savez_compressed(OUT / "expected_estimates.npz", **est)
    print(
        f"{SCENARIO}: {len(frames)} frames in, {len(sent)} out, {len(est['t_us'])} estimate rows "
        f"-> {OUT}"
    )


if __name__ == "__main__":
    main()
