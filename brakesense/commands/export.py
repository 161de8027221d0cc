"""``brakesense export REC.mcap --to OUT.blf``: a recording's CAN frames for the tools CAN users
have."""

from __future__ import annotations

import argparse
from pathlib import Path

from brakesense.errors import ConfigError
from brakesense.io.logs import GZIPPED, WRITABLE
from brakesense.replay.export import export, export_signals, log


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "recording", type=Path, help="an MCAP written by serve, replay, demo or simulate"
    )
    p.add_argument(
        "--to",
        type=Path,
        metavar="OUT",
        help=f"output log; format by suffix: {', '.join(WRITABLE)} (and .gz of "
        f"{', '.join(GZIPPED)})",
    )
    p.add_argument(
        "--signals",
        type=Path,
        metavar="OUT.csv|OUT.parquet",
        help="the frames' decoded signals as CSV or Parquet (t_s, dir, id, message, signal, "
        "value), decoded with the DBC attached to the recording (or --dbc); Parquet needs pyarrow",
    )
    p.add_argument(
        "--dbc", type=Path, help="DBC for --signals instead of the recording's attached one"
    )
    p.add_argument(
        "--only", choices=("rx", "tx"), help="only the received (rx) or only the sent (tx) frames"
    )
    p.add_argument("--channel", help="channel name to write (default: the recording's, else can0)")


def run(args: argparse.Namespace) -> int:
    kinds = (args.only,) if args.only else ("rx", "tx")
    if args.to is None and args.signals is None:
        raise ConfigError(
            "export needs --to OUT (frames as a log) and/or --signals OUT.csv|OUT.parquet (decoded "
            "signals)"
        )
    if args.to is not None:
        n = export(args.recording, args.to, kinds, args.channel)
        log.info("wrote %d frames to %s", n, args.to)
    if args.signals is not None:
        n = export_signals(args.recording, args.signals, kinds, args.dbc)
        log.info("wrote %d signal values to %s", n, args.signals)
    return 0
