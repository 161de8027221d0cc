"""Friction ANN training: data set from the estimator's own code path, reproducibility, ONNX
export."""

import json
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from simcache import straight_brake

from brakesense.errors import ConfigError
from brakesense.estimation import Estimator, FrictionANN, extract_windows
from brakesense.estimation.friction import META_NORMALISATION, META_WINDOW, reference_forward
from brakesense.sim.engine import simulate
from brakesense.sim.scenario import scenario_runs
from brakesense.training.dataset import (
    WindowSet,
    extra_training_scenarios,
    extract_labelled_windows,
    recording_from_sim,
    recordings_from_csv,
    windows_from_recordings,
)
from brakesense.training.model import FrictionNets, export_onnx
from brakesense.training.train import (
    TrainConfig,
    TrainingError,
    export_and_verify,
    train,
    verify_onnx,
)
from brakesense.vehicle import load_vehicle

TINY = TrainConfig(epochs=3, batch_size=256, seed=3)


@pytest.fixture(scope="module")
def tiny_results():
    """Four short noisy brakings: two mu levels x two speeds, one with a mid-braking mu step."""
    specs = []
    for i, (mu, v) in enumerate([(0.3, 40.0), (0.8, 40.0), (0.5, 60.0), (0.9, 60.0)]):
        d = straight_brake(mu=mu, speed_kph=v, mass=1750.0, noise=True, seed=i)
        if i == 3:
            d["road"] = {"mu": 0.9, "change": [{"t_s": 1.2, "mu": 0.3}]}
        specs += scenario_runs(d)
    return simulate(specs)


@pytest.fixture(scope="module")
def tiny_set(tiny_results) -> WindowSet:
    return windows_from_recordings([recording_from_sim(r) for r in tiny_results])


def test_features_are_the_live_estimators_windows(tiny_results):
    """Same windows, bit for bit, as the estimation package's own extractor (same code path)."""
    veh = load_vehicle()
    for r in tiny_results:
        rec = recording_from_sim(r)
        mine = extract_labelled_windows(rec)
        ref = extract_windows(veh, rec.samples, mass_kg=rec.mass_kg)
        assert len(mine["t_s"]) > 10
        assert np.array_equal(mine["x"], ref["x"])
        assert np.array_equal(mine["t_s"], ref["t_s"])


def test_labels_are_the_true_mu_over_each_window(tiny_results):
    r = tiny_results[3]  # mu 0.9 -> 0.3 at 1.2 s
    w = extract_labelled_windows(recording_from_sim(r))
    before, after = w["t_s"] < 1.2, w["t_s"] > 1.25
    np.testing.assert_allclose(w["y"][before], 0.9, atol=1e-6)
    np.testing.assert_allclose(w["y"][after], 0.3, atol=1e-6)
    mixed = np.all(w["y_spread"] > 0.5, axis=-1) if w["y_spread"].ndim > 1 else w["y_spread"] > 0.5
    assert mixed.sum() <= 1  # at most the one window that contains the step is a mixture
    for y in w["y"][mixed]:
        assert np.all((y > 0.3) & (y < 0.9))


def test_training_is_bit_reproducible(tiny_set, tmp_path):
    a = train(tiny_set, TINY)
    b = train(tiny_set, TINY)
    for (ka, va), (kb, vb) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert ka == kb and torch.equal(va, vb), ka
    assert a.history == b.history
    meta = {"brakesense.trained_by": "test"}
    pa = export_onnx(
        a.model.paper_weights(), tmp_path / "a.onnx", _features(), 0.02, "brake_onset", meta
    )
    pb = export_onnx(
        b.model.paper_weights(), tmp_path / "b.onnx", _features(), 0.02, "brake_onset", meta
    )
    assert pa == pb
    c = train(tiny_set, TrainConfig(epochs=3, batch_size=256, seed=4))
    assert not torch.equal(c.model.weights[0], a.model.weights[0])


def _features():
    from brakesense.estimation import DEFAULT_FEATURES

    return DEFAULT_FEATURES


def test_onnx_matches_torch_and_loads_in_the_estimator(tiny_set, tmp_path):
    res = train(tiny_set, TINY)
    out = tmp_path / "m.onnx"
    check = export_and_verify(
        res, tiny_set, out, 0.02, "brake_onset", {"brakesense.trained_by": "brakesense train x"}
    )
    assert check["max_abs_diff_onnx_vs_torch"] <= 1e-5
    assert check["windows"] == tiny_set.n
    ann = FrictionANN(out)
    assert ann.metadata["brakesense.trained_by"] == "brakesense train x"
    assert json.loads(ann.metadata[META_NORMALISATION]) == json.loads(_features().to_json())
    assert float(ann.metadata[META_WINDOW]) == 0.02
    # the estimator's own runner, the torch model and the numpy reference agree window by window
    x = tiny_set.x[:50]
    with torch.no_grad():
        want = res.model(torch.from_numpy(x)).numpy()
    got = np.array([ann.run(xi) for xi in x])
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(reference_forward(res.model.paper_weights(), x), want, atol=1e-5)
    # the estimator accepts it (window/V0 mode checks)
    est = Estimator(load_vehicle(), model_path=out)
    assert est.ann.window_s == 0.02


