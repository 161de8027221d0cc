"""The compiled estimation core (mypyc, built by setup.py from the very .py files) against those files run as
Python: bit for bit. And the loader's rule: a compiled module is used only while it is its source compiled."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from brakesense._core_build import CORE_MODULES, PACKAGE, PURE_ENV, _SourceWhenStale, core_kind

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "data" / "golden"

compiled_only = pytest.mark.skipif(core_kind() != "compiled", reason="the estimation core is not compiled here "
                                   "(no C compiler at install, or BRAKESENSE_PURE_PYTHON): nothing to compare")

_RUN = """
import sys, numpy as np
sys.path.insert(0, {tools!r})
import golden
from brakesense._core_build import core_kind
from brakesense.replay.readers import read_frames
from brakesense.service.config import load_config
sent, est = golden.replay(read_frames({log!r}), load_config(golden.CONFIG))
np.savez({out!r}, kind=np.array(core_kind()), tx=np.array([f.data for f in sent], dtype=object), **est)
"""


def _golden_run(tmp_path: Path, pure: bool) -> dict:
    out = tmp_path / f"{'pure' if pure else 'compiled'}.npz"
    env = {**os.environ, PURE_ENV: "1"} if pure else {k: v for k, v in os.environ.items() if k != PURE_ENV}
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


def _fake_core(tmp_path: Path, stamp: str | None) -> tuple[Path, dict]:
    d = tmp_path / "estimation"
    d.mkdir()
    (d / "pipeline.py").write_text("X = 1\n")
    import importlib.machinery

    (d / f"pipeline{importlib.machinery.EXTENSION_SUFFIXES[0]}").write_bytes(b"")  # stands for the extension
    import hashlib

    real = hashlib.sha256(b"X = 1\n").hexdigest()
    return d, {"pipeline": real if stamp == "same" else (stamp or "")}


def test_a_source_edited_since_the_build_runs_as_python_not_as_the_stale_extension(tmp_path):
    d, stamps = _fake_core(tmp_path, "0" * 64)
    spec = _SourceWhenStale(d, stamps, pure=False).find_spec(f"{PACKAGE}.pipeline")
    assert spec is not None and spec.origin == str(d / "pipeline.py")


def test_an_unchanged_source_leaves_the_extension_to_python_s_finder_unless_pure_is_asked(tmp_path):
    d, stamps = _fake_core(tmp_path, "same")
    assert _SourceWhenStale(d, stamps, pure=False).find_spec(f"{PACKAGE}.pipeline") is None
    spec = _SourceWhenStale(d, stamps, pure=True).find_spec(f"{PACKAGE}.pipeline")
    assert spec is not None and spec.origin == str(d / "pipeline.py")
    # no extension beside it, or outside the core: the finder stays out of it
    assert _SourceWhenStale(d, stamps, pure=True).find_spec(f"{PACKAGE}.tire_map_cli") is None
    assert _SourceWhenStale(d, stamps, pure=True).find_spec("brakesense.service.core") is None


def test_an_extension_the_build_did_not_compile_is_never_loaded(tmp_path):
    """A leftover of an older build (a module no longer compiled, so not in the stamp): its source runs."""
    d, _stamps = _fake_core(tmp_path, "same")
    spec = _SourceWhenStale(d, {}, pure=False).find_spec(f"{PACKAGE}.pipeline")
    assert spec is not None and spec.origin == str(d / "pipeline.py")


def test_where_the_build_must_compile_the_core_it_did():
    """CI sets BRAKESENSE_REQUIRE_COMPILED=1: there a core that fell back to Python (a type error, no compiler)
    is a failure, not a slower pass."""
    if not os.environ.get("BRAKESENSE_REQUIRE_COMPILED"):
        pytest.skip("BRAKESENSE_REQUIRE_COMPILED not set: a pure-Python core is allowed here")
    assert core_kind() == "compiled", "the estimation core runs as Python: rebuild with tools/setup.sh and read its " \
        "warnings (python -m mypy brakesense/estimation)"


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
        for method, cfg in (("brakesense", EstimatorConfig(dt_s=dt)), ("paper", EstimatorConfig.paper(dt_s=dt))):
            est = run_offline(Estimator(run.spec.vehicle, cfg), samples_from_sim(run))
            out.update({{f"{{name}}/{{j}}/{{method}}/{{k}}": v for k, v in est.items()}})
np.savez({out!r}, **out)
"""


@pytest.mark.slow
@compiled_only
def test_every_shipped_scenario_gives_the_same_estimates_compiled_and_as_python(tmp_path):
    """Every output of every shipped scenario (the paper's figures and the evaluation's extra runs), with
    brakesense's configuration and the paper's: compiled = Python, bit for bit (issue #17 allows 1e-9)."""
    names = sorted(p.stem for p in (ROOT / "brakesense" / "data" / "scenarios").glob("*.toml")
                   if not p.stem.startswith("training"))
    got = {}
    for pure in (True, False):
        out = tmp_path / f"{pure}.npz"
        env = {**os.environ, PURE_ENV: "1"} if pure else {k: v for k, v in os.environ.items() if k != PURE_ENV}
        subprocess.run([sys.executable, "-c", _SCENARIO_RUN.format(names=names, out=str(out))], env=env,
                       check=True, timeout=3000)
        got[pure] = dict(np.load(out))
    assert str(got[True].pop("kind")) == "python" and str(got[False].pop("kind")) == "compiled"
    assert set(got[True]) == set(got[False]) and len(got[True]) > 100
    bad = [k for k in got[True] if not np.array_equal(got[True][k], got[False][k], equal_nan=True)]
    assert not bad, bad[:10]
