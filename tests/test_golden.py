"""The golden replay: a stored CAN log (a shipped split-mu scenario) and the estimate frames and 10
ms estimates the service gave for it, as openpilot's process replay keeps reference logs. Any change
of an estimate fails here; an intended one regenerates the files with `.venv/bin/python
tools/golden.py` (the diff is its record).

The shipped friction networks run in the core in double precision (the same on every CPU); a model
on onnxruntime's float32 kernels, which round differently with AVX2 and AVX-512, differs by ~1e-7:
the 10 ms estimates are compared to 1e-6 relative, the frames to one step of each signal's
resolution (exact frames return at once). On the machine that generated the files both
are bit for bit (a 1e-3 relative change of one bound fails the estimates test;
tests/test_compiled_core.py holds the compiled core to its source exactly)."""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "data" / "golden"
sys.path.insert(0, str(ROOT / "tools"))

import golden

from brakesense.io.logs import read_frames
from brakesense.service.config import load_config
from brakesense.service.outputs import OutputDecoder

E2E_SIGNALS = ("CRC", "AliveCounter")


@pytest.fixture(scope="module")
def replayed():
    cfg = load_config(golden.CONFIG)
    sent, est = golden.replay(read_frames(GOLDEN / "input.log.gz"), cfg)
    return cfg, sent, est


def _expected_frames():
    return list(read_frames(GOLDEN / "expected_tx.log.gz"))


def test_the_estimates_of_the_golden_log_are_unchanged(replayed):
    _cfg, _sent, est = replayed
    want = dict(np.load(GOLDEN / "expected_estimates.npz"))
    assert set(want) == set(est)
    np.testing.assert_array_equal(est["t_us"], want["t_us"])
    for k in (*golden.CODES, "mu_valid", "fx_valid"):
        np.testing.assert_array_equal(est[k], want[k], err_msg=k)
    for k in golden.FIELDS:
        np.testing.assert_allclose(est[k], want[k], rtol=1e-6, atol=1e-9, equal_nan=True, err_msg=k)
    # it holds brakings, not zeros
    assert len(want["t_us"]) > 2000 and np.nanmin(want["fx_N"]) < -1000.0


def test_the_estimate_frames_of_the_golden_log_are_unchanged(replayed):
    cfg, sent, _est = replayed
    want = _expected_frames()
    assert [(f.t_us, f.can_id) for f in sent] == [(f.t_us, f.can_id) for f in want]
    if [f.data for f in sent] == [f.data for f in want]:
        return  # bit for bit
    a, b = OutputDecoder(cfg), OutputDecoder(cfg)
    for got, exp in zip(sent, want, strict=True):
        dg, de = a.decode(got), b.decode(exp)
        scale = {s.name: s.scale for s in a.by_id[got.can_id][1].layouts}
        for name, v in de.values.items():
            if name in E2E_SIGNALS:
                continue
            w = dg.values[name]
            same = (v != v and w != w) or abs(w - v) <= scale.get(name, 1.0) * 1.0001
            assert same, f"{dg.name}.{name} at {got.t_us} us: {w} (golden {v})"
