"""``brakesense demo``: the whole product on one machine, no hardware."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from brakesense.errors import ConfigError
from brakesense.live.demo import DEFAULT_SCENARIO, run_demo


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out",
        type=Path,
        default=Path("brakesense-demo"),
        help="output directory (default ./brakesense-demo)",
    )
    p.add_argument(
        "--scenario",
        default=DEFAULT_SCENARIO,
        help=f"scenario name or file (default {DEFAULT_SCENARIO})",
    )
    p.add_argument(
        "--config", default="c_class_can", help="service configuration (default c_class_can)"
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="play the traffic in real time (default: as fast as possible)",
    )
    p.add_argument(
        "--speed", type=float, default=1.0, help="time scale with --realtime (2 = twice as fast)"
    )
    p.add_argument(
        "--friction-model", type=Path, help="friction ONNX model (default: the configuration's)"
    )
    p.add_argument("--quiet", action="store_true", help="no live monitor output")


def run(args: argparse.Namespace) -> int:
    if args.speed <= 0:
        raise ConfigError(f"--speed {args.speed}: must be > 0")
    res = run_demo(
        args.out,
        args.scenario,
        args.config,
        realtime=args.realtime,
        speed=args.speed,
        friction_model=args.friction_model,
        quiet=args.quiet,
    )
    print(res.summary)
    print()
    m = res.metrics
    print(
        f"{m['frames_in']} frames in, {m['frames_out']} out; {m['data_s']} s of data in "
        f"{m['wall_s']} s"
    )
    if "mass_error_pct" in m:
        print(
            f"mass {m['mass_kg']:.1f} kg (truth {m['mass_true_kg']:.1f}, "
            f"{m['mass_error_pct']:+.2f} %)"
        )
    for w, d in m.get("wheels", {}).items():
        parts = [f"{k} {v:.3f}" for k, v in d.items() if isinstance(v, float) and math.isfinite(v)]
        print(f"  {w}: " + ", ".join(parts))
    for p in res.recordings:
        print(f"recording: {p}")
    print(f"report:    {res.out_dir / 'report.png'}, {res.out_dir / 'report.md'}")
    return 0
