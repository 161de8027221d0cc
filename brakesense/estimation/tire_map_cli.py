"""``brakesense tire-map [--tire FILE.tir] [--out PATH] [--fz N N ...]``: build the reference map FX0(Fz, slip).

The shipped map (brakesense/data/models/tire_map_c_class.npz) was built by ``brakesense tire-map`` with the
defaults. A map from your own tire data (e.g. a CarSim table) can be written as CSV; see tire_map.py.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from brakesense.estimation.tire_map import DEFAULT_FZ_CURVES_N, DEFAULT_MAP_PATH, TireMap, main_build
from brakesense.tire import TireFileError
from brakesense.vehicle import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tire", type=Path, help="PAC2002 .tir file (default: the shipped sedan tire)")
    p.add_argument("--out", type=Path, default=DEFAULT_MAP_PATH, help=f"map file, .npz or .csv (default {DEFAULT_MAP_PATH.name})")
    p.add_argument("--fz", type=float, nargs="+", default=list(DEFAULT_FZ_CURVES_N),
                   help="vertical loads of the reference curves [N] (at least 2)")


def run(args: argparse.Namespace) -> int:
    if len(args.fz) < 2 or sorted(args.fz) != args.fz or min(args.fz) <= 0:
        raise ConfigError("--fz needs at least two increasing positive loads in newtons, e.g. --fz 3187.16 4780.74")
    try:
        path = main_build(args.out, args.tire, tuple(args.fz))
    except TireFileError as exc:
        raise ConfigError(str(exc)) from exc
    tmap = TireMap.load(path)
    print(f"wrote {path}: {len(tmap.fz)} load curves {tmap.fz.min():.0f}..{tmap.fz.max():.0f} N, "
          f"{len(tmap.slip)} slip points 0..{tmap.slip.max():.2f}")
    return 0
