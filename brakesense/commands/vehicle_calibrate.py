"""``brakesense vehicle-calibrate VEHICLE.toml``: the empty car's static strut deflections s0.

Algorithm 1 subtracts s0, the deflection of the empty vehicle at rest; a car's factory calibration
records it. For a vehicle file, s0 follows from its masses, geometry and springs; this command
computes it and (with ``--write``) updates the file's ``s0_mm`` line.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from brakesense.errors import ConfigError
from brakesense.sprung_body import empty_static_deflections
from brakesense.vehicle import VEHICLE_DIR, load_vehicle


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "vehicle", nargs="?", default="c_class", help="vehicle TOML path or built-in name"
    )
    p.add_argument("--write", action="store_true", help="update the file's s0_mm line in place")


def run(args: argparse.Namespace) -> int:
    path = Path(args.vehicle) if Path(args.vehicle).suffix else VEHICLE_DIR / f"{args.vehicle}.toml"
    params = load_vehicle(path)
    s0_mm = [round(float(v) * 1e3, 4) for v in empty_static_deflections(params)]
    line = "s0_mm = [" + ", ".join(f"{v:.4f}" for v in s0_mm) + "]"
    print(line)
    if args.write:
        text = path.read_text()
        new, count = re.subn(r"(?m)^s0_mm\s*=.*$", line, text)
        if count != 1:
            raise ConfigError(
                f"{path}: expected exactly one 's0_mm = [...]' line to update, found {count}"
            )
        path.write_text(new)
    return 0
