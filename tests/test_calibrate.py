"""`brakesense calibrate`: the per-car workflow end to end, reruns, model/vehicle mismatch, package
untouched."""

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from brakesense.errors import ConfigError
from brakesense.estimation import ConstantFriction, TireMap
from brakesense.estimation.friction import (
    DEFAULT_MODEL_PATH,
    META_TIRE_SHA,
    META_VEHICLE,
    META_VEHICLE_SHA,
)
from brakesense.estimation.tire_map import DEFAULT_MAP_PATH
from brakesense.service.config import load_config
from brakesense.service.core import _WARNED, build_estimator, model_vehicle_mismatch
from brakesense.training.dataset import scale_design_masses, training_batches
from brakesense.vehicle import VEHICLE_DIR, file_sha256, load_vehicle

SHIPPED_VEHICLE = VEHICLE_DIR / "c_class.toml"
SHIPPED_TIRE = VEHICLE_DIR.parent / "tires" / "Sedan_Pac02Tire.tir"
SHIPPED_CONFIG = VEHICLE_DIR.parent / "configs" / "c_class_can.toml"


def _my_car(folder: Path, m_empty: float = 2100.0) -> Path:
    """A heavier car without a name key, its tire beside its file under a relative name."""
    folder.mkdir(parents=True, exist_ok=True)
    text = (
        SHIPPED_VEHICLE.read_text()
        .replace('name = "c_class"\n', "")
        .replace("m_empty_kg = 1642.0", f"m_empty_kg = {m_empty}")
        .replace('tire_file = "Sedan_Pac02Tire.tir"', 'tire_file = "my_tire.tir"')
    )
    shutil.copyfile(SHIPPED_TIRE, folder / "my_tire.tir")
    path = folder / "my_suv.toml"
    path.write_text(text)
    return path


def _package_hashes() -> dict[str, str]:
    return {p.name: file_sha256(p) for p in (DEFAULT_MODEL_PATH, DEFAULT_MAP_PATH)}


# --- vehicle files
# ---------------------------------------------------------------------------------------
def test_relative_tire_file_resolves_beside_the_vehicle_file(tmp_path):
    car = load_vehicle(_my_car(tmp_path / "car"))
    assert car.name == "my_suv"  # named after its file, never the default "c_class"
    assert car.tire_path() == (tmp_path / "car" / "my_tire.tir").resolve()
    # the shipped car names a shipped tire that is not beside it: still found
    assert load_vehicle("c_class").tire_path().resolve() == SHIPPED_TIRE.resolve()


