"""``brakesense recover DAMAGED.mcap [--out FIXED.mcap]``: a damaged MCAP rewritten valid."""

from __future__ import annotations

import argparse
from pathlib import Path

from brakesense.errors import ConfigError
from brakesense.replay.recover import recover


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", type=Path, help="damaged MCAP file")
    p.add_argument("--out", type=Path, help="output file (default: INPUT.recovered.mcap)")


def run(args: argparse.Namespace) -> int:
    src: Path = args.input
    if not src.is_file():
        raise ConfigError(f"{src}: no such file; give the damaged .mcap to recover")
    with src.open("rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise ConfigError(f"{src}: not an MCAP file (bad magic); nothing to recover")
    dst: Path = args.out or src.with_suffix(".recovered.mcap")
    if dst.resolve() == src.resolve():
        raise ConfigError("--out must differ from the input file")
    c = recover(src, dst)
    state = f"damaged ({c['error']})" if c["damaged"] else "intact"
    print(f"{src}: {state}; wrote {dst} with {c['messages']} messages on {c['channels']} channels")
    return 0
