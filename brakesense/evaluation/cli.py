"""``brakesense evaluate``: run the paper's validation scenarios (and unseen ones) through the estimator.

    brakesense evaluate [--scenario FILE ...] [--json] [--plots DIR] [--model PATH] [--tire-map PATH] [--paper]
                        [--no-baseline] [--no-can] [--can-cycle MESSAGE=MS ...]

Prints the brake-force table (correlation eq. 29 and NRMSE per scenario and wheel, next to the paper's
Tables 2-3 and the wheel-dynamics-observer baseline), the mass table and the targets; ``--json`` prints the
same numbers as ``{scenario: {wheel: {metric: value}, "vehicle": {...}}}`` instead. Each run is scored twice: fed
the simulator's 1 kHz sensor signals (the paper's setting), and through the CAN frames a car would send (the
shipped DBC's messages at their cycle times, through the service core: ``CAN`` and ``ceil`` columns;
``--no-can`` skips it). ``--paper`` scores the
paper's estimators without brakesense's additions (``EstimatorConfig.paper()``: no filters, load dynamics, corner loads or force balance)
instead of brakesense's defaults, to show what each adds.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

from brakesense.vehicle import ConfigError

log = logging.getLogger("brakesense.evaluate")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", action="append", metavar="FILE",
                   help="scenario TOML or shipped scenario name; repeatable (default: the paper's Figs. 12-16 "
                        "scenarios, every shipped eval_*.toml and patch_front_before_rear)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON instead of the tables")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write figures like the paper's Figs. 12-16 here")
    p.add_argument("--model", type=Path, help="friction ONNX model (default: the shipped one)")
    p.add_argument("--tire-map", type=Path, help="tire map FX0 (.npz or .csv; default: the shipped one)")
    p.add_argument("--no-baseline", action="store_true", help="skip the wheel-dynamics observer")
    p.add_argument("--no-can", action="store_true",
                   help="skip the CAN path (the runs' DBC frames at their cycle times through the service core)")
    p.add_argument("--can-cycle", action="append", metavar="MESSAGE=MS", default=[],
                   help="send this input message every MS milliseconds on the CAN path instead of its DBC cycle "
                        "time, e.g. ESC_WheelSpeeds=5; repeatable")
    p.add_argument("--sensor-seed", type=int, metavar="N",
                   help="draw the sensor noise of every run from seed N instead of the scenario's (the same "
                        "manoeuvres with another noise draw)")
    p.add_argument("--paper", action="store_true",
                   help="the paper's estimators without brakesense's filters, load dynamics, corner loads and "
                        "force balance (EstimatorConfig.paper())")


def _cycles(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, ms = item.partition("=")
        try:
            v = float(ms)
        except ValueError:
            v = math.nan
        if not sep or not name or not (v > 0 and math.isfinite(v)):
            raise ConfigError(f"--can-cycle {item!r}: expected MESSAGE=MS with a positive cycle time in ms, "
                              f"e.g. --can-cycle ESC_WheelSpeeds=5")
        out[name] = v
    return out


def run(args: argparse.Namespace) -> int:
    from brakesense.estimation import EstimatorConfig, FrictionModelError, TireMapError
    from brakesense.evaluation.evaluate import default_scenarios, evaluate, format_table, to_json

    for flag, path in (("--model", args.model), ("--tire-map", args.tire_map)):
        if path is not None and not path.is_file():
            raise ConfigError(f"{flag} {path}: no such file")
    cycles = _cycles(args.can_cycle)
    if args.sensor_seed is not None and args.sensor_seed < 0:
        raise ConfigError(f"--sensor-seed {args.sensor_seed}: a noise seed is a non-negative integer")
    scenarios = args.scenario or default_scenarios()
    try:
        evals = evaluate(scenarios, model_path=args.model, tire_map_path=args.tire_map,
                         with_baseline=not args.no_baseline, config=EstimatorConfig.paper() if args.paper else None,
                         via_can=not args.no_can, can_cycles_ms=cycles, sensor_seed=args.sensor_seed)
    except (FrictionModelError, TireMapError) as exc:
        raise ConfigError(str(exc)) from exc
    if args.json:
        json.dump(to_json(evals), sys.stdout, indent=2, sort_keys=False, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(format_table(evals, "the paper's estimators without brakesense's additions (EstimatorConfig.paper())") if args.paper
              else format_table(evals))
    if args.plots is not None:
        from brakesense.evaluation.plots import write_plots

        files = write_plots(evals, args.plots)
        log.info("wrote %d figure(s) to %s", len(files), args.plots)
    return 0
