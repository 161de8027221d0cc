"""``brakesense commonroad-car N --out DIR``: a CommonRoad parameter set as a brakesense vehicle and
tire file.

Writes ``DIR/<name>.toml`` (with the empty car's ``s0_mm``) and ``DIR/<name>.tir`` from the
parameter set alone (:func:`brakesense.sim.commonroad.vehicle_file_text`,
:func:`~brakesense.sim.commonroad.tire_file_text`): what a user writes for their own car from its
data sheet, here for the car the CommonRoad plant simulates. The shipped
``brakesense/data/vehicles/commonroad_*.toml`` and ``data/tires/commonroad_*.tir`` are this
command's output (``brakesense commonroad-car 1 --out brakesense/data/vehicles --tire-dir
brakesense/data/tires``). Needs the optional plant extra (``pip install 'brakesense[plant]'``).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from brakesense.sim.commonroad import (
    PARAMETER_SETS,
    VEHICLE_NAMES,
    tire_file_text,
    vehicle_file_text,
)
from brakesense.sprung_body import empty_static_deflections
from brakesense.vehicle import load_vehicle


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "parameter_set",
        type=int,
        choices=sorted(PARAMETER_SETS),
        help="CommonRoad parameter set: "
        + ", ".join(f"{k} = {v}" for k, v in PARAMETER_SETS.items()),
    )
    p.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="folder for the vehicle file"
    )
    p.add_argument(
        "--tire-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder for the tire file (default: beside the vehicle file)",
    )


def run(args: argparse.Namespace) -> int:
    name = VEHICLE_NAMES[args.parameter_set]
    args.out.mkdir(parents=True, exist_ok=True)
    tire_dir = args.tire_dir or args.out
    tire_dir.mkdir(parents=True, exist_ok=True)
    (tire_dir / f"{name}.tir").write_text(tire_file_text(args.parameter_set))
    vehicle = args.out / f"{name}.toml"
    vehicle.write_text(vehicle_file_text(args.parameter_set))
    s0 = [round(float(v) * 1e3, 4) for v in empty_static_deflections(load_vehicle(vehicle))]
    text = re.sub(
        r"(?m)^s0_mm = .*$",
        "s0_mm = [" + ", ".join(f"{v:.4f}" for v in s0) + "]",
        vehicle.read_text(),
    )
    vehicle.write_text(text)
    print(f"wrote {vehicle} and {tire_dir / f'{name}.tir'}")
    return 0
