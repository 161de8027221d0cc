"""Which compiler for the estimation core: one per-tick filter (SlipFilter.update, the slip Kalman
filter of every tick) built by each candidate from the same source, timed per call from Python as
the tick calls it.

    .venv/bin/python benchmarks/compilers.py

Candidates (each only where it is installed: `pip install cython numba` for the two not in the
project):
* Python: the source as it is;
* mypyc: the source as it is (its type annotations become C types), built into a temporary folder;
* Cython: the source as it is, annotations taken as C types where Cython can
  (``annotation_typing``), built into a temporary folder;
* numba: the same arithmetic as an ``@njit`` function on numpy arrays (numba compiles functions, not
  classes), with its import and first-call (compile) times, which a service start pays.
Also the installed core (what ``brakesense --version`` names) for reference. Not part of the test
suite.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOURCE = ROOT / "brakesense" / "estimation" / "slip_filter.py"
CALLS = 200_000
ARGS = "([-0.05, -0.04, -0.03, -0.02], [0.0, 0.0, 0.0, 0.0], [20.0, 20.0, 20.0, 20.0], [False] * 4)"

_TIMER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {path!r})
    {setup}
    args = {args}
    upd(*args)
    best = 1e9
    for _ in range(5):
        t = time.perf_counter()
        for _ in range({calls}):
            upd(*args)
        best = min(best, (time.perf_counter() - t) / {calls} * 1e9)
    print(best)
""")


def _standalone(dst: Path) -> Path:
    """The slip filter as a module of its own (its one import inlined), for a compiler to build
    alone."""
    text = SOURCE.read_text().replace(
        "from brakesense.estimation.filters import ema_gain\n",
        "def ema_gain(step_s: float, tau_s: float) -> float:\n"
        "    return 1.0 if not tau_s > 0 else min(1.0, step_s / tau_s)\n",
    )
    path = dst / "slip_alone.py"
    path.write_text(text)
    return path


def _time(path: Path, setup: str, env: dict | None = None) -> float:
    code = _TIMER.format(path=str(path), setup=setup, args=ARGS, calls=CALLS)
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600
    )
    if r.returncode != 0:
        raise RuntimeError(r.stderr.strip()[-400:])
    return float(r.stdout.strip().splitlines()[-1])


_NEW = "f = m.SlipFilter(0.001, 3e-4, 0.015, 6.0, 0.2); upd = f.update"


def _mypyc(tmp: Path) -> float:
    src = _standalone(tmp)
    subprocess.run(
        [sys.executable, "-m", "mypyc", src.name], cwd=tmp, check=True, capture_output=True
    )
    return _time(tmp, f"import slip_alone as m; assert m.__file__.endswith('.so'); {_NEW}")


def _cython(tmp: Path) -> float:
    src = _standalone(tmp)
    subprocess.run(
        [sys.executable, "-m", "cython", "-3", "-X", "annotation_typing=True", src.name],
        cwd=tmp,
        check=True,
        capture_output=True,
    )
    import sysconfig

    inc = sysconfig.get_paths()["include"]
    so = tmp / f"slip_alone{sysconfig.get_config_var('EXT_SUFFIX')}"
    subprocess.run(
        ["cc", "-shared", "-fPIC", "-O2", f"-I{inc}", "slip_alone.c", "-o", str(so)],
        cwd=tmp,
        check=True,
        capture_output=True,
    )
    return _time(tmp, f"import slip_alone as m; assert m.__file__.endswith('.so'); {_NEW}")


_NUMBA = textwrap.dedent("""
    import numpy as np
    from numba import njit

    @njit(cache=False)
    def update(sf, pv, last, slip, ages, v_wx, low, q, r, jump, stop, half, vmin):
        for i in range(4):
            ag = ages[i]
            if low[i]:
                f = sf[i]
                sf[i] = slip[i] if f != f else f + stop * (slip[i] - f)
                pv[i] = r / (vmin * vmin)
                last[i] = ag
                continue
            p = pv[i] + q
            if ag < last[i] + half:
                d = v_wx[i]
                if d < vmin:
                    d = vmin
                rv = r / (d * d)
                f = sf[i]
                if f != f:
                    sf[i] = slip[i]
                    p = rv
                else:
                    inn = slip[i] - f
                    e2 = inn * inn * jump - rv
                    if e2 > p:
                        p = e2
                    g = p / (p + rv)
                    sf[i] = f + g * inn
                    p -= g * p
            pv[i] = p
            last[i] = ag
""")


def _numba(tmp: Path) -> tuple[float, float, float]:
    (tmp / "slip_numba.py").write_text(_NUMBA)
    probe = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(tmp)!r})
        t = time.perf_counter(); import numba; t_import = time.perf_counter() - t
        import numpy as np, slip_numba
        st = (np.full(4, np.nan), np.zeros(4), np.full(4, np.inf))
        t = time.perf_counter()
        inputs = (np.zeros(4), np.zeros(4), np.full(4, 20.0), np.zeros(4, bool))
        slip_numba.update(*st, *inputs, 3e-7, 2.25e-4, 1 / 36, 0.05, 5e-4, 0.2)
        print(t_import, time.perf_counter() - t)
    """)
    r = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=600, check=True
    )
    t_import, t_first = map(float, r.stdout.split())
    setup = (
        "import numpy as np, slip_numba as m\nst = (np.full(4, np.nan), np.zeros(4), np.full(4, "
        "np.inf))\nupd = lambda s, a, v, lo: m.update(*st, np.asarray(s), np.asarray(a), "
        "np.asarray(v), np.asarray(lo), 3e-7, 2.25e-4, 1 / 36, 0.05, 5e-4, 0.2)"
    )
    return _time(tmp, setup), t_import, t_first


def main() -> None:
    pure_env = {**os.environ, "BRAKESENSE_PURE_PYTHON": "1"}
    setup = f"import brakesense.estimation.slip_filter as m; {_NEW}"
    rows = [("Python (the source)", _time(ROOT, setup, pure_env), "")]
    from brakesense._core_build import core_kind

    rows.append((f"installed core ({core_kind()})", _time(ROOT, setup), "what the service runs"))
    for name, module, fn in (
        ("mypyc", "mypyc", _mypyc),
        ("Cython, annotations as C types", "Cython", _cython),
    ):
        if importlib.util.find_spec(module) is None:
            rows.append((name, float("nan"), f"not installed (pip install {module.lower()})"))
            continue
        with tempfile.TemporaryDirectory() as td:
            try:
                rows.append((name, fn(Path(td)), "same source"))
            except (subprocess.CalledProcessError, RuntimeError) as exc:
                rows.append((name, float("nan"), f"did not build: {str(exc)[:120]}"))
    if importlib.util.find_spec("numba") is None:
        rows.append(("numba", float("nan"), "not installed (pip install numba)"))
    else:
        with tempfile.TemporaryDirectory() as td:
            ns, t_import, t_first = _numba(Path(td))
            rows.append(
                (
                    "numba @njit (array rewrite)",
                    ns,
                    f"import {t_import:.2f} s, first call (compile) {t_first:.2f} s",
                )
            )
    base = rows[0][1]
    print(
        f"SlipFilter.update, one call from Python, best of 5 x {CALLS} calls "
        f"({shutil.which('cc') or 'no cc'}):"
    )
    print()
    print("| build | ns per call | x Python | note |")
    print("|---|---:|---:|---|")
    for name, ns, note in rows:
        print(
            f"| {name} | {ns:.0f} | {base / ns:.2f}x | {note} |"
            if ns == ns
            else f"| {name} | - | - | {note} |"
        )


if __name__ == "__main__":
    main()
