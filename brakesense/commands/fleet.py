"""``brakesense fleet LOGS... --out DIR [--ray ADDRESS] [--config CFG] [--workers N] [--per-file]``.

Replays a fleet's logs as Ray tasks (extra ``fleet``: ``pip install 'brakesense[fleet]'``), each
through exactly ``brakesense replay``'s pipeline, and writes ``DIR/events.parquet`` (one row per
braking event) and ``DIR/files.parquet`` (one row per file). Rerunning skips files already done.
Exit 0 when every file gave estimates, 1 when one or more failed or had nothing to estimate from
(they are in files.parquet with the reason), 2 for bad arguments or an unreachable cluster.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
from pathlib import Path

from brakesense.commands.replay import expand_inputs
from brakesense.errors import ConfigError
from brakesense.fleet.batch import FleetOptions, run_fleet
from brakesense.io.logs import formats_text

log = logging.getLogger("brakesense.fleet")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "inputs",
        nargs="+",
        help=f"log files ({formats_text()}), folders (searched recursively) or "
        "quoted globs such as 'logs/**/*.mcap'",
    )
    p.add_argument(
        "--out", type=Path, required=True, help="output folder: the tables, the parts of each file"
    )
    p.add_argument(
        "--config", default="c_class_can", help="service configuration (name or TOML path)"
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        dest="ray_address",
        help="join a Ray cluster: auto (this node's), HOST:PORT or ray://HOST:PORT (default: start "
        "a local instance on this machine)",
    )
    p.add_argument(
        "--workers",
        type=int,
        help="files replayed at once (default: every CPU of this machine, or of the cluster)",
    )
    p.add_argument(
        "--per-file",
        action="store_true",
        help="also write what `brakesense replay` writes (MCAP, CSV) per file under DIR/files/",
    )
    p.add_argument("--json", action="store_true", help="print the per-file rows as JSON on stdout")


def expand(inputs: list[str]) -> list[Path]:
    """Files, folders (recursively) and globs -> the log files, each once (by real path), in a
    stable order."""
    seen: set[Path] = set()
    out = []
    for f in expand_inputs([Path(p) for p in inputs], recursive=True):
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            out.append(key)
    return out


def run(args: argparse.Namespace) -> int:
    missing = [m for m in ("ray", "pyarrow") if importlib.util.find_spec(m) is None]
    if missing:
        raise ConfigError(
            f"brakesense fleet needs {' and '.join(missing)}: pip install 'brakesense[fleet]'"
        )

    files = expand(args.inputs)
    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers must be >= 1")
    # paths as the driver sees them: every node gets the same absolute path (the README's shared
    # storage)
    config = str(Path(args.config).resolve()) if Path(args.config).is_file() else args.config
    opts = FleetOptions(
        out_dir=args.out.resolve(),
        config=config,
        ray_address=args.ray_address,
        workers=args.workers,
        per_file=args.per_file,
    )
    r = run_fleet(files, opts)
    data_h = sum(f.get("data_s") or 0.0 for f in r.files if not f.get("duplicate_of")) / 3600
    if args.json:
        print(json.dumps(r.files, indent=2, default=str))
    log.info(
        "fleet: %d files (%d replayed, %d done before), %.2f h of data, %d braking events, %.1f s "
        "(Ray start %.1f s)",
        len(r.files),
        r.replayed,
        r.skipped,
        data_h,
        len(r.events),
        r.wall_s,
        r.ray_start_s,
    )
    for p in r.outputs:
        log.info("wrote %s", p)
    if r.failed:  # each was said when it failed
        log.error(
            "%d of %d files gave no estimates (see files.parquet)", len(r.failed), len(r.files)
        )
        return 1
    return 0
