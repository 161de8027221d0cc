"""Which estimation modules are compiled (setup.py, mypyc) and how a compiled module is chosen at import.

One source: ``brakesense/estimation/*.py`` run as Python, or compiled by mypyc from the same typed files at
install (mypyc turns the type annotations into C types: classes become native classes, floats C doubles).
:func:`install` (run by ``brakesense/__init__.py``) puts a finder first on ``sys.meta_path`` that gives the
Python source of a core module instead of its extension when

* ``BRAKESENSE_PURE_PYTHON=1`` is set (the reference run of the parity test, or to debug), or
* its source changed since the build (its sha256 differs from ``_compiled.json``, or the build did not compile
  it: an extension left from an older build): an edited module runs as what it now says, never as a stale
  binary, until ``tools/setup.sh`` (or ``pip install -e .``) rebuilds it.

Otherwise Python's own finder loads the extension, which it prefers to the source.
"""

from __future__ import annotations

import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import sys
from pathlib import Path

CORE_DIR = "brakesense/estimation"
STAMP_FILE = "_compiled.json"
PURE_ENV = "BRAKESENSE_PURE_PYTHON"
PACKAGE = "brakesense.estimation"
# the modules of the 1 ms tick (tire_map_cli is a command, __init__ a re-export). friction stays Python: its
# FrictionModelNotFound(FrictionModelError, FileNotFoundError) inherits two builtin exceptions, which mypyc does
# not compile, and its per-tick work is the window average and the onnxruntime call.
CORE_MODULES = ("pipeline", "kinematics", "mass", "brake_force", "force_balance", "load_transfer", "plausibility",
                "signal_checks", "tire_map", "filters", "speed_filter", "slip_filter", "friction_filter", "modes")


class _SourceWhenStale(importlib.abc.MetaPathFinder):
    def __init__(self, directory: Path, stamps: dict[str, str], pure: bool) -> None:
        self.directory = directory
        self.stamps = stamps
        self.pure = pure

    def find_spec(self, fullname, path=None, target=None):
        pkg, _, name = fullname.rpartition(".")
        if pkg != PACKAGE or name.endswith("__mypyc"):  # (mypyc's helper library of a module: the extension's)
            return None
        src = self.directory / f"{name}.py"
        if not src.is_file() or not _has_extension(self.directory, name):
            return None
        if not self.pure and self.stamps.get(name) == hashlib.sha256(src.read_bytes()).hexdigest():
            return None  # the extension is this source compiled: Python's finder loads it
        return importlib.util.spec_from_file_location(fullname, src)


def _has_extension(directory: Path, name: str) -> bool:
    return any((directory / f"{name}{s}").is_file() for s in importlib.machinery.EXTENSION_SUFFIXES)


def install() -> None:
    directory = Path(__file__).resolve().parent / "estimation"
    try:
        stamps = json.loads((directory / STAMP_FILE).read_text())["modules"]
    except (OSError, ValueError, KeyError, TypeError):
        stamps = {}
    if any(isinstance(f, _SourceWhenStale) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _SourceWhenStale(directory, stamps, bool(os.environ.get(PURE_ENV))))


def core_kind() -> str:
    """``compiled`` when the tick's modules are the C extensions, ``python`` when none is, else ``mixed``."""
    import brakesense.estimation as est

    mods = [sys.modules.get(f"{PACKAGE}.{m}") for m in CORE_MODULES]
    kinds = {str(getattr(m, "__file__", "")).endswith(".py") for m in mods if m is not None}
    del est
    return "mixed" if len(kinds) > 1 else ("python" if kinds == {True} else "compiled")
