"""The compiled estimation core (mypyc, built by setup.py from the very .py files) against those
files run as Python: bit for bit. And the loader's rule: a compiled module is used only while it is
its source compiled."""

import importlib.machinery
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from brakesense._core_build import CORE_MODULES, PACKAGE, PURE_ENV, _SourceWhenStale, core_kind

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "data" / "golden"

compiled_only = pytest.mark.skipif(
    core_kind() != "compiled",
    reason="the estimation core is not compiled here "
    "(no C compiler at install, or BRAKESENSE_PURE_PYTHON): nothing to compare",
)

_RUN = """
import sys, numpy as np
sys.path.insert(0, {tools!r})
import golden
from brakesense._core_build import core_kind
from brakesense.io.logs import read_frames
from brakesense.service.config import load_config
sent, est = golden.replay(read_frames({log!r}), load_config(golden.CONFIG))
tx = np.array([f.data for f in sent], dtype=object)
np.savez({out!r}, kind=np.array(core_kind()), tx=tx, **est)
"""


def _golden_run(tmp_path: Path, pure: bool) -> dict:
    out = tmp_path / f"{'pure' if pure else 'compiled'}.npz"
    env = (
        {**os.environ, PURE_ENV: "1"}
        if pure
        else {k: v for k, v in os.environ.items() if k != PURE_ENV}
    )
    code = _RUN.format(tools=str(ROOT / "tools"), log=str(GOLDEN / "input.log.gz"), out=str(out))
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    return dict(np.load(out, allow_pickle=True))


@compiled_only
def test_the_compiled_core_gives_the_python_source_s_estimates_bit_for_bit(tmp_path):
    pure, comp = _golden_run(tmp_path, True), _golden_run(tmp_path, False)
    assert str(pure.pop("kind")) == "python" and str(comp.pop("kind")) == "compiled"
    assert set(pure) == set(comp)
    for k in pure:
        assert np.array_equal(pure[k], comp[k], equal_nan=k != "tx"), k  # exact: no tolerance
    assert len(comp["tx"]) > 10000


_STEP = """
import numpy as np
from brakesense._core_build import core_kind
from brakesense.estimation import ConstantFriction, Estimator, SensorSample
from brakesense.vehicle import VehicleParams
p = VehicleParams()
est = Estimator(p, ann=ConstantFriction(0.8))
for k in range(300):
    est.step(SensorSample(20.0, -5.0, 0.0, 0.0, 0.0, np.full(4, 19.0 / p.r_eff_m), brake_on=True))
print(core_kind())
"""


def _package_copy(tmp_path: Path) -> Path:
    dst = tmp_path / "pkg"
    shutil.copytree(
        ROOT / "brakesense",
        dst / "brakesense",
        ignore=shutil.ignore_patterns("__pycache__", "data"),
    )
    (dst / "brakesense" / "data").symlink_to(ROOT / "brakesense" / "data")
    return dst


def _run_copy(dst: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k != PURE_ENV}
    env["PYTHONPATH"] = str(dst)
    r = subprocess.run(
        [sys.executable, "-c", _STEP], cwd=dst, env=env, capture_output=True, text=True, timeout=120
    )
    # a mixed core died with SIGSEGV (rc -11)
    assert r.returncode == 0, (
        r.returncode,
        r.stderr[-2000:],
    )
    return r.stdout.strip().splitlines()[-1]


@compiled_only
def test_a_core_source_edited_since_the_build_runs_the_whole_core_as_python(tmp_path):
    """Editing any one core module (here a leaf the others call natively) makes every core module
    run from source: never the edited module as Python beside stale compiled callers (which
    crashed)."""
    dst = _package_copy(tmp_path)
    assert _run_copy(dst) == "compiled"
    for leaf in ("slip_filter", "filters"):
        path = dst / "brakesense" / "estimation" / f"{leaf}.py"
        path.write_text(path.read_text() + "# edited\n")
        assert _run_copy(dst) == "python", leaf
        path.write_text(path.read_text().removesuffix("# edited\n"))
    assert _run_copy(dst) == "compiled"


@compiled_only
def test_an_extension_the_build_did_not_compile_is_never_loaded(tmp_path):
    """A leftover of an older build (an extension of a module outside the stamp), or an incomplete
    stamp."""
    dst = _package_copy(tmp_path)
    est = dst / "brakesense" / "estimation"
    leftover = est / f"friction{importlib.machinery.EXTENSION_SUFFIXES[0]}"
    leftover.write_bytes(b"not an extension")  # would fail to import if it were ever loaded
    code = "import brakesense.estimation.friction as m; print(m.__file__)"
    env = {**{k: v for k, v in os.environ.items() if k != PURE_ENV}, "PYTHONPATH": str(dst)}
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=dst, env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and r.stdout.strip().endswith("friction.py"), r.stderr[-1000:]
    stamp = json.loads((est / "_compiled.json").read_text())
    (est / "_compiled.json").write_text(
        json.dumps({**stamp, "abi": ".cpython-399-x86_64-linux-gnu.so"})
    )
    assert _run_copy(dst) == "python"  # another interpreter's build in this tree
    del stamp["modules"]["slip_filter"]
    (est / "_compiled.json").write_text(json.dumps(stamp))
    assert _run_copy(dst) == "python"  # an incomplete build