def test_onnx_check_fails_loudly_on_a_wrong_export(tiny_set, tmp_path):
    res = train(tiny_set, TINY)
    other = FrictionNets(generator=torch.Generator().manual_seed(99))
    out = tmp_path / "wrong.onnx"
    export_onnx(other.paper_weights(), out, _features(), 0.02, "brake_onset")
    with pytest.raises(TrainingError, match="disagrees"):
        verify_onnx(out, res.model, tiny_set.x)


def test_export_never_leaves_an_unverified_model(tiny_set, tmp_path, monkeypatch):
    res = train(tiny_set, TINY)
    import brakesense.training.train as T

    def broken(path, model, x, tol=1e-5):
        raise TrainingError("disagrees (simulated)")

    monkeypatch.setattr(T, "verify_onnx", broken)
    out = tmp_path / "m.onnx"
    with pytest.raises(TrainingError):
        T.export_and_verify(res, tiny_set, out, 0.02, "brake_onset", {})
    assert not out.exists() and not (tmp_path / "m.onnx.tmp").exists()


def test_trained_net_learns_friction(tiny_set):
    res = train(tiny_set, TrainConfig(epochs=120, batch_size=64, seed=0, val_fraction=0.0))
    for i, w in enumerate(("FL", "FR", "RL", "RR")):  # far better than predicting the mean label
        assert res.metrics["train"][w]["rmse"] < 0.5 * tiny_set.y[:, i].std(), w


def test_csv_round_trip_gives_the_same_windows(tiny_results, tmp_path):
    from brakesense.sim.io import write_csv

    path = tmp_path / "runs.csv"
    write_csv(tiny_results[:2], path)
    recs = recordings_from_csv(path)
    assert len(recs) == 2 and recs[0].dt_s == pytest.approx(0.001)
    for rec, r in zip(recs, tiny_results[:2]):
        a = extract_labelled_windows(rec)
        b = extract_labelled_windows(recording_from_sim(r))
        assert len(a["t_s"]) == len(b["t_s"])
        np.testing.assert_allclose(a["x"], b["x"], atol=2e-3)  # CSV keeps 7 significant digits
        np.testing.assert_allclose(a["y"], b["y"], atol=1e-6)


def test_csv_missing_label_column_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("run,t_s,vx_mps\n0,0.0,1.0\n0,0.001,1.0\n")
    with pytest.raises(ConfigError, match="true_mu"):
        recordings_from_csv(path)


def test_extra_training_runs_are_deterministic_and_valid():
    a, b = extra_training_scenarios(), extra_training_scenarios()
    assert a == b and len(a) > 50
    names = [d["name"] for d in a]
    assert len(set(names)) == len(names)
    for d in a[::17]:
        scenario_runs(d)  # parses


def test_train_cli_end_to_end(tmp_path):
    from brakesense.cli import main

    sc = tmp_path / "tiny.toml"
    sc.write_text(
        "duration_s = 6.0\nstop_after_halt_s = 0.2\nmass_kg = 1800.0\ninitial_speed_kph = 40.0\n"
        '[[driver]]\nt_s = 0.0\naction = "speed"\ntarget_kph = 40.0\n'
        '[[driver]]\nt_s = 0.3\naction = "brake"\npressure_bar = 150.0\nramp_s = 0.15\n'
        '[sensors]\nnoise = true\n[sweep]\n"road.mu" = [0.3, 0.8]\n'
    )
    out, rep = tmp_path / "m.onnx", tmp_path / "report"
    rc = main(
        [
            "train",
            "--scenario",
            str(sc),
            "--no-extra",
            "--epochs",
            "2",
            "--seed",
            "1",
            "--out",
            str(out),
            "--report",
            str(rep),
            "--quiet",
        ]
    )
    assert rc == 0
    ann = FrictionANN(out)
    cmd = ann.metadata["brakesense.trained_by"]
    assert (
        cmd.startswith("brakesense train --scenario ") and "--epochs 2" in cmd and "--seed 1" in cmd
    )
    for f in (
        "loss.png",
        "fit_per_wheel.png",
        "scatter_per_wheel.png",
        "summary.json",
        "report.md",
    ):
        assert (rep / f).is_file(), f
    summary = json.loads((rep / "summary.json").read_text())
    assert summary["command"] == cmd
    assert summary["onnx_check"]["max_abs_diff_onnx_vs_torch"] <= 1e-5
    assert cmd in (rep / "report.md").read_text()


def test_train_cli_without_torch_says_how_to_install(monkeypatch, capsys):
    from brakesense.cli import main

    monkeypatch.setitem(sys.modules, "torch", None)  # makes `import torch` raise ImportError
    rc = main(["train", "--no-extra", "--epochs", "1"])
    assert rc == 2
    assert "pip install -e '.[train]'" in capsys.readouterr().err
