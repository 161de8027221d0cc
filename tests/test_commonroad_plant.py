"""The CommonRoad plant's physics: the wrapper around the package's multi-body model does what a car
does."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip(
    "vehiclemodels", reason="the plant extra (commonroad-vehicle-models) is not installed"
)

from brakesense.sim import commonroad as cr
from brakesense.sim.scenario import scenario_runs
from brakesense.sprung_body import empty_static_deflections
from brakesense.units import G
from brakesense.vehicle import load_vehicle

ESCORT = "commonroad_ford_escort"
CALIBRATIONS = Path(__file__).resolve().parent.parent / "brakesense" / "data" / "calibrations"


def _run(
    duration_s=3.0,
    speed_kph=80.0,
    mu=0.8,
    brake_at=0.5,
    pressure_bar=150.0,
    mass_kg=1300.0,
    hold_heading=False,
    noise=False,
    abs_on=True,
):
    data = {
        "name": "t",
        "duration_s": duration_s,
        "vehicle": ESCORT,
        "mass_kg": mass_kg,
        "initial_speed_kph": speed_kph,
        "abs": abs_on,
        "driver": [{"t_s": 0.0, "action": "coast"}]
        + (
            [{"t_s": brake_at, "action": "brake", "pressure_bar": pressure_bar, "ramp_s": 0.15}]
            if brake_at is not None
            else []
        ),
        "steering": {"t_s": [0.0], "swa_deg": [0.0], "hold_heading": hold_heading},
        "road": {"mu": mu},
        "sensors": {"noise": noise, "seed": 3},
    }
    return cr.simulate(scenario_runs(data))[0]


@pytest.fixture(scope="module")
def braking():
    return _run()


@pytest.fixture(scope="module")
def parked():
    return {
        m: _run(duration_s=1.0, speed_kph=0.0, brake_at=None, mass_kg=m) for m in (1225.89, 1525.89)
    }


def test_per_wheel_tires_with_the_package_tire_give_the_package_model_exactly():
    from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb

    p = cr.parameters(1)
    import vehiclemodels.utils.tire_model as tm

    # every wheel on the package's own tire, as set_mu is never called
    tires = cr._WheelTires(tm, p.tire)
    rhs = cr.multibody_rhs(tires)
    from vehiclemodels.init_mb import init_mb

    x = cr.equilibrium_state(p, 20.0, init_mb)
    x[2], x[5], x[10] = 0.02, 0.1, 0.3  # steered, yawing, side-slipping
    x[23:27] = [55.0, 57.0, 56.0, 58.5]  # every wheel at its own slip
    tires.begin(record=True)
    assert rhs(list(x), [0.1, 0.5], p) == vehicle_dynamics_mb(list(x), [0.1, 0.5], p)
    assert vehicle_dynamics_mb.__globals__["tireModel"] is tm  # the package itself is left as it is


def test_each_wheels_friction_acts_on_that_wheel_only():
    import vehiclemodels.utils.tire_model as tm
    from vehiclemodels.init_mb import init_mb

    p = cr.parameters(1)
    tires = cr._WheelTires(tm, p.tire)
    rhs = cr.multibody_rhs(tires)
    x = cr.equilibrium_state(p, 20.0, init_mb)
    x[23:27] = [52.0, 52.0, 52.0, 52.0]  # braking slip on every wheel
    tires.set_mu((0.8, 0.8, 0.8, 0.8))
    tires.begin(True)
    f_all = rhs(list(x), [0.0, 0.0], p)
    fx_all = list(tires.fx)
    tires.set_mu((0.8, 0.8, 0.3, 0.8))
    tires.begin(True)
    f_rl = rhs(list(x), [0.0, 0.0], p)
    assert [f_rl[23 + i] == f_all[23 + i] for i in range(4)] == [True, True, False, True]
    assert abs(tires.fx[2]) < 0.5 * abs(fx_all[2])  # the low-friction wheel carries less


def test_static_wheel_loads_sum_to_the_weight(parked):
    for m, res in parked.items():
        fz = res.truth["fz_N"][-200:].sum(axis=1)
        assert fz.mean() == pytest.approx(m * G, rel=0.005)


def test_strut_deflection_grows_with_payload_as_the_springs_predict(parked):
    p = cr.parameters(1)
    k = np.array([p.K_sf, p.K_sf, p.K_sr, p.K_sr])
    light, heavy = (parked[m].sensors["defl_m"][-200:].mean(axis=0) for m in sorted(parked))
    # the springs carry the payload's weight: 300 kg at the payload point
    assert float(((heavy - light) * k).sum()) == pytest.approx(300.0 * G, rel=0.01)
    assert (heavy > light + 0.005).all()
    # the empty car reads what brakesense's own body model computes from the vehicle file (Algorithm
    # 1's s0)
    s0 = empty_static_deflections(load_vehicle(ESCORT))
    np.testing.assert_allclose(light, s0, rtol=0.01)


def test_the_recorded_tire_forces_are_what_decelerates_the_car(braking):
    tr, t = braking.truth, braking.t_s
    on = (t > 0.8) & (tr["vx_mps"] > 5.0)
    dvdt = np.gradient(tr["vx_mps"], t)
    # sum of Fx over the mass (ax) against the speed's own derivative: the same to a few percent
    assert np.mean(tr["ax_mps2"][on]) == pytest.approx(np.mean(dvdt[on]), rel=0.02)
    fx_sum = tr["fx_N"][on].sum(axis=1)  # straight line: wheel frame = body frame
    assert np.mean(fx_sum) / braking.spec.mass_kg == pytest.approx(
        np.mean(tr["ax_mps2"][on]), rel=0.02
    )
    assert np.mean(tr["ax_mps2"][on]) < -0.65 * G  # a full braking on 0.8


def test_abs_keeps_slip_bounded_and_cycles_on_every_wheel(braking):
    tr, t = braking.truth, braking.t_s
    on = (t > 0.9) & (tr["vx_mps"] > 4.0)
    slip = -tr["slip"][on]
    assert (np.percentile(slip, 95, axis=0) < 0.25).all()
    assert (slip.max(axis=0) < 0.5).all()  # no wheel locks
    pw = braking.sensors["p_wheel_Pa"][on]
    falling = np.diff(pw, axis=0) < -1e4
    dumps = (falling[1:] & ~falling[:-1]).sum(axis=0)
    hz = dumps / (on.sum() * 1e-3)
    assert ((hz > 1.5) & (hz < 16.0)).all(), hz  # a production ABS cycles at a few Hz


def test_without_abs_the_wheels_lock():
    res = _run(duration_s=1.6, abs_on=False)
    assert (-res.truth["slip"][-100:] > 0.9).all()


def test_split_mu_yaws_the_car_towards_the_high_friction_side_and_the_driver_holds_it():
    free = _run(duration_s=2.0, mu=[0.8, 0.2, 0.8, 0.2], pressure_bar=80.0, speed_kph=60.0)
    held = _run(
        duration_s=2.0,
        mu=[0.8, 0.2, 0.8, 0.2],
        pressure_bar=80.0,
        speed_kph=60.0,
        hold_heading=True,
    )
    heading_free = float(np.sum(free.sensors["yaw_rate_radps"]) * 1e-3)
    heading_held = float(np.sum(held.sensors["yaw_rate_radps"]) * 1e-3)
    # left wheels brake harder: the car turns left (ISO: positive)
    assert heading_free > math.radians(5.0)
    assert abs(heading_held) < 0.5 * heading_free
    assert np.min(held.sensors["swa_rad"]) < -math.radians(5.0)  # by steering right


def test_vehicle_file_is_the_parameter_set():
    p = cr.parameters(1)
    v = load_vehicle(ESCORT)
    assert v.m_empty_kg == pytest.approx(p.m, abs=0.01)
    assert v.lf_m + v.lr_m == pytest.approx(p.a + p.b, abs=1e-3)
    # the whole car's CG: the sprung CG's a/b moved by the unsprung masses at the axles
    assert v.lf_m == pytest.approx(p.a - (p.m_uf * p.a - p.m_ur * p.b) / p.m, abs=1e-3)
    gf, gr = cr.brake_gains_Nm_per_Pa(p)
    assert v.brake_gain_front_Nm_per_Pa == pytest.approx(gf, rel=1e-3)
    assert (gf + gr) * 2 * cr.Hydraulics().full_pressure_Pa == pytest.approx(
        p.m * p.R_w * p.longitudinal.a_max
    )


def test_sensors_are_noisy_quantised_and_another_draw_than_the_simulator():
    res = _run(duration_s=0.5, brake_at=None, noise=True)
    ax = res.sensors["ax_mps2"]
    assert 0.02 < float(np.std(ax)) < 0.2
    np.testing.assert_allclose(ax / 0.01, np.round(ax / 0.01), atol=1e-6)


SHORT_BRAKING = """
name = "short_braking"
duration_s = 8.0
stop_after_halt_s = 3.0           # standing long enough for the body to settle after the stop
mass_kg = 1800.0                # on the C-class: 158 kg of payload; on the Escort scaled to 1344 kg
initial_speed_kph = 0.0
[[driver]]
t_s = 0.0
action = "coast"                # parked first: the mass comes from the static deflections
[[driver]]
t_s = 0.6
action = "speed"
target_kph = 40.0
[[driver]]
t_s = 4.0
action = "brake"
pressure_bar = 150.0
ramp_s = 0.15
[road]
mu = 0.8
[sensors]
noise = true
seed = 5
"""


def test_evaluate_on_the_commonroad_plant_with_its_shipped_calibration(tmp_path, capsys):
    from brakesense.cli import main

    sc = tmp_path / "short_braking.toml"
    sc.write_text(SHORT_BRAKING)
    assert (
        main(
            [
                "evaluate",
                "--plant",
                "commonroad:1",
                "--scenario",
                str(sc),
                "--json",
                "--no-baseline",
            ]
        )
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    run = doc["short_braking"]
    # a user's scenario file keeps its masses (only the shipped ones are scaled to the car): 1800 kg
    # Escort
    assert run["vehicle"]["mass_true_kg"] == pytest.approx(1800.0)
    # Algorithm 1 on the plant's strut deflections, parked before driving off (what the braking
    # used)
    assert abs(run["vehicle"]["mass_braking_err_pct"]) < 0.5
    # the front wheels carry most of the braking and are estimated well; the rear wheels of this
    # plant are where brakesense does not generalize yet (README, "Two plants": 0.55-0.6 here)
    for w in ("FL", "FR"):
        assert run[w]["corr"] > 0.8 and run[w]["can_corr"] > 0.8, (w, run[w])
    for w in ("RL", "RR"):
        assert run[w]["corr"] > 0.4 and math.isfinite(run[w]["can_corr"]), (w, run[w])


def test_plant_choice_errors_name_the_fix(tmp_path):
    from brakesense.errors import ConfigError
    from brakesense.sim.plants import resolve_plants

    assert [p.name for p in resolve_plants("commonroad")] == ["commonroad:1", "commonroad:3"]
    assert [p.name for p in resolve_plants("commonroad", "commonroad_vw_vanagon")] == [
        "commonroad:3"
    ]
    with pytest.raises(ConfigError, match="commonroad:1"):
        resolve_plants("commonroad", "c_class")
    with pytest.raises(ConfigError, match="parameter sets are"):
        resolve_plants("commonroad:2")
    with pytest.raises(ConfigError, match="choose one of"):
        resolve_plants("carsim")


def test_accelerometers_read_gravity_along_the_tilted_body_and_zero_on_the_parked_empty_car():
    parked = _run(duration_s=0.5, speed_kph=0.0, brake_at=None, mass_kg=1225.89)
    assert abs(float(np.mean(parked.sensors["ax_mps2"]))) < 0.005
    data = {
        "name": "corner",
        "duration_s": 3.0,
        "vehicle": ESCORT,
        "mass_kg": 1300.0,
        "initial_speed_kph": 60.0,
        "driver": [{"t_s": 0.0, "action": "speed", "target_kph": 60.0}],
        "steering": {"t_s": [0.0, 0.5, 3.0], "swa_deg": [0.0, 60.0, 60.0]},
        "road": {"mu": 0.9},
    }
    res = cr.simulate(scenario_runs(data))[0]
    late = res.t_s > 2.0
    ay_true, ay_meas = res.truth["ay_mps2"][late].mean(), res.sensors["ay_mps2"][late].mean()
    assert ay_true > 2.0  # a left turn
    # the body rolls out of the turn (right side down): the sensor's left axis tilts up and reads
    # more
    assert ay_meas > ay_true + 0.05


def test_a_log_of_the_plant_replays_with_the_cars_calibration(tmp_path, capsys):
    from brakesense.cli import main

    log_file = tmp_path / "escort.log"
    assert (
        main(
            [
                "simulate",
                "fig12_mass_1780",
                "--plant",
                "commonroad:1",
                "--out",
                str(log_file),
                "--quiet",
            ]
        )
        == 0
    )
    cal = str(CALIBRATIONS / "commonroad_ford_escort" / "brakesense.toml")
    capsys.readouterr()
    assert (
        main(["replay", str(log_file), "--config", cal, "--json", "--out", str(tmp_path / "out")])
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    est = doc["files"][0]["estimates"]
    # fig12_mass_1780 on the Escort: 1780 kg scaled by 1225.89 / 1642
    assert est["mass_kg"] == pytest.approx(1780.0 * 1225.89 / 1642.0, rel=0.005)
    assert est["output_frames"] > 1000 and est["crc_errors"] == 0


def test_evaluate_prints_every_plant_and_a_summary_side_by_side(tmp_path, capsys):
    from brakesense.cli import main

    sc = tmp_path / "short_braking.toml"
    sc.write_text(SHORT_BRAKING)
    assert (
        main(
            [
                "evaluate",
                "--plant",
                "sim",
                "--plant",
                "commonroad:1",
                "--scenario",
                str(sc),
                "--no-baseline",
                "--no-can",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert out.count("Brake force over the braking phase") == 2
    summary = out[out.index("Plants side by side") :].splitlines()
    assert [line.split()[0] for line in summary[2:4]] == ["sim", "commonroad:1"]


def test_calibrate_the_escort_from_its_vehicle_file_then_evaluate_and_replay_with_that_folder(
    tmp_path, capsys
):
    """The issue's "done": calibrate parameter set 1's vehicle file; evaluate --plant commonroad and
    replay take DIR/brakesense.toml unchanged (tiny training design: this checks the workflow, not
    the accuracy)."""
    from brakesense.cli import main
    from brakesense.vehicle import VEHICLE_DIR

    out = tmp_path / "escort"
    assert (
        main(
            [
                "calibrate",
                str(VEHICLE_DIR / f"{ESCORT}.toml"),
                "--out",
                str(out),
                "--design",
                "tiny",
                "--quiet",
            ]
        )
        == 0
    )
    cfg = str(out / "brakesense.toml")
    sc = tmp_path / "short_braking.toml"
    sc.write_text(SHORT_BRAKING)
    capsys.readouterr()
    assert (
        main(
            [
                "evaluate",
                "--plant",
                "commonroad",
                "--config",
                cfg,
                "--scenario",
                str(sc),
                "--json",
                "--no-baseline",
            ]
        )
        == 0
    )
    # one plant: the car the configuration is
    run = json.loads(capsys.readouterr().out)["short_braking"]
    assert abs(run["vehicle"]["mass_braking_err_pct"]) < 0.5
    log_file = tmp_path / "escort.log"
    assert (
        main(["simulate", str(sc), "--plant", "commonroad:1", "--out", str(log_file), "--quiet"])
        == 0
    )
    capsys.readouterr()
    assert (
        main(
            ["replay", str(log_file), "--config", cfg, "--json", "--out", str(tmp_path / "replay")]
        )
        == 0
    )
    est = json.loads(capsys.readouterr().out)["files"][0]["estimates"]
    assert est["mass_kg"] == pytest.approx(1800.0, rel=0.01)  # a user's scenario keeps its 1800 kg
