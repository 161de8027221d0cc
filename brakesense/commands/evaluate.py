"""``brakesense evaluate``: run the paper's validation scenarios (and unseen ones) through the
estimator.

    brakesense evaluate [--scenario FILE ...] [--plant sim|commonroad[:N]] [--config FILE]
                        [--json] [--plots DIR] [--model PATH] [--tire-map PATH] [--paper]
                        [--no-baseline] [--no-can] [--can-cycle MESSAGE=MS ...]

Prints the brake-force table (correlation eq. 29 and NRMSE per scenario and wheel, next to the
paper's Tables 2-3 and the wheel-dynamics-observer baseline), the mass table and the targets;
``--json`` prints the same numbers as ``{scenario: {wheel: {metric: value}, "vehicle": {...}}}``
instead. Each run is scored twice: fed the simulator's 1 kHz sensor signals (the paper's setting),
and through the CAN frames a car would send (the shipped DBC's messages at their cycle times,
through the service core: ``CAN`` and ``ceil`` columns; ``--no-can`` skips it). ``--paper`` scores
the paper's estimators without brakesense's additions (``EstimatorConfig.paper()``: no filters, load
dynamics, corner loads or force balance) instead of brakesense's defaults, to show what each adds.

``--plant`` picks the vehicle model the scenarios run on (:mod:`brakesense.sim.plants`): ``sim``
(default, brakesense's own simulator) or ``commonroad:N``, the CommonRoad multi-body model with
parameter set N (1: Ford Escort, 3: VW Vanagon), an independent plant standing in for a real car;
``commonroad`` alone runs both, each with the calibration shipped for it. ``--config`` evaluates the
estimator a service configuration describes (vehicle, friction model, tire map, [estimator]; its DBC
on the CAN path), e.g. the ``brakesense.toml`` that ``brakesense calibrate`` writes. With several
plants, ``--json`` prints ``{plant: {scenario: ...}}``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

from brakesense.errors import ConfigError, FrictionModelError, TireMapError
from brakesense.estimation import EstimatorConfig
from brakesense.evaluation.evaluate import (
    default_scenarios,
    evaluate,
    format_plant_summary,
    format_table,
    to_json,
)
from brakesense.evaluation.plots import write_plots
from brakesense.service.config import load_config
from brakesense.sim.plants import resolve_plants

log = logging.getLogger("brakesense.evaluate")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        action="append",
        metavar="FILE",
        help="scenario TOML or shipped scenario name; repeatable (default: the paper's Figs. 12-16 "
        "scenarios, every shipped eval_*.toml and patch_front_before_rear)",
    )
    p.add_argument(
        "--plant",
        action="append",
        metavar="PLANT",
        help="vehicle model to run the scenarios on: sim (brakesense's simulator, default), "
        "commonroad:1 (Ford Escort), commonroad:3 (VW Vanagon), or commonroad (both; needs the "
        "plant extra); repeatable: --plant sim --plant commonroad prints every plant's tables "
        "and a summary side by side",
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="service configuration whose estimator to evaluate (vehicle, friction model, tire "
        "map; its DBC on the CAN path), e.g. DIR/brakesense.toml from `brakesense calibrate` "
        "(default: the shipped C-class estimator on sim, each CommonRoad car's shipped calibration "
        "there)",
    )
    p.add_argument(
        "--json", action="store_true", help="print the metrics as JSON instead of the tables"
    )
    p.add_argument(
        "--plots", type=Path, metavar="DIR", help="write figures like the paper's Figs. 12-16 here"
    )
    p.add_argument("--model", type=Path, help="friction ONNX model (default: the shipped one)")
    p.add_argument(
        "--tire-map", type=Path, help="tire map FX0 (.npz or .csv; default: the shipped one)"
    )
    p.add_argument("--no-baseline", action="store_true", help="skip the wheel-dynamics observer")
    p.add_argument(
        "--no-can",
        action="store_true",
        help="skip the CAN path (the runs' DBC frames at their cycle times through the service "
        "core)",
    )
    p.add_argument(
        "--can-cycle",
        action="append",
        metavar="MESSAGE=MS",
        default=[],
        help="send this input message every MS milliseconds on the CAN path instead of its DBC "
        "cycle time, e.g. ESC_WheelSpeeds=5; repeatable",
    )
    p.add_argument(
        "--sensor-seed",
        type=int,
        metavar="N",
        help="draw the sensor noise of every run from seed N instead of the scenario's (the same "
        "manoeuvres with another noise draw)",
    )
    p.add_argument(
        "--paper",
        action="store_true",
        help="the paper's estimators without brakesense's filters, load dynamics, corner loads and "
        "force balance (EstimatorConfig.paper())",
    )


def _cycles(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, ms = item.partition("=")
        try:
            v = float(ms)
        except ValueError:
            v = math.nan
        if not sep or not name or not (v > 0 and math.isfinite(v)):
            raise ConfigError(
                f"--can-cycle {item!r}: expected MESSAGE=MS with a positive cycle time in ms, "
                f"e.g. --can-cycle ESC_WheelSpeeds=5"
            )
        out[name] = v
    return out


def run(args: argparse.Namespace) -> int:
    cycles = _checked_arguments(args)
    scenarios = args.scenario or default_scenarios()
    user_cfg = _load_config(args.config, "--config") if args.config else None
    plants = _plants(args.plant or ["sim"], user_cfg)
    by_plant = {}
    for plant in plants:
        cfg = user_cfg
        if cfg is None and plant.calibration is not None:
            cfg = _load_config(plant.calibration, f"the calibration shipped for {plant.name}")
        if cfg is not None:
            cfg = _override(cfg, args)
        evals = _evaluate_plant(args, scenarios, plant, cfg, cycles)
        by_plant[plant.name] = evals
        if not args.json:
            # the plant and estimator are named only where they are not the one default
            if len(plants) > 1 or plant.name != "sim" or cfg is not None:
                print(
                    f"== plant: {plant.description}; estimator: "
                    f"{cfg.source if cfg is not None else 'shipped C-class defaults'}"
                )
            print(_table(evals, args.paper))
    if len(by_plant) > 1 and not args.json:
        print(format_plant_summary(by_plant))
    if args.json:
        _print_json(by_plant)
    evals = [ev for evs in by_plant.values() for ev in evs]
    if args.plots is not None:
        files = write_plots(evals, args.plots)
        log.info("wrote %d figure(s) to %s", len(files), args.plots)
    return 0


def _checked_arguments(args: argparse.Namespace) -> dict[str, float]:
    """Reject bad --model, --tire-map, --can-cycle and --sensor-seed before anything is simulated;
    returns the --can-cycle times (ms per message)."""
    for flag, path in (("--model", args.model), ("--tire-map", args.tire_map)):
        if path is not None and not path.is_file():
            raise ConfigError(f"{flag} {path}: no such file")
    cycles = _cycles(args.can_cycle)
    if args.sensor_seed is not None and args.sensor_seed < 0:
        raise ConfigError(
            f"--sensor-seed {args.sensor_seed}: a noise seed is a non-negative integer"
        )
    return cycles


def _plants(specs: list[str], user_cfg) -> list:
    """The plants the --plant options name, each once, in the order named."""
    vehicle = user_cfg.vehicle.name if user_cfg is not None else None
    return list({pl.name: pl for spec in specs for pl in resolve_plants(spec, vehicle)}.values())


def _evaluate_plant(
    args: argparse.Namespace, scenarios: list, plant, cfg, cycles: dict[str, float]
) -> list:
    """The scenarios evaluated on ``plant`` with the estimator of ``cfg`` (None: the shipped
    defaults); a friction model or tire map that does not load is the user's error."""
    try:
        return evaluate(
            scenarios,
            model_path=args.model,
            tire_map_path=args.tire_map,
            with_baseline=not args.no_baseline,
            config=EstimatorConfig.paper() if args.paper else None,
            via_can=not args.no_can,
            can_cycles_ms=cycles,
            sensor_seed=args.sensor_seed,
            progress=not args.json,
            plant=plant,
            service_config=cfg,
        )
    except (FrictionModelError, TireMapError) as exc:
        raise ConfigError(str(exc)) from exc


