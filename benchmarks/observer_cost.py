"""What the friction observer costs per tick: the shipped estimator against the same with the
observer off and with it but without the yaw moment, on bench_estimator.py's synthetic drive, same
process, alternately (best of three by p99). Compare the rows of one run only: the machine is
shared.

    .venv/bin/python benchmarks/observer_cost.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_estimator import synthetic_samples, time_steps

from brakesense import __version__
from brakesense._core_build import core_kind
from brakesense.estimation import Estimator, EstimatorConfig
from brakesense.vehicle import load_vehicle

VARIANTS = (
    ("observer on (shipped)", {}),
    ("observer off", {"mu_observer_q_per_s": 0.0}),
    ("observer, no yaw moment", {"mu_yaw_rel_sigma": 0.0}),
    ("observer, yaw moment at the static stiffness", {"mu_yaw_braked_stiffness": False}),
    ("observer, rear wheels not measured by the fronts' track", {"mu_track_rel_sigma": 0.0}),
    ("observer, each ANN output its own measurement", {"mu_observer_ann_common_sigma": 0.0}),
)


def main() -> None:
    p = load_vehicle()
    samples = synthetic_samples(20000, p, np.random.default_rng(0))
    best: dict[str, tuple[float, float, float]] = {}
    for _ in range(3):
        for name, changes in VARIANTS:
            ns = (
                np.asarray(
                    time_steps(Estimator(p, EstimatorConfig(**changes)), samples, 1)[2], dtype=float
                )
                / 1e3
            )
            row = (float(np.percentile(ns, 50)), float(np.percentile(ns, 99)), float(ns.mean()))
            if name not in best or row[1] < best[name][1]:
                best[name] = row
    print(f"brakesense {__version__}, estimation core: {core_kind()}; Estimator.step, 19000 ticks")
    off = best["observer off"][2]
    for name, (p50, p99, mean) in best.items():
        print(
            f"  {name:56s} p50 {p50:6.1f} us  p99 {p99:6.1f} us  mean {mean:6.1f} us"
            f"  ({mean / off:.2f}x the mean off)"
        )


if __name__ == "__main__":
    main()
