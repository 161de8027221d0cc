"""Build hook: the estimation core compiled by mypyc, from the same typed .py sources that run as Python.

``pip install .`` / ``pip install -e .`` (what tools/setup.sh runs) compiles the modules of
``brakesense._core_build.CORE_MODULES`` into C extensions beside their sources when mypyc (part of mypy, a
build requirement) and a C compiler are there, and writes the sources' hashes to
``brakesense/estimation/_compiled.json``. Without a compiler, or with ``BRAKESENSE_PURE_PYTHON=1`` at build time,
nothing is compiled and the package is the same, pure Python. At run time :mod:`brakesense._core_build` loads a
compiled module only when its source is unchanged since the build (an edited .py runs as Python until the next
build).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))
from brakesense._core_build import CORE_DIR, CORE_MODULES, STAMP_FILE  # noqa: E402


class OptionalBuildExt(build_ext):
    """A module that does not compile stays Python (with a warning), and the build records what did."""

    def run(self) -> None:
        self.built: dict[str, str] = {}
        try:
            super().run()
        except Exception as exc:  # noqa: BLE001 - no compiler at all: the package stays pure Python
            print(f"brakesense: compiled core not built ({exc}); the estimation core runs as Python",
                  file=sys.stderr)
        self._stamp()

    def build_extension(self, ext: Extension) -> None:
        try:
            super().build_extension(ext)
        except Exception as exc:  # noqa: BLE001 - one module that does not compile stays Python
            print(f"brakesense: {ext.name} not compiled ({exc}); it runs as Python", file=sys.stderr)
            return
        name = ext.name.rpartition(".")[2]
        if name in CORE_MODULES:  # (not mypyc's helper libraries)
            src = ROOT / CORE_DIR / f"{name}.py"
            self.built[name] = hashlib.sha256(src.read_bytes()).hexdigest()

    def _stamp(self) -> None:
        """The hashes of the sources compiled, beside the extensions (in place, and in the build tree)."""
        text = json.dumps({"mypyc": _mypy_version(), "modules": self.built}, indent=1, sort_keys=True)
        for base in {ROOT, Path(self.build_lib)} if self.built else ():
            path = base / CORE_DIR / STAMP_FILE
            if path.parent.is_dir():
                path.write_text(text + "\n")


def _mypy_version() -> str:
    try:
        from mypy.version import __version__

        return __version__
    except ImportError:
        return ""


def ext_modules() -> list:
    if os.environ.get("BRAKESENSE_PURE_PYTHON"):
        return []
    try:
        from mypyc.build import mypycify
    except ImportError:
        print("brakesense: mypyc (mypy) is not installed; the estimation core runs as Python", file=sys.stderr)
        return []
    # one extension per module (no shared library outside the package, so editable installs import them too);
    # no FMA contraction: the C code then rounds exactly as Python does (bit-identical estimates)
    try:
        exts = mypycify([f"{CORE_DIR}/{m}.py" for m in CORE_MODULES], separate=True, opt_level="3",
                        verbose=False)
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - a type error in the core: it installs as Python
        print(f"brakesense: the estimation core does not type-check for mypyc ({exc}); it runs as Python "
              "(`python -m mypy brakesense/estimation` shows why)", file=sys.stderr)
        return []
    for ext in exts:
        if os.name != "nt":
            ext.extra_compile_args = [*ext.extra_compile_args, "-ffp-contract=off"]
    return exts


setup(ext_modules=ext_modules(), cmdclass={"build_ext": OptionalBuildExt})
