"""``brakesense tire-map [--tire FILE.tir | --vehicle FILE.toml] [--out PATH] [--fz N N ...]``: the
reference map FX0(Fz, slip).

Without ``--out`` the map goes to ``./tire_map_<vehicle or tire>.npz``: never into the installed
package. The shipped map was built with ``brakesense tire-map --out
brakesense/data/models/tire_map_c_class.npz`` (the shipped sedan tire, default loads). A map from
your own tire data (e.g. a CarSim table) can be written as CSV; see tire_map.py.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from brakesense.errors import ConfigError, TireFileError
from brakesense.estimation.tire_map import (
    DEFAULT_FZ_CURVES_N,
    DEFAULT_MAP_PATH,
    TireMap,
    fz_curves_for,
    main_build,
)
from brakesense.filekind import check_kind
from brakesense.tire import DEFAULT_TIR
from brakesense.vehicle import load_vehicle

log = logging.getLogger("brakesense.tire_map")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--tire",
        type=Path,
        help="PAC2002 .tir file (default: the vehicle's tire, else the shipped sedan tire)",
    )
    p.add_argument(
        "--vehicle", metavar="FILE", help="vehicle TOML (or shipped name) whose tire_file to map"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="map file, .npz or .csv (default ./tire_map_<vehicle>.npz; the shipped map "
        f"{DEFAULT_MAP_PATH.name} is replaced only when its path is given here)",
    )
    p.add_argument(
        "--fz",
        type=float,
        nargs="+",
        default=None,
        help="vertical loads of the reference curves [N] (at least 2; default: the shipped curves, "
        "extended for a heavier --vehicle as calibrate and train --vehicle do)",
    )


def resolve_tire(tire: Path | None, vehicle: str | None) -> tuple[Path, str]:
    """The .tir to map and the name for the default output file."""
    if tire is not None:
        check_kind(tire, "tire", "--tire")
    if vehicle is not None:
        check_kind(vehicle, "vehicle", "--vehicle")
        params = load_vehicle(vehicle)
        return (tire if tire is not None else params.tire_path()), params.name
    if tire is None:
        return DEFAULT_TIR, "c_class"
    return tire, tire.stem


def run(args: argparse.Namespace) -> int:
    tir, name = resolve_tire(args.tire, args.vehicle)
    if args.fz is None:  # the curves calibrate and train --vehicle extract features with
        args.fz = list(
            fz_curves_for(load_vehicle(args.vehicle)) if args.vehicle else DEFAULT_FZ_CURVES_N
        )
    if len(args.fz) < 2 or sorted(args.fz) != args.fz or min(args.fz) <= 0:
        raise ConfigError(
            "--fz needs at least two increasing positive loads in newtons, e.g. --fz 3187.16 "
            "4780.74"
        )
    out = args.out if args.out is not None else Path.cwd() / f"tire_map_{name}.npz"
    if args.out is None:
        log.info(
            "no --out: writing %s (the shipped map is replaced only with --out %s)",
            out,
            DEFAULT_MAP_PATH,
        )
    try:
        path = main_build(out, tir, tuple(args.fz))
    except TireFileError as exc:
        raise ConfigError(str(exc)) from exc
    tmap = TireMap.load(path)
    print(
        f"wrote {path}: {len(tmap.fz)} load curves {tmap.fz.min():.0f}..{tmap.fz.max():.0f} N, "
        f"{len(tmap.slip)} slip points 0..{tmap.slip.max():.2f}"
    )
    return 0
