"""Which estimation modules are compiled (setup.py, mypyc) and how a compiled module is chosen at
import.

One source: ``brakesense/estimation/*.py`` run as Python, or compiled by mypyc from the same typed
files at install (mypyc turns the type annotations into C types: classes become native classes,
floats C doubles).
:func:`install` (run by ``brakesense/__init__.py``) puts a finder first on ``sys.meta_path`` that
gives the Python source of every core module instead of its extension when

* ``BRAKESENSE_PURE_PYTHON=1`` is set (the reference run of the parity test, or to debug), or
* any core module's source changed since the build (its sha256 differs from ``_compiled.json``), or
  the build did not compile every module (a failed one, a leftover of an older build), or another
  Python built it (the stamp names the extension ABI): an edited core runs as what it now says,
  never as a stale binary, until ``tools/setup.sh`` (or ``pip install -e .``) rebuilds it.

Otherwise Python's own finder loads the extensions, which it prefers to the sources. The choice is
made once for the whole core: mypyc's extensions call each other natively, so a mix would run stale
code or crash.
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
# the modules of the 1 ms tick (__init__ is a re-export). friction (the ANN's model loading and its
# onnxruntime call, once per window) stays Python; its per-tick window average is friction_window.
CORE_MODULES = (
    "pipeline",
    "friction_window",
    "kinematics",
    "mass",
    "brake_force",
    "force_balance",
    "load_transfer",
    "plausibility",
    "signal_checks",
    "tire_map",
    "filters",
    "speed_filter",
    "slip_filter",
    "friction_filter",
    "modes",
    "yaw_moment",
    "native",
    "held_inputs",
    "friction_net",
)


class _SourceWhenStale(importlib.abc.MetaPathFinder):
    """Gives every core module's source when ``pure`` (see :func:`install`), else leaves them to
    Python's finder (which prefers the extensions); an extension of a module the build does not
    compile (a leftover) is never loaded. Never a mix: mypyc's extensions call each other natively,
    so one module from source beside the others compiled would run stale code or crash."""

    def __init__(self, directory: Path, pure: bool) -> None:
        self.directory = directory
        self.pure = pure

    def find_spec(self, fullname, path=None, target=None):
        pkg, _, name = fullname.rpartition(".")
        if pkg != PACKAGE or name.endswith("__mypyc"):
            return None
        if not self.pure and name in CORE_MODULES:
            return None  # the current compiled core
        src = self.directory / f"{name}.py"
        if not src.is_file() or not _extensions(self.directory, name):
            return None  # nothing compiled beside it: Python's finder gives the source anyway
        return importlib.util.spec_from_file_location(fullname, src)


def _extensions(directory: Path, name: str) -> list[Path]:
    return [
        p
        for s in importlib.machinery.EXTENSION_SUFFIXES
        if (p := directory / f"{name}{s}").is_file()
    ]


def compiled_is_current(directory: Path) -> bool:
    """Whether the extensions beside the sources are this very source compiled, every core module of
    them, for this interpreter: the stamp names this Python's extension ABI and each module with its
    source's sha256 as it is now, and each has its extension and mypyc's library. Any other state (a
    source edited since the build, a module that did not build, a leftover of an older build,
    another Python's build, no stamp) is not current."""
    try:
        doc = json.loads((directory / STAMP_FILE).read_text())
        stamps = doc["modules"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    # built by another Python into this tree
    if doc.get("abi") != importlib.machinery.EXTENSION_SUFFIXES[0]:
        return False
    for name in CORE_MODULES:
        src = directory / f"{name}.py"
        if not (
            isinstance(stamps, dict)
            and src.is_file()
            and _extensions(directory, name)
            and _extensions(directory, f"{name}__mypyc")
        ):
            return False
        if stamps.get(name) != hashlib.sha256(src.read_bytes()).hexdigest():
            return False
    return True


def install() -> None:
    """Decide once, for the whole core, before any of it is imported: compiled only when it is
    current (:func:`compiled_is_current`) and ``BRAKESENSE_PURE_PYTHON`` is not set; else every
    module from source."""
    if any(isinstance(f, _SourceWhenStale) for f in sys.meta_path):
        return
    directory = Path(__file__).resolve().parent / "estimation"
    pure = bool(os.environ.get(PURE_ENV)) or not compiled_is_current(directory)
    sys.meta_path.insert(0, _SourceWhenStale(directory, pure))


def core_kind() -> str:
    """``compiled`` when the tick's modules are the C extensions, ``python`` when none is, else
    ``mixed``."""
    import brakesense.estimation as est

    mods = [sys.modules.get(f"{PACKAGE}.{m}") for m in CORE_MODULES]
    kinds = {str(getattr(m, "__file__", "")).endswith(".py") for m in mods if m is not None}
    del est
    return "mixed" if len(kinds) > 1 else ("python" if kinds == {True} else "compiled")
