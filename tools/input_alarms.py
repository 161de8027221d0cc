"""False alarms of the input checks: every shipped evaluation scenario, on each plant, 1 kHz and CAN
frames.

    .venv/bin/python tools/input_alarms.py [--plant sim] [--plant commonroad:1] [SCENARIO ...]

Prints, per run, the share of ticks on which an input check
(``brakesense.estimation.signal_checks``) or the per-wheel plausibility found the inputs
implausible, and which checks fired. On clean simulated runs every figure should be 0: anything else
is a false alarm (the thresholds in docs/failure-modes.md).
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from brakesense.estimation.pipeline import WheelFlag
from brakesense.estimation.signal_checks import fault_names


def _one(plant_name: str, scenario: str) -> list[str]:
    from brakesense.evaluation.evaluate import evaluate_run, make_estimator
    from brakesense.service.config import load_config
    from brakesense.service.core import build_estimator
    from brakesense.sim.plants import resolve_plants
    from brakesense.sim.scenario import load_runs

    plant = resolve_plants(plant_name)[0]
    cfg = load_config(plant.calibration) if plant.calibration else load_config()
    lines = []
    for res in plant.simulate(load_runs(scenario, plant.vehicle_file)):
        est = (
            build_estimator(cfg)
            if plant.calibration
            else make_estimator(res.spec.vehicle, res.spec.dt_s)
        )
        ev = evaluate_run(
            res, est, scenario=scenario, with_baseline=False, via_can=True, can_config=cfg
        )
        for path, e in (("1 kHz", ev.est), ("CAN", ev.can.est if ev.can is not None else None)):
            if e is None:
                continue
            f = np.asarray(e["input_faults"], dtype=np.int64)
            bad_wheel = int(WheelFlag.WHEEL_SPEED_IMPLAUSIBLE | WheelFlag.DEFLECTION_IMPLAUSIBLE)
            wheel = (np.asarray(e["wheel_flags"]) & bad_wheel).any(axis=1)
            any_bad = (f != 0) | wheel
            mask = int(np.bitwise_or.reduce(f)) if len(f) else 0
            names = fault_names(mask) + (["wheel plausibility"] if wheel.any() else [])
            first = (
                f"first at {float(np.asarray(e['t_s'])[np.argmax(any_bad)]):.3f} s"
                if any_bad.any()
                else ""
            )
            lines.append(
                f"{plant_name:<14} {res.spec.name:<34} {path:<5} {100 * any_bad.mean():6.2f} % "
                f"{','.join(names)} {first}"
            )
    return lines


def main() -> None:
    from brakesense.evaluation.evaluate import default_scenarios

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", nargs="*")
    ap.add_argument("--plant", action="append")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    plants = args.plant or ["sim", "commonroad:1", "commonroad:3"]
    scenarios = args.scenario or default_scenarios()
    with ProcessPoolExecutor(args.jobs) as pool:
        jobs = [(p, s) for p in plants for s in scenarios]
        for lines in pool.map(_one, [p for p, _ in jobs], [s for _, s in jobs]):
            for line in lines:
                print(line, flush=True)


if __name__ == "__main__":
    main()