def test_wrong_kind_of_file_is_one_line(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_config(SHIPPED_VEHICLE)
    msg = str(e.value)
    assert "is a vehicle file; --config expects a service configuration" in msg and "\n" not in msg
    assert "m_empty_kg" not in msg  # no table dumped
    with pytest.raises(
        ConfigError, match="is a service configuration; a vehicle file was expected"
    ):
        load_vehicle(SHIPPED_CONFIG)


def test_calibrate_cli_refuses_a_config_as_vehicle_in_one_line(tmp_path, capsys):
    from brakesense.cli import main

    assert (
        main(["calibrate", str(SHIPPED_CONFIG), "--out", str(tmp_path / "o"), "--design", "tiny"])
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert (
        len(err.splitlines()) == 1 and "is a service configuration" in err and "vehicle file" in err
    )


def test_training_design_follows_the_car():
    # the shipped car: the very same runs as the unchanged design
    a = training_batches(["training_set"], extra=True)
    b = training_batches(["training_set"], extra=True, vehicle=SHIPPED_VEHICLE)
    assert [len(x) for x in a] == [len(x) for x in b] == [90, 224]
    assert all(x == y for xa, xb in zip(a, b) for x, y in zip(xa, xb))
    # a heavier car: masses scaled to its empty mass, none below it, speeds unchanged
    d = scale_design_masses(
        {
            "mass_kg": 1700.0,
            "sweep": {
                "mass_kg": [1642.0, 2042.0],
                "s": [{"mass_kg": 1500.0, "initial_speed_kph": 50.0}],
            },
        },
        2100.0 / 1642.0,
        2100.0,
    )
    assert d["mass_kg"] == round(1700.0 * 2100.0 / 1642.0, 1)
    assert d["sweep"]["mass_kg"][0] == 2100.0 and d["sweep"]["s"][0] == {
        "mass_kg": 2100.0,
        "initial_speed_kph": 50.0,
    }


# --- model / configuration mismatch
# ----------------------------------------------------------------------
def _ann(**meta) -> ConstantFriction:
    ann = ConstantFriction(0.8)
    ann.metadata = dict(meta)
    return ann


def test_mismatch_warning_names_both_vehicles_once(caplog):
    cfg = load_config("c_class_can")
    assert model_vehicle_mismatch(cfg, {}) is None  # models without the metadata are not judged
    assert model_vehicle_mismatch(cfg, {META_VEHICLE: "c_class"}) is None
    # shipped model and config agree
    assert build_estimator(cfg).ann.metadata[META_VEHICLE] == "c_class"
    msg = model_vehicle_mismatch(cfg, {META_VEHICLE: "my_suv"})
    assert "trained for vehicle 'my_suv'" in msg and "'c_class'" in msg and "\n" not in msg
    stale = model_vehicle_mismatch(cfg, {META_VEHICLE: "c_class", META_VEHICLE_SHA: "0" * 64})
    assert "another version of vehicle 'c_class'" in stale
    assert (
        model_vehicle_mismatch(
            cfg, {META_VEHICLE: "c_class", META_VEHICLE_SHA: file_sha256(SHIPPED_VEHICLE)}
        )
        is None
    )
    _WARNED.clear()
    with caplog.at_level(logging.WARNING, logger="brakesense.serve"):
        build_estimator(cfg, ann=_ann(**{META_VEHICLE: "my_suv"}))
        build_estimator(cfg, ann=_ann(**{META_VEHICLE: "my_suv"}))  # replay: one estimator per file
    lines = [r.getMessage() for r in caplog.records if "trained for vehicle" in r.getMessage()]
    assert len(lines) == 1


# --- train / tire-map never write into the package
# -------------------------------------------------------
def test_tire_map_without_out_writes_to_the_current_directory(tmp_path, monkeypatch):
    from brakesense.cli import main

    before = _package_hashes()
    monkeypatch.chdir(tmp_path)
    assert main(["tire-map"]) == 0
    assert (tmp_path / "tire_map_c_class.npz").is_file()
    assert main(["tire-map", "--vehicle", str(_my_car(tmp_path / "car"))]) == 0
    assert (tmp_path / "tire_map_my_suv.npz").is_file()
    assert _package_hashes() == before


def test_train_without_out_writes_to_the_current_directory(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from brakesense.cli import main
    from brakesense.estimation import FrictionANN

    before = _package_hashes()
    sc = tmp_path / "tiny.toml"
    sc.write_text(
        "duration_s = 4.0\nstop_after_halt_s = 0.2\nmass_kg = 1800.0\ninitial_speed_kph = 40.0\n"
        '[[driver]]\nt_s = 0.0\naction = "speed"\ntarget_kph = 40.0\n'
        '[[driver]]\nt_s = 0.3\naction = "brake"\npressure_bar = 150.0\nramp_s = 0.15\n'
        '[sensors]\nnoise = true\n[sweep]\n"road.mu" = [0.3, 0.8]\n'
    )
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--scenario", str(sc), "--no-extra", "--epochs", "1", "--quiet"]) == 0
    ann = FrictionANN(tmp_path / "friction_ann_c_class.onnx")
    assert ann.metadata[META_VEHICLE] == "c_class"
    assert ann.metadata[META_TIRE_SHA] == file_sha256(SHIPPED_TIRE)
    assert _package_hashes() == before


# --- calibrate end to end
# --------------------------------------------------------------------------------
def _calibrate(vehicle: Path, out: Path, *extra: str) -> int:
    from brakesense.cli import main

    return main(["calibrate", str(vehicle), "--out", str(out), "--quiet", *extra])


def _check_calibration(vehicle: Path, out: Path, m_empty: float) -> dict:
    from brakesense.estimation import FrictionANN
    from brakesense.sprung_body import empty_static_deflections

    for f in (
        "vehicle.toml",
        "my_tire.tir",
        "tire_map.npz",
        "friction_ann.onnx",
        "brakesense.toml",
        "calibration.json",
        "training/report.md",
    ):
        assert (out / f).is_file(), f
    car = load_vehicle(out / "vehicle.toml")
    assert car.name == "my_suv" and car.m_empty_kg == m_empty
    assert car.tire_path() == (out / "my_tire.tir").resolve()
    assert np.allclose(car.s0_m, empty_static_deflections(load_vehicle(vehicle)), atol=1e-7)
    # the map covers a front wheel braking at 1 g at the design's top mass (1.37 x empty)
    front_share = (car.lr_m + car.hc_m) / (2.0 * car.wheelbase_m)
    assert TireMap.load(out / "tire_map.npz").fz.max() >= front_share * 1.37 * m_empty * 9.80665
    meta = FrictionANN(out / "friction_ann.onnx").metadata
    assert meta[META_VEHICLE] == "my_suv"
    assert meta[META_VEHICLE_SHA] == file_sha256(out / "vehicle.toml")
    assert meta[META_TIRE_SHA] == file_sha256(vehicle.parent / "my_tire.tir")
    cfg = load_config(out / "brakesense.toml")  # serve/replay/demo take it as it is
    assert cfg.vehicle.name == "my_suv" and cfg.friction_model == out / "friction_ann.onnx"
    assert cfg.tire_map == out / "tire_map.npz" and cfg.nominal_mass_kg == m_empty
    # signal mapping of the base config
    assert set(cfg.inputs) == set(load_config("c_class_can").inputs)
    assert model_vehicle_mismatch(cfg, meta) is None
    build_estimator(cfg)
    return json.loads((out / "calibration.json").read_text())


def test_calibrate_tiny_end_to_end_and_rerun_skips(tmp_path, caplog, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    vehicle = _my_car(tmp_path / "car")
    out = tmp_path / "cal"
    before = _package_hashes()
    assert _calibrate(vehicle, out, "--design", "tiny", "--epochs", "2") == 0
    printed = capsys.readouterr().out
    assert (
        "calibrated 'my_suv'" in printed and "validation RMSE" in printed and "s0_mm = [" in printed
    )
    state = _check_calibration(vehicle, out, 2100.0)
    assert set(state["steps"]) == {"vehicle", "tire_map", "friction_model", "config"}
    assert state["summary"]["fit"]["runs"] == 4
    model_sha = file_sha256(out / "friction_ann.onnx")
    # same inputs: nothing redone
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="brakesense.calibrate"):
        assert _calibrate(vehicle, out, "--design", "tiny", "--epochs", "2") == 0
    assert (
        sum("up to date (inputs unchanged), skipped" in r.getMessage() for r in caplog.records) == 4
    )
    # other epochs: only the networks are retrained
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="brakesense.calibrate"):
        assert _calibrate(vehicle, out, "--design", "tiny", "--epochs", "3") == 0
    skipped = [r.getMessage() for r in caplog.records if "skipped" in r.getMessage()]
    assert len(skipped) == 3 and not any("friction" in m for m in skipped)
    assert file_sha256(out / "friction_ann.onnx") != model_sha
    assert _package_hashes() == before


@pytest.mark.slow
def test_calibrate_full_design(tmp_path, capsys):
    """The whole training design on a heavier car (minutes): every run of it, a fit worth the
    name."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    vehicle = _my_car(tmp_path / "car")
    out = tmp_path / "cal"
    assert _calibrate(vehicle, out) == 0
    state = _check_calibration(vehicle, out, 2100.0)
    fit = state["summary"]["fit"]
    assert fit["runs"] == 90 + 224
    assert max(fit["val_rmse"].values()) < 0.12, fit


def test_a_users_own_scenario_keeps_its_masses_on_a_heavier_car(tmp_path):
    """Only the shipped design (written for the 1642 kg C-class) is scaled to another car's empty
    mass; a user's scenario names masses for their car and is simulated as written."""
    veh = tmp_path / "suv.toml"
    veh.write_text(
        (VEHICLE_DIR / "c_class.toml")
        .read_text()
        .replace("m_empty_kg = 1642.0", "m_empty_kg = 2100.0")
    )
    scen = tmp_path / "suv_runs.toml"
    scen.write_text(
        f'vehicle = "{veh}"\nmass_kg = 2200.0\nduration_s = 1.0\n[[driver]]\nt_s = 0.0\n'
        'action = "coast"\n[road]\nmu = 0.8\n'
    )
    (own,) = training_batches([str(scen)], extra=False, vehicle=str(veh))
    assert [r.mass_kg for r in own] == [2200.0]
    (design,) = training_batches(["training_set"], extra=False, vehicle=str(veh))
    assert min(r.mass_kg for r in design) >= 2100.0 and max(r.mass_kg for r in design) > 2200.0


def test_demo_with_a_calibrated_configuration_drives_that_car(tmp_path):
    from brakesense.live.demo import run_demo

    cfg = (
        Path(__file__).resolve().parent.parent
        / "brakesense/data/calibrations/commonroad_ford_escort/brakesense.toml"
    )
    res = run_demo(tmp_path, "fig12_mass_1780", str(cfg), report=False, record=False)
    # the shipped scenario's 1780 kg C-class scaled to the Escort's empty mass: the same share of
    # payload
    assert res.metrics["mass_true_kg"] == pytest.approx(1780.0 * 1225.89 / 1642.0, abs=0.1)
    assert abs(res.metrics["mass_error_pct"]) < 0.5  # read from the estimate frames on the bus


def test_the_numerics_code_is_part_of_a_calibrations_inputs(tmp_path):
    # the package version stays 0.1.0 through development: the code that computes a calibration
    # (simulator, estimator, training) is part of every step's inputs (calibrate() passes
    # _code_version() to each step's hash); an edited comment or docstring is not
    import brakesense
    from brakesense.calibrate import _code_version

    pkg = Path(brakesense.__file__).parent
    root = tmp_path / "brakesense"
    for name in ("estimation", "sim", "training"):
        shutil.copytree(
            pkg / name, root / name, ignore=shutil.ignore_patterns("*.so", "__pycache__")
        )
    before = _code_version(root)
    assert before == _code_version(root)
    (root / "cli.py").write_text("print('not the numerics')\n")
    assert _code_version(root) == before
    src = root / "estimation" / "speed_filter.py"
    code = src.read_text()
    src.write_text(code.replace('"""', '"""An edited docstring. ', 1) + "\n# a comment\n")
    assert _code_version(root) == before
    src.write_text(code.replace("BIAS_MAX: Final = 2.0", "BIAS_MAX: Final = 2.5"))
    assert _code_version(root) != before
