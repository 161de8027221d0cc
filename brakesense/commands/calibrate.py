"""``brakesense calibrate VEHICLE.toml [--tire FILE.tir] --out DIR``: everything brakesense needs
for one car."""

from __future__ import annotations

import argparse
from pathlib import Path

from brakesense.calibrate import DESIGNS, CalibrationRequest, calibrate, format_summary
from brakesense.errors import ConfigError
from brakesense.training.job import DEFAULT_EPOCHS, DEFAULT_SEED


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "vehicle", help="the car's vehicle TOML (format: brakesense/data/vehicles/c_class.toml)"
    )
    p.add_argument(
        "--tire",
        type=Path,
        default=None,
        metavar="FILE.tir",
        help="the car's PAC2002 tire file (default: the vehicle file's tire_file)",
    )
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="directory to write the calibration into",
    )
    p.add_argument(
        "--base-config",
        default=None,
        metavar="FILE",
        help="service configuration whose DBC and signal mapping to use (default: the shipped "
        "c_class_can)",
    )
    p.add_argument(
        "--epochs",
        type=int,
        default=DEFAULT_EPOCHS,
        help=f"training epochs (default {DEFAULT_EPOCHS})",
    )
    p.add_argument(
        "--seed", type=int, default=DEFAULT_SEED, help=f"training seed (default {DEFAULT_SEED})"
    )
    p.add_argument(
        "--design",
        choices=DESIGNS,
        default="full",
        help="training design: full (training_set + extra runs, ~320 runs) or tiny (4 short runs, "
        "for tests and a quick look; not for use in a car)",
    )
    p.add_argument(
        "--force", action="store_true", help="redo every step even if its inputs did not change"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    if args.epochs < 1:
        raise ConfigError(f"--epochs must be >= 1, got {args.epochs}")
    request = CalibrationRequest(
        vehicle=args.vehicle,
        out_dir=args.out,
        tire=args.tire,
        base_config=args.base_config,
        design=args.design,
        epochs=args.epochs,
        seed=args.seed,
        force=args.force,
        progress=not args.quiet,
    )
    print(format_summary(calibrate(request)))
    return 0