def test_pure_python_is_chosen_for_every_core_module_and_nothing_else(tmp_path):
    d = tmp_path / "estimation"
    d.mkdir()
    (d / "pipeline.py").write_text("X = 1\n")
    (d / f"pipeline{importlib.machinery.EXTENSION_SUFFIXES[0]}").write_bytes(b"")
    spec = _SourceWhenStale(d, pure=True).find_spec(f"{PACKAGE}.pipeline")
    assert spec is not None and spec.origin == str(d / "pipeline.py")
    # the compiled core
    assert _SourceWhenStale(d, pure=False).find_spec(f"{PACKAGE}.pipeline") is None
    # no extension there
    assert _SourceWhenStale(d, pure=True).find_spec(f"{PACKAGE}.friction") is None
    assert _SourceWhenStale(d, pure=True).find_spec("brakesense.service.core") is None


def test_where_the_build_must_compile_the_core_it_did():
    """CI sets BRAKESENSE_REQUIRE_COMPILED=1: there a core that fell back to Python (a type error,
    no compiler, a stale stamp) is a failure, not a slower pass with the compiled-only tests
    skipped."""
    if not os.environ.get("BRAKESENSE_REQUIRE_COMPILED"):
        pytest.skip("BRAKESENSE_REQUIRE_COMPILED not set: a pure-Python core is allowed here")
    assert core_kind() == "compiled", (
        "the estimation core runs as Python: rebuild with tools/setup.sh and read its "
        "warnings (python -m mypy brakesense/estimation)"
    )


def test_the_build_stamp_names_every_core_module_it_compiled():
    path = ROOT / "brakesense" / "estimation" / "_compiled.json"
    if core_kind() != "compiled":
        pytest.skip("not compiled here")
    stamps = json.loads(path.read_text())["modules"]
    assert set(stamps) == set(CORE_MODULES)


_SCENARIO_RUN = """
import sys, numpy as np
from brakesense._core_build import core_kind
from brakesense.estimation import Estimator, EstimatorConfig, run_offline
from brakesense.evaluation.sources import samples_from_sim
from brakesense.sim.engine import simulate
from brakesense.sim.scenario import load_scenario
out = {{"kind": np.array(core_kind())}}
for name in {names!r}:
    for j, run in enumerate(simulate(load_scenario(name))):
        dt = run.spec.dt_s
        configs = (
            ("brakesense", EstimatorConfig(dt_s=dt)),
            ("paper", EstimatorConfig.paper(dt_s=dt)),
        )
        for method, cfg in configs:
            est = run_offline(Estimator(run.spec.vehicle, cfg), samples_from_sim(run))
            out.update({{f"{{name}}/{{j}}/{{method}}/{{k}}": v for k, v in est.items()}})
np.savez({out!r}, **out)
"""


@pytest.mark.slow
@compiled_only
def test_every_shipped_scenario_gives_the_same_estimates_compiled_and_as_python(tmp_path):
    """Every output of every shipped scenario (the paper's figures and the evaluation's extra runs),
    with brakesense's configuration and the paper's: compiled = Python, bit for bit (issue #17
    allows 1e-9)."""
    names = sorted(
        p.stem
        for p in (ROOT / "brakesense" / "data" / "scenarios").glob("*.toml")
        if not p.stem.startswith("training")
    )
    got = {}
    for pure in (True, False):
        out = tmp_path / f"{pure}.npz"
        env = (
            {**os.environ, PURE_ENV: "1"}
            if pure
            else {k: v for k, v in os.environ.items() if k != PURE_ENV}
        )
        subprocess.run(
            [sys.executable, "-c", _SCENARIO_RUN.format(names=names, out=str(out))],
            env=env,
            check=True,
            timeout=3000,
        )
        got[pure] = dict(np.load(out))
    assert str(got[True].pop("kind")) == "python" and str(got[False].pop("kind")) == "compiled"
    assert set(got[True]) == set(got[False]) and len(got[True]) > 100
    bad = [k for k in got[True] if not np.array_equal(got[True][k], got[False][k], equal_nan=True)]
    assert not bad, bad[:10]
