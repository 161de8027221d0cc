"""Build hook: the estimation core compiled by mypyc, from the same typed .py sources that run as
Python.

``pip install .`` / ``pip install -e .`` (what tools/setup.sh runs) compiles the modules of
``brakesense._core_build.CORE_MODULES`` into C extensions beside their sources when mypyc (part of
mypy, a build requirement) and a C compiler are there, and writes the sources' hashes to
``brakesense/estimation/_compiled.json``. Without a compiler, or with ``BRAKESENSE_PURE_PYTHON=1``
at build time, nothing is compiled and the package is the same, pure Python. At run time
:mod:`brakesense._core_build` loads a compiled module only when its source is unchanged since the
build (an edited .py runs as Python until the next build).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import json
import os
import sys
import tempfile
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))
from brakesense._core_build import CORE_DIR, CORE_MODULES, STAMP_FILE


class OptionalBuildExt(build_ext):
    """All or nothing: the stamp names the core's modules only when every one of them (and mypyc's
    library of each) compiled; otherwise it names none, and the whole core runs as Python (a mix
    would crash: the extensions call each other natively). A build failure is a warning, never a
    failed install."""

    def run(self) -> None:
        self.built: dict[str, str] = {}
        self.failed: list[str] = []
        # an interrupted rebuild of the extensions beside the sources leaves no stamp: the core
        # then runs as Python until a build completes (never a stale or mixed core)
        if self.inplace:
            (ROOT / CORE_DIR / STAMP_FILE).unlink(missing_ok=True)
        try:
            super().run()
        except Exception as exc:  # no compiler at all: the package stays pure Python
            self.failed.append(f"build_ext ({exc})")
        self._stamp()

    def build_extension(self, ext: Extension) -> None:
        try:
            super().build_extension(ext)
        except Exception as exc:  # see the class doc
            self.failed.append(f"{ext.name} ({exc})")
            return
        name = ext.name.rpartition(".")[2]
        if name in CORE_MODULES:  # (its __mypyc library is checked at import: compiled_is_current)
            self.built[name] = hashlib.sha256(
                (ROOT / CORE_DIR / f"{name}.py").read_bytes()
            ).hexdigest()

    def _stamp(self) -> None:
        """The hashes of the sources compiled, where this build put the extensions (the source tree
        for an in-place or editable build, else the build tree that the wheel is made of)."""
        complete = not self.failed and set(self.built) == set(CORE_MODULES)
        if not complete:
            print(
                "brakesense: the estimation core was not compiled ("
                + "; ".join(self.failed or ["incomplete"])
                + "); it runs as Python",
                file=sys.stderr,
            )
        text = json.dumps(
            {
                "mypyc": _mypy_version(),
                "abi": importlib.machinery.EXTENSION_SUFFIXES[0],
                "modules": self.built if complete else {},
            },
            indent=1,
            sort_keys=True,
        )
        base = ROOT if self.inplace else Path(self.build_lib)
        path = base / CORE_DIR / STAMP_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")


def _mypy_version() -> str:
    try:
        from mypy.version import __version__

        return __version__
    except ImportError:
        return ""


def _no_core() -> list:
    """Nothing to compile: an empty stamp in the source tree, so that extensions of an earlier build
    beside the sources are not taken for this build's (the core runs as Python; a wheel carries the
    empty stamp too)."""
    path = ROOT / CORE_DIR / STAMP_FILE
    path.write_text(json.dumps({"mypyc": "", "modules": {}}) + "\n")
    return []


def ext_modules() -> list:
    if os.environ.get("BRAKESENSE_PURE_PYTHON"):
        return _no_core()
    try:
        from mypyc.build import mypycify
    except ImportError:
        print(
            "brakesense: mypyc (mypy) is not installed; the estimation core runs as Python",
            file=sys.stderr,
        )
        return _no_core()
    # one extension per module (no shared library outside the package, so editable installs import
    # them too); no FMA contraction: the C code then rounds exactly as Python does (bit-identical
    # estimates)
    sources = [f"{CORE_DIR}/{m}.py" for m in CORE_MODULES]
    try:
        try:
            exts = mypycify(sources, separate=True, opt_level="3", verbose=False)
        # mypy's incremental cache can fail after an edit ("value is not in
        except Exception:
            # list"): once more from an empty cache, as a fresh clone builds
            os.environ["MYPY_CACHE_DIR"] = tempfile.mkdtemp(prefix="brakesense-mypy-")
            exts = mypycify(sources, separate=True, opt_level="3", verbose=False)
    # a type error in the core: it installs as Python
    except (Exception, SystemExit) as exc:
        print(
            f"brakesense: the estimation core does not type-check for mypyc ({exc}); it runs as "
            "Python (`python -m mypy brakesense/estimation` shows why)",
            file=sys.stderr,
        )
        return _no_core()
    for ext in exts:
        if os.name != "nt":
            ext.extra_compile_args = [*ext.extra_compile_args, "-ffp-contract=off"]
    return exts


setup(ext_modules=ext_modules(), cmdclass={"build_ext": OptionalBuildExt})
