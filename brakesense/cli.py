"""``brakesense <command>``: one entry point; each command's module is imported only when it runs,
so ``serve`` starts without the simulator's, plotting's or training's imports."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys
from importlib.metadata import PackageNotFoundError, version

from brakesense._core_build import core_kind
from brakesense.errors import USER_ERRORS

# command -> help; each command's module is brakesense.commands.<command, "-" as "_"> with
# add_arguments(parser) and run(args) -> int
COMMANDS: dict[str, str] = {
    "simulate": "simulate a scenario file: sensors + ground truth to CSV/MCAP, plot",
    "vehicle-calibrate": "compute a vehicle file's empty static deflections s0",
    "tire-map": "build the reference tire-force map FX0(Fz, slip)",
    "train": "train the per-wheel friction ANNs and export ONNX",
    "calibrate": "calibrate for your own car: s0, tire map, friction ANNs, service config",
    "commonroad-car": "write a CommonRoad parameter set as a brakesense vehicle and tire file "
    "(plant extra)",
    "evaluate": "run the paper's validation scenarios and print Tables 2/3",
    "serve": "run the live CAN estimation service",
    "monitor": "show brakesense estimate frames live",
    "demo": "run the service on a simulated in-process bus (no hardware)",
    "replay": "replay candump/MCAP/... logs through the estimator",
    "fleet": "replay a fleet's logs on Ray into a Parquet table of every braking",
    "recover": "rewrite a damaged MCAP into a valid one",
    "export": "write a recording's CAN frames as BLF, ASC, MF4, candump, CSV, TRC",
}


def command_module(name: str) -> str:
    return "brakesense.commands." + name.replace("-", "_")


def _version() -> str:
    try:
        return version("brakesense")
    except PackageNotFoundError:  # a source tree run without installing
        return "unknown (not installed)"


class _Version(argparse.Action):
    """``--version``: the package's version and the estimation core's kind (looked up only when
    asked: it imports the core)."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"brakesense {_version()} (estimation core: {core_kind()})")
        parser.exit()


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="brakesense",
        description="Live per-wheel brake force, road friction and vehicle mass estimation on the "
        "CAN bus.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(
        "--version",
        action=_Version,
        nargs=0,
        help="show the version and whether the estimation core is compiled, and exit",
    )
    return parser


def _common() -> argparse.ArgumentParser:
    """Flags every command also takes after its name (``brakesense serve -v``)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging"
    )
    return common


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every option's default in its help (unless the help already says it); the examples kept as
    written."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        d = action.default
        if (
            d is not None
            and d is not False
            and d is not argparse.SUPPRESS
            and "default" not in h.lower()
            and action.option_strings
            and action.nargs != 0
        ):
            h += " (default: %(default)s)"
        return h


EXAMPLES = {  # shown under every command's --help (README has the same)
    "serve": (
        "brakesense serve -i socketcan -c can0 --record /var/lib/brakesense",
        "brakesense serve --config my_car/brakesense.toml --foxglove 8765",
    ),
    "monitor": (
        "brakesense monitor -i socketcan -c vcan0",
        "brakesense monitor --json --duration 10",
    ),
    "demo": (
        "brakesense demo --out demo-out",
        "brakesense demo --realtime --scenario fig16_split_mu_03_05",
    ),
    "replay": (
        "brakesense replay run.mcap --out replay-out --report replay-report",
        "brakesense replay logs/ --jobs 2",
        "brakesense replay run.log --to socketcan:vcan0 --speed 1",
        "brakesense replay run.log --foxglove 8765",
    ),
    "fleet": (
        "brakesense fleet logs/ --out fleet-out",
        "brakesense fleet 'logs/**/*.mcap' --out fleet-out --ray auto",
        "brakesense fleet logs/ --out fleet-out --ray ray://head.example:10001 --config "
        "my_car/brakesense.toml",
    ),
    "export": (
        "brakesense export recording.mcap --to drive.blf",
        "brakesense export recording.mcap --to drive.log.gz",
        "brakesense export recording.mcap --signals signals.csv",
    ),
    "recover": ("brakesense recover killed.mcap",),
    "simulate": (
        "brakesense simulate fig13_mu_transition_1800kg --out run.mcap --plot run.png",
        "brakesense simulate fig16_split_mu_03_05 --plant commonroad:1 --out escort.log",
    ),
    "evaluate": (
        "brakesense evaluate",
        "brakesense evaluate --plant sim --plant commonroad --no-baseline",
    ),
    "train": ("brakesense train --out friction.onnx --report reports/training",),
    "calibrate": ("brakesense calibrate my_car.toml --tire my_tire.tir --out my_car/",),
    "tire-map": ("brakesense tire-map --out tire_map.npz",),
    "vehicle-calibrate": ("brakesense vehicle-calibrate my_car.toml",),
    "commonroad-car": ("brakesense commonroad-car 1 --out escort/",),
}


def _examples(name: str, mod) -> str | None:
    """The command's examples (``EXAMPLES``, else the ``brakesense ...`` lines of its module
    docstring)."""
    lines = list(EXAMPLES.get(name, ())) or [
        ln.strip() for ln in (mod.__doc__ or "").splitlines() if ln.startswith("    brakesense ")
    ]
    return "examples:\n" + "\n".join(f"  {ln}" for ln in lines) if lines else None


def _add_command(sub, name: str) -> None:
    module, help_text = command_module(name), COMMANDS[name]
    p = sub.add_parser(
        name,
        help=help_text,
        description=help_text,
        parents=[_common()],
        formatter_class=_HelpFormatter,
    )
    p.set_defaults(_module=module)
    mod = importlib.import_module(module)
    mod.add_arguments(p)
    p.epilog = _examples(name, mod)


def build_parser() -> argparse.ArgumentParser:
    parser = _top_parser()
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        _add_command(sub, name)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = _lazy_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    # python-can imports asammdf when it is installed (extra mdf), which imports numexpr, which logs
    # its thread count at INFO on import: not a line brakesense's users asked for
    logging.getLogger("numexpr").setLevel(logging.WARNING)
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        if not isinstance(exc, USER_ERRORS):
            raise
        print(f"brakesense {args.command}: error: {exc}", file=sys.stderr)
        return 2


def _lazy_parser(argv: list[str]) -> argparse.ArgumentParser:
    """Import only the chosen command's module (keeps `serve` start-up free of unrelated
    imports)."""
    chosen = next((a for a in argv if not a.startswith("-")), None)
    if chosen not in COMMANDS:
        return build_parser()
    parser = _top_parser()
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_command(sub, chosen)
    return parser


if __name__ == "__main__":
    sys.exit(main())
