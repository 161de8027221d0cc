"""Where the brake-force estimate loses on a plant: eq. 26 fed the truth in place of each estimate.

    .venv/bin/python tools/error_budget.py [--plant commonroad:1] SCENARIO ...

Per wheel over the braking phase, the correlation with the true force of: the estimator; eq. 26 with
the true mu, load and slip (how well the tire map represents the plant's tire); with the estimated
slip (what the slip estimate costs); with the estimated mu (what the friction networks cost). The
estimator is the plant's shipped calibration (``brakesense/data/calibrations``), or the shipped
C-class one on ``--plant sim``.
"""

from __future__ import annotations

import argparse

import numpy as np

from brakesense.estimation.brake_force import brake_forces
from brakesense.evaluation.evaluate import evaluate_run, make_estimator
from brakesense.evaluation.metrics import correlation
from brakesense.service.config import load_config
from brakesense.service.core import build_estimator
from brakesense.sim.plants import resolve_plants
from brakesense.sim.scenario import load_runs
from brakesense.units import WHEELS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", nargs="+")
    ap.add_argument("--plant", default="commonroad:1")
    args = ap.parse_args()
    plant = resolve_plants(args.plant)[0]
    for name in args.scenario:
        runs = load_runs(name, plant.vehicle_file)
        res = plant.simulate(runs)[0]
        est = (
            build_estimator(load_config(plant.calibration))
            if plant.calibration
            else make_estimator(res.spec.vehicle, res.spec.dt_s)
        )
        ev = evaluate_run(res, est, scenario=name, with_baseline=False)
        ph, tr, e = ev.phase, res.truth, ev.est
        print(f"{name} on {plant.description}")
        print("  wheel  estimator | true mu,Fz,slip | est slip | est mu | mu est / true")
        for i, w in enumerate(WHEELS):
            x, fz, sl, mu = tr["fx_N"][ph, i], tr["fz_N"][ph, i], tr["slip"][ph, i], tr["mu"][ph, i]
            m = est.tire_map
            print(
                f"  {w:<5}  {ev.metrics[w]['corr']:9.3f} | "
                f"{correlation(x, brake_forces(fz, sl, mu, m)):15.3f} | "
                f"{correlation(x, brake_forces(fz, e['slip'][ph, i], mu, m)):8.3f} | "
                f"{correlation(x, brake_forces(fz, sl, e['mu_used'][ph, i], m)):6.3f} | "
                f"{np.nanmean(e['mu'][ph, i]):.2f} / {mu.mean():.2f}"
            )


if __name__ == "__main__":
    main()