def _table(evals: list, paper: bool) -> str:
    if paper:
        return format_table(
            evals,
            "the paper's estimators without brakesense's additions (EstimatorConfig.paper())",
        )
    return format_table(evals)


def _print_json(by_plant: dict[str, list]) -> None:
    """The metrics as JSON on stdout: ``{plant: {scenario: ...}}`` with several plants, else
    that one plant's ``{scenario: ...}``."""
    doc = (
        {name: to_json(ev) for name, ev in by_plant.items()}
        if len(by_plant) > 1
        else to_json(next(iter(by_plant.values())))
    )
    json.dump(doc, sys.stdout, indent=2, sort_keys=False, allow_nan=False)
    sys.stdout.write("\n")


def _load_config(path, what: str):
    if not Path(path).is_file():
        raise ConfigError(
            f"{what}: {path}: no such file; `brakesense calibrate VEHICLE.toml --out DIR` writes "
            f"DIR/brakesense.toml"
        )
    return load_config(path)


def _override(cfg, args: argparse.Namespace):
    """The configuration with the command line's --model, --tire-map and --paper applied."""
    changes = {}
    if args.model is not None:
        changes["friction_model"] = args.model
    if args.tire_map is not None:
        changes["tire_map"] = args.tire_map
    if args.paper:
        changes["method"] = "paper"
    return cfg.with_(**changes) if changes else cfg
