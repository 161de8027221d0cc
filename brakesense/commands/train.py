"""``brakesense train``: simulate (or read) brakings, train the four per-wheel friction ANNs, export
ONNX.

    brakesense train [--scenario FILE ...] [--csv FILE ...] [--no-extra] [--vehicle FILE]
                     [--tire-map FILE] [--out PATH.onnx] [--report DIR] [--epochs N] [--seed S]

Defaults train the shipped model's design: the paper's training design (``training_set.toml``) plus
the extra runs of :func:`brakesense.training.dataset.extra_training_scenarios`, written to
``./friction_ann_<vehicle>.onnx`` (never into the installed package unless ``--out`` names that
path). ``--vehicle FILE`` simulates every run, extras included, on that car (the design's masses
scaled to its empty mass) and stamps the model with it (``brakesense.vehicle``,
``brakesense.vehicle_sha256``, ``brakesense.tire_sha256``); without it, the vehicle the scenario
files name. The command line is stored in the model's metadata (``brakesense.trained_by``) and in
the report. ``--csv`` alone trains on the recorded runs only; add ``--scenario training_set`` to mix
them with the simulated set (the extra runs are then included unless ``--no-extra``). Same data and
seed give bit-identical weights.

Shipped model rebuilt with: ``brakesense train --out
brakesense/data/models/friction_ann_c_class.onnx --report reports/training`` (about 70 s on 2 CPU
cores).
"""

from __future__ import annotations

import argparse
import logging
import shlex
from pathlib import Path

from brakesense.errors import ConfigError
from brakesense.filekind import check_kind
from brakesense.training.dataset import DEFAULT_TRAINING_SCENARIO
from brakesense.training.job import (
    DEFAULT_EPOCHS,
    DEFAULT_SEED,
    TrainJob,
    check_torch,
    default_out,
    display_path,
    run_training,
    scenarios_vehicle,
    shipped_model,
)
from brakesense.vehicle import (
    DEFAULT_VEHICLE,
    load_vehicle,
)

log = logging.getLogger("brakesense.train")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        action="append",
        metavar="FILE",
        help="scenario TOML (or shipped scenario name) to simulate for training; repeatable "
        "(default: training_set, the paper's Sec. 8.1 design)",
    )
    p.add_argument(
        "--csv",
        action="append",
        type=Path,
        metavar="FILE",
        help="recorded runs with ground truth (brakesense simulate --out x.csv, or your own export "
        "with the columns documented in brakesense.training.dataset); repeatable",
    )
    p.add_argument(
        "--no-extra",
        action="store_true",
        help="leave out the extra simulated runs (more mu levels/speeds/masses, mu steps, split "
        "mu)",
    )
    p.add_argument(
        "--vehicle",
        metavar="FILE",
        help="vehicle TOML (or shipped name) to simulate every run on, extras included, and to "
        "stamp into the model (default: the vehicle the scenario files name, else c_class)",
    )
    p.add_argument(
        "--tire-map",
        type=Path,
        default=None,
        metavar="FILE",
        help="the car's tire map for the features (default: the shipped map for the shipped tire, "
        "else one built from the vehicle's tire)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="ONNX model to write (default: ./friction_ann_<vehicle>.onnx; the shipped model is "
        "replaced only when its path is given here)",
    )
    p.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="DIR",
        help="write the training report here (loss curve, fit plots, summary.json, report.md)",
    )
    p.add_argument(
        "--epochs",
        type=int,
        default=DEFAULT_EPOCHS,
        help=f"training epochs (default {DEFAULT_EPOCHS})",
    )
    p.add_argument(
        "--seed", type=int, default=DEFAULT_SEED, help=f"random seed (default {DEFAULT_SEED})"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def command_line(args: argparse.Namespace) -> str:
    """The command as typed, rebuilt from the parsed arguments (options at their defaults left
    out)."""
    parts = ["brakesense", "train"]
    for sc in args.scenario or []:
        parts += ["--scenario", str(sc)]
    for c in args.csv or []:
        parts += ["--csv", str(c)]
    if args.no_extra:
        parts.append("--no-extra")
    if getattr(args, "vehicle", None) is not None:
        parts += ["--vehicle", str(args.vehicle)]
    if getattr(args, "tire_map", None) is not None:
        parts += ["--tire-map", str(args.tire_map)]
    if args.out is not None:
        parts += ["--out", str(args.out)]
    if args.report is not None:
        parts += ["--report", str(args.report)]
    if args.epochs != DEFAULT_EPOCHS:
        parts += ["--epochs", str(args.epochs)]
    if args.seed != DEFAULT_SEED:
        parts += ["--seed", str(args.seed)]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    check_torch()
    if args.epochs < 1:
        raise ConfigError(f"--epochs must be >= 1, got {args.epochs}")

    for c in args.csv or []:
        if not c.is_file():
            raise ConfigError(f"--csv {c}: no such file")
    if args.vehicle is not None:
        check_kind(args.vehicle, "vehicle", "--vehicle")
    for sc in args.scenario or []:
        if Path(sc).is_file():
            check_kind(sc, "scenario", "--scenario")
    scenarios = (
        args.scenario if args.scenario else ([] if args.csv else [DEFAULT_TRAINING_SCENARIO])
    )
    extra = not args.no_extra and not (args.csv and not args.scenario)
    vehicle = args.vehicle if args.vehicle is not None else scenarios_vehicle(scenarios)
    name = load_vehicle(vehicle if vehicle is not None else DEFAULT_VEHICLE).name
    out = args.out if args.out is not None else default_out(name)
    if out.suffix != ".onnx":
        raise ConfigError(f"--out {out}: the model file name must end in .onnx")
    if args.out is None:
        log.info(
            "no --out: writing %s (the shipped model is replaced only with --out %s)",
            out,
            display_path(shipped_model()),
        )
    run_training(
        TrainJob(
            scenarios=scenarios,
            csvs=list(args.csv or []),
            extra=extra,
            out=out,
            command=command_line(args),
            epochs=args.epochs,
            seed=args.seed,
            vehicle=vehicle,
            tire_map=args.tire_map,
            report=args.report,
            progress=not args.quiet,
        )
    )
    return 0
