"""Evaluation: eq. 29, NRMSE, the braking phase, the baseline observer, and end-to-end runs with the
shipped model."""

import functools
import json
import math

import numpy as np
import pytest
from simcache import straight_brake

from brakesense.estimation import DEFAULT_MODEL_PATH, Estimator, EstimatorConfig
from brakesense.evaluation.baseline import (
    butter2_coeffs,
    hydraulic_lag,
    lowpass,
    wheel_dynamics_observer,
)
from brakesense.evaluation.evaluate import (
    PAPER_CORRELATION,
    PAPER_MIN_CORRELATION,
    TARGETS,
    evaluate,
    evaluate_run,
    format_table,
    format_targets,
    target_summary,
    to_json,
)
from brakesense.evaluation.metrics import (
    braking_phase,
    convergence_time,
    correlation,
    correlation_eq29,
    force_score,
    friction_score,
    nrmse,
    run_braking_phase,
    score_frames,
)
from brakesense.evaluation.sources import samples_from_sim, sensors_to_samples
from brakesense.sim.engine import simulate
from brakesense.sim.scenario import SCENARIO_DIR, load_scenario, scenario_runs
from brakesense.units import BAR, KPH, WHEELS
from brakesense.vehicle import load_vehicle

needs_model = pytest.mark.skipif(
    not DEFAULT_MODEL_PATH.is_file(), reason="no shipped friction model (brakesense train)"
)


@pytest.fixture(scope="module")
def short_fig12(tmp_path_factory):
    """A shipped Fig. 12 mass scenario cut to 3 s (2 s parked, 1 s pulling away), under its own
    name: the mass converges at rest within 0.3 s, so the rest of the 8 s run only costs simulation
    time."""
    d = tmp_path_factory.mktemp("fig12")

    def make(name: str):
        src = (SCENARIO_DIR / f"{name}.toml").read_text()
        assert "duration_s = 8.0" in src
        path = d / f"{name}.toml"
        path.write_text(src.replace("duration_s = 8.0", "duration_s = 3.0"))
        return str(path)

    return make


# --- eq. 29 and NRMSE
# --------------------------------------------------------------------------------
def test_correlation_hand_computed():
    # n = 4, Sx = 10, Sy = 15, Sxy = 41, Sxx = 30, Syy = 61
    # C = (4*41 - 10*15) / sqrt((4*30 - 100) (4*61 - 225)) = 14 / sqrt(20 * 19)
    x, y = [1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 5.0, 4.0]
    want = 14.0 / math.sqrt(380.0)
    assert correlation_eq29(x, y) == pytest.approx(want, rel=1e-12)
    assert correlation(x, y) == pytest.approx(want, rel=1e-12)
    assert correlation(x, [-v for v in y]) == pytest.approx(-want, rel=1e-12)
    # scale and offset invariant
    assert correlation(x, [3.0 * v + 7.0 for v in x]) == pytest.approx(1.0)


def test_correlation_matches_numpy_corrcoef():
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.normal(-2000.0, 800.0, 5000)  # brake forces of a few kN
        y = 0.8 * x + rng.normal(0.0, 300.0, x.size) + 150.0
        assert correlation(x, y) == pytest.approx(np.corrcoef(x, y)[0, 1], abs=1e-12)
        assert correlation_eq29(x, y) == pytest.approx(np.corrcoef(x, y)[0, 1], abs=1e-7)


def test_correlation_degenerate_cases():
    assert math.isnan(correlation([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]))
    assert math.isnan(correlation([1.0, 2.0], [1.0, float("nan")]))
    with pytest.raises(ValueError):
        correlation([1.0, 2.0], [1.0, 2.0, 3.0])


def test_nrmse_hand_computed():
    # errors (0, 0, 0, 2): RMSE = sqrt(4/4) = 1; range of the truth = 3
    assert nrmse([0.0, 1.0, 2.0, 3.0], [0.0, 1.0, 2.0, 5.0]) == pytest.approx(1.0 / 3.0)
    assert nrmse([0.0, -4000.0], [0.0, -4000.0]) == 0.0
    assert math.isnan(nrmse([5.0, 5.0], [1.0, 2.0]))


def test_convergence_time():
    t = np.arange(0, 1.0, 0.01)
    est = 1000.0 + 500.0 * np.exp(-t / 0.05)  # enters +/-1 % (10 kg) at 0.05 ln(50) = 0.196 s
    assert convergence_time(t, est, 1000.0) == pytest.approx(0.2, abs=0.011)
    est2 = est.copy()
    est2[50] = 1100.0  # leaves the band once at 0.5 s: converged only after that
    assert convergence_time(t, est2, 1000.0) == pytest.approx(0.51)
    assert math.isnan(convergence_time(t, np.full(t.size, 1200.0), 1000.0))
    assert convergence_time(t, np.full(t.size, 1000.0), 1000.0) == 0.0


def test_braking_phase_uses_commanded_pressure_and_motion(sim_one):
    r = sim_one(straight_brake(mu=0.8, speed_kph=40.0))
    p = r.truth["p_cmd_Pa"]  # the driver's command, noise-free
    assert p[r.t_s < 0.3].max() == 0.0
    # half-way up the ramp
    assert p[np.searchsorted(r.t_s, 0.375)] == pytest.approx(75.0 * BAR, rel=0.01)
    assert p[-1] == pytest.approx(150.0 * BAR)
    ph = braking_phase(p, r.truth["vx_mps"])
    assert not ph[r.t_s < 0.3].any()
    assert not ph[r.truth["vx_mps"] <= 1.0 * KPH].any()
    assert ph.sum() > 500
    assert np.array_equal(run_braking_phase(r.truth, r.sensors), ph)
    # a recording made before the truth carried the command: the master-pressure channel
    old = {k: v for k, v in r.truth.items() if k != "p_cmd_Pa"}
    assert np.array_equal(
        run_braking_phase(old, r.sensors),
        braking_phase(r.sensors["p_master_Pa"], r.truth["vx_mps"]),
    )


def test_the_scorer_counts_an_invalid_force_as_zero_and_friction_only_where_valid():
    phase = np.array([False, True, True, True, True, False])
    fx_true = np.array([0.0, 1000.0, 2000.0, 3000.0, 4000.0, 0.0])
    corr, err = force_score(fx_true, fx_true, phase)
    assert corr == pytest.approx(1.0) and err == pytest.approx(0.0)
    corr_nan, _ = force_score(fx_true, np.array([0, 1000, np.nan, 3000, 4000, 0.0]), phase)
    corr_zero, _ = force_score(fx_true, np.array([0, 1000, 0.0, 3000, 4000, 0.0]), phase)
    assert corr_nan == corr_zero < 1.0  # what the system output counts, invalid included
    mu_true = np.full(6, 0.8)
    mu_est = np.array([0.0, 0.7, 0.9, 5.0, np.nan, 0.0])
    valid = np.array([True, True, True, False, True, True])
    mae, coverage = friction_score(mu_true, mu_est, valid, phase)
    assert mae == pytest.approx(0.1) and coverage == pytest.approx(0.5)  # ticks 1 and 2 of 4
    assert math.isnan(force_score(fx_true, fx_true, np.zeros(6, bool))[0])
    assert math.isnan(friction_score(mu_true, mu_est, np.zeros(6, bool), phase)[0])


def test_demo_replay_and_evaluate_score_the_same_frames_alike(sim_one):
    """The frames-based report (demo, replay) and evaluate's CAN-path figures are one definition:
    on estimates held between 10 ms frames that equal the truth, both give correlation 1 and MAE 0
    where valid."""
    from types import SimpleNamespace

    r = sim_one(straight_brake(mu=0.8, speed_kph=40.0))
    step = 10  # 10 ms frames of 1 ms truth
    k = np.arange(0, r.n, step)
    rows = []
    for j in k:
        t_us = int(round(r.t_s[j] * 1e6))
        fx = {f"Fx_{w}": float(r.truth["fx_N"][j, i]) for i, w in enumerate(WHEELS)}
        mu = {f"Mu_{w}": float(r.truth["mu"][j, i]) for i, w in enumerate(WHEELS)}
        mu.update({f"MuValid_{w}": 1.0 for w in WHEELS})
        mass = {"Mass": r.spec.mass_kg, "MassValid": 1.0, "Mode": 5.0}
        for name, values in (("BS_BrakeForce", fx), ("BS_Mu", mu), ("BS_Mass", mass)):
            rows.append(SimpleNamespace(name=name, t_us=t_us, values=values))
    m = score_frames(rows, r)
    assert set(m["wheels"]) == set(WHEELS)
    for w in WHEELS:
        assert m["wheels"][w]["fx_corr"] == pytest.approx(1.0)
        assert m["wheels"][w]["mu_mae"] == pytest.approx(0.0)
    ph = run_braking_phase(r.truth, r.sensors)
    assert m["brake_samples"] == int(ph[k].sum())
    assert m["mass_error_pct"] == pytest.approx(0.0)


# --- sample source
# --------------------------------------------------------------------------------------
def test_sensor_to_sample_mapping():
    n = 5
    sensors = {
        k: np.zeros(n) for k in ("vx_mps", "ax_mps2", "ay_mps2", "yaw_rate_radps", "swa_rad")
    }
    sensors["omega_radps"] = np.ones((n, 4))
    sensors["p_master_Pa"] = np.array([0.0, 0.5, 1.0, 1.01, 40.0]) * BAR
    s = sensors_to_samples(sensors)
    assert s["brake_on"].tolist() == [False, False, False, True, True]  # brake switch: > 1 bar
    np.testing.assert_array_equal(s["brake_pressure_Pa"], sensors["p_master_Pa"])
    assert s["deflection_m"].shape == (n, 4) and np.isnan(s["deflection_m"]).all()
    sensors["defl_m"] = np.full((n, 4), 0.1)
    assert (sensors_to_samples(sensors)["deflection_m"] == 0.1).all()


# --- baseline
# ---------------------------------------------------------------------------------------------
def test_butterworth_coefficients_and_dc_gain():
    b, a = butter2_coeffs(20.0, 0.001)
    assert sum(b) / sum(a) == pytest.approx(1.0)
    # magnitude at the cut-off is 1/sqrt(2)
    z = np.exp(1j * 2 * np.pi * 20.0 * 0.001)
    h = (b[0] + b[1] / z + b[2] / z**2) / (a[0] + a[1] / z + a[2] / z**2)
    assert abs(h) == pytest.approx(1 / math.sqrt(2), rel=1e-9)
    assert np.allclose(lowpass(np.full((100, 4), 3.0), 20.0, 0.001), 3.0)


def test_wheel_dynamics_observer_inverts_the_wheel_equation():
    veh = load_vehicle()
    dt = 0.001
    t = np.arange(0.0, 1.0, dt)
    fx_true = np.array([-3000.0, -2900.0, -1500.0, -1400.0])
    p = np.full((t.size, 4), 60.0 * BAR)
    kb = veh.brake_gain_Nm_per_Pa
    # J domega/dt = -r Fx - Kb p  ->  constant wheel deceleration
    domega = (-veh.r_eff_m * fx_true - kb * p[0]) / veh.j_wheel_kgm2
    omega = 80.0 + domega * t[:, None]
    fx = wheel_dynamics_observer(veh, omega, p, dt)
    np.testing.assert_allclose(fx[t > 0.2], np.broadcast_to(fx_true, fx[t > 0.2].shape), rtol=1e-6)


def test_hydraulic_lag_first_order():
    pm = np.full(2000, 100.0 * BAR)
    pw = hydraulic_lag(pm, 0.03, 0.001)
    k = 30  # after one time constant: 1 - 1/e
    assert pw[k - 1, 0] / pm[0] == pytest.approx(1 - math.exp(-1), abs=0.01)
    assert pw[-1, 3] == pytest.approx(pm[0], rel=1e-6)


# --- end to end with the shipped model -----------------------------------------------------------
@needs_model
def test_end_to_end_paper_like_braking():
    """Simulate a short full braking (1800 kg, 80 km/h, mu 0.8, ESC noise), run the estimator, score
    it."""
    d = straight_brake(mu=0.8, speed_kph=80.0, mass=1800.0, noise=True, seed=5)
    r = simulate(scenario_runs(d))[0]
    veh = load_vehicle()
    est = Estimator(veh)
    ev = evaluate_run(r, est)
    assert ev.has_braking
    for w in WHEELS:
        m = ev.metrics[w]
        # measured with the shipped model (seed 5): corr 0.61-0.79, NRMSE 0.14-0.16, mu MAE
        # 0.06-0.08 (the true force is nearly flat under ABS, so eq. 29 mostly scores the brake
        # onset and the last metres)
        assert m["corr"] > 0.5, (w, m)
        assert m["nrmse"] < 0.2, (w, m)
        assert m["mu_mae"] < 0.1, (w, m)
        assert m["mu_coverage"] > 0.8
        assert m["wdo_corr"] > 0.5
    v = ev.metrics["vehicle"]
    # starts at speed: mostly the nominal mass while braking (Algorithm 1 starts below 10 km/h)
    assert load_vehicle().m_empty_kg - 1.0 < v["mass_braking_kg"] < 1700.0
    assert v["mass_measured"] and abs(v["mass_err_pct"]) < 1.0
    # the estimator is deterministic: a second pass gives identical outputs
    ev2 = evaluate_run(r, est)
    assert np.array_equal(ev.est["fx_N"], ev2.est["fx_N"], equal_nan=True)
    # the pluggable sample source is what feeds the estimator
    calls = []

    def source(result):
        calls.append(result)
        return samples_from_sim(result)

    evaluate_run(r, est, source=source, with_baseline=False)
    assert calls == [r]
    table = format_table([ev])
    assert "corr" in table and "FL" in table
    js = to_json([ev])
    assert set(js[r.spec.name]) == set(WHEELS) | {"vehicle"}
    json.dumps(js, allow_nan=False)


@needs_model
def test_can_path_is_what_the_service_sends(sim_one):
    """The CAN path scores what the service puts on the bus: the run's DBC frames through the
    service core; its per-tick forces are those of the estimate frames the core sends (to the DBC's
    10 N resolution)."""
    from brakesense.evaluation.can_path import estimates_via_can
    from brakesense.service.config import load_config
    from brakesense.service.core import run_frames
    from brakesense.service.outputs import OutputDecoder
    from brakesense.sim.traffic import sensor_frames

    r = sim_one(straight_brake(mu=0.8, speed_kph=60.0, noise=True, seed=3))
    cfg = load_config()
    est = Estimator(load_vehicle())
    can = estimates_via_can(r, est, cfg)
    n = len(r.t_s)
    assert can.est["fx_N"].shape == (n, 4) and can.held_index.shape == (n, 4)
    # five 10 ms input messages (and the 20 ms suspension one)
    assert can.frames_in > 0.9 * 5 * n / 10
    assert np.isnan(can.est["fx_N"][0]).all()  # before the first frame: nothing estimated
    sent = run_frames(sensor_frames(r, cfg), cfg, estimator=Estimator(load_vehicle()))
    dec = OutputDecoder(cfg)
    checked = 0
    for f in sent:
        d = dec.decode(f)
        if d is not None and d.name == "BS_BrakeForce":
            k = int(round(f.t_us / 1000))
            fx = can.est["fx_N"][k]
            for i, w in enumerate(WHEELS):
                if d.values[f"FxValid_{w}"]:
                    assert d.values[f"Fx_{w}"] == pytest.approx(fx[i], abs=5.0 + 1e-6)
                    checked += 1
    assert checked > 1000
    # the held truth: each tick's value is the true force at the instant of the wheel speed it holds
    k = int(np.flatnonzero(can.held_index[:, 0] >= 0)[0]) + 500
    assert can.held_fx[k, 0] == r.truth["fx_N"][can.held_index[k, 0], 0]
    # at most one 10 ms cycle (+ the frame's time on the bus) old
    assert 0 <= k - can.held_index[k, 0] <= 11
    ev = evaluate_run(r, est, via_can=True, can_config=cfg)
    for w in WHEELS:
        m = ev.metrics[w]
        assert 0.5 < m["can_corr"] <= 1.0 and 0.9 < m["can_ceiling"] <= 1.0, (w, m)
        assert m["can_mu_mae"] < 0.1
    assert abs(ev.metrics["vehicle"]["can_mass_err_pct"]) < 1.0
    table = format_table([ev])
    # not a paper run
    assert (
        " CAN " in table and "ceil" in table and "through the CAN frames, worst wheel" not in table
    )
    js = to_json([ev])
    assert "can_corr" in js[r.spec.name]["FL"]


@needs_model
def test_a_run_at_another_time_step_skips_the_can_path(sim_one, caplog):
    r = sim_one(straight_brake(mu=0.8, speed_kph=30.0, duration_s=2.5, dt_s=0.0005))
    est = Estimator(load_vehicle(), EstimatorConfig(dt_s=0.0005))
    with caplog.at_level("WARNING"):
        ev = evaluate_run(r, est, with_baseline=False, via_can=True)
    assert ev.can is None and "not evaluated through the CAN frames" in caplog.text
    assert "can_corr" not in ev.metrics["FL"] and math.isfinite(ev.metrics["FL"]["corr"])
    assert " CAN " not in format_table([ev])


def test_targets_name_the_worst_wheel_and_a_nan_correlation_misses():
    from types import SimpleNamespace

    def run(name, corr):
        m = {
            w: {
                "corr": c,
                "mu_mae": 0.03,
                "can_corr": c - 0.1,
                "can_ceiling": 0.9,
                "can_mu_mae": 0.04,
            }
            for w, c in zip(WHEELS, corr)
        }
        return SimpleNamespace(scenario=name, has_braking=True, can=object(), metrics=m)

    evals = [
        run("fig15_split_mu_07_05", [0.99, 0.98, 0.97, 0.96]),
        run("fig16_split_mu_03_05", [0.99, 0.96, 0.955, 0.99]),
    ]
    s = target_summary(evals)
    assert (s["corr_min"], s["corr_worst"]) == (0.955, "fig16_split_mu_03_05 RL") and s[
        "can_ceiling_at_min"
    ] == 0.9
    assert "0.9550  (fig16_split_mu_03_05 RL;" in "\n".join(format_targets(evals))
    evals[0].metrics["FR"]["corr"] = math.nan  # an undefined correlation is no pass
    s = target_summary(evals)
    assert math.isnan(s["corr_min"]) and s["corr_worst"] == "fig15_split_mu_07_05 FR"
    assert "MISSED" in format_targets(evals)[1]


@needs_model
def test_mass_scenario_converges_within_1_percent(short_fig12):
    (ev,) = evaluate([short_fig12("fig12_mass_1980")])
    v = ev.metrics["vehicle"]
    assert v["mass_measured"] and abs(v["mass_err_pct"]) < 1.0
    assert v["mass_conv_s"] < 0.3
    assert not ev.has_braking


@needs_model
def test_sensor_seed_redraws_the_noise_of_the_same_manoeuvre(short_fig12):
    (a,) = evaluate([short_fig12("fig12_mass_1980")], with_baseline=False)
    (b,) = evaluate(
        [short_fig12("fig12_mass_1980")],
        with_baseline=False,
        sensor_seed=a.result.spec.sensors.seed + 1,
    )
    assert b.result.spec.sensors.seed == a.result.spec.sensors.seed + 1
    # the same manoeuvre
    np.testing.assert_array_equal(a.result.truth["vx_mps"], b.result.truth["vx_mps"])
    # another noise draw
    assert not np.array_equal(a.result.sensors["defl_m"], b.result.sensors["defl_m"])
    assert abs(b.metrics["vehicle"]["mass_err_pct"]) < 1.0


@functools.lru_cache(maxsize=1)
def _fig15():
    return evaluate(["fig15_split_mu_07_05"], with_baseline=False, via_can=True)[0]


@pytest.mark.slow
@needs_model
def test_fig15_split_mu_correlation_at_least_the_papers_minimum():
    """Split mu 0.7/0.5 with ABS: the paper's own minimum (0.87) on every wheel, and brakesense's
    target (0.95, measured 0.967-0.987 when this was written)."""
    ev = _fig15()
    assert set(PAPER_CORRELATION["fig15_split_mu_07_05"]) == set(WHEELS)
    corr = {w: ev.metrics[w]["corr"] for w in WHEELS}
    assert min(corr.values()) >= PAPER_MIN_CORRELATION, corr
    assert min(corr.values()) >= TARGETS["corr_min"], corr
    for w in WHEELS:
        assert ev.metrics[w]["paper_corr"] == PAPER_CORRELATION["fig15_split_mu_07_05"][w]
        assert ev.metrics[w]["mu_mae"] <= 0.08, (w, ev.metrics[w]["mu_mae"])
    # through the 10 ms CAN frames: measured 0.838-0.973 (RL, under ABS on the low side, is where
    # the frames' sampling costs most: their ceiling there is 0.896)
    can = {w: ev.metrics[w]["can_corr"] for w in WHEELS}
    assert min(can.values()) >= 0.8, can


@needs_model
def test_evaluate_cli_json(capsys, short_fig12):
    from brakesense.cli import main

    rc = main(["evaluate", "--scenario", short_fig12("fig12_mass_1780"), "--json"])
    assert rc == 0
    data = json.loads(capsys.readouterr().out)
    assert data["fig12_mass_1780"]["vehicle"]["mass_true_kg"] == 1780.0


@needs_model
def test_evaluate_cli_sensor_seed(capsys, short_fig12):
    from brakesense.cli import main

    short = short_fig12("fig12_mass_1780")
    assert main(["evaluate", "--scenario", short, "--json", "--sensor-seed", "3"]) == 0
    seeded = json.loads(capsys.readouterr().out)["fig12_mass_1780"]["vehicle"]
    assert main(["evaluate", "--scenario", short, "--json"]) == 0
    own = json.loads(capsys.readouterr().out)["fig12_mass_1780"]["vehicle"]
    assert seeded["mass_est_kg"] != own["mass_est_kg"]  # another noise draw reached the estimator
    assert main(["evaluate", "--scenario", "fig12_mass_1780", "--sensor-seed", "-1"]) == 2
    assert "--sensor-seed -1" in capsys.readouterr().err


@pytest.mark.parametrize(
    "arg", ["ESC_WheelSpeeds", "ESC_WheelSpeeds=0", "=5", "ESC_WheelSpeeds=fast"]
)
def test_evaluate_cli_bad_can_cycle_is_a_user_error(arg, capsys):
    from brakesense.cli import main

    rc = main(["evaluate", "--scenario", "fig12_mass_1780", "--can-cycle", arg])
    assert rc == 2
    assert "expected MESSAGE=MS" in capsys.readouterr().err


@needs_model
def test_a_faster_wheel_speed_cycle_raises_the_ceiling_and_plots_draw_both_paths(tmp_path, sim_one):
    """can_cycles_ms (the CLI's --can-cycle) sends a message faster on the CAN path: a 5 ms
    wheel-speed cycle samples the force twice as often, so the ceiling rises; the plots draw both
    paths."""
    from brakesense.evaluation.plots import write_plots

    r = sim_one(straight_brake(mu=0.8, speed_kph=60.0, noise=True, seed=3))
    est = Estimator(load_vehicle())
    slow = evaluate_run(r, est, with_baseline=False, via_can=True)
    fast = evaluate_run(
        r, est, with_baseline=False, via_can=True, can_cycles_ms={"ESC_WheelSpeeds": 5.0}
    )
    assert np.diff(np.flatnonzero(np.diff(fast.can.held_index[:, 0]) > 0)).max() <= 6
    for w in WHEELS:
        assert fast.metrics[w]["can_ceiling"] >= slow.metrics[w]["can_ceiling"]
    files = write_plots([fast], tmp_path)
    assert files and all(p.stat().st_size > 10_000 for p in files)


def test_evaluate_cli_bad_model_is_a_user_error(tmp_path, capsys):
    from brakesense.cli import main

    rc = main(["evaluate", "--scenario", "fig12_mass_1780", "--model", str(tmp_path / "none.onnx")])
    assert rc == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.slow
@needs_model
def test_full_evaluation_runs():
    evals = evaluate(via_can=True)
    names = {ev.scenario for ev in evals}
    assert set(PAPER_CORRELATION) <= names and any(n.startswith("eval_") for n in names)
    for ev in evals:  # every wheel of every paper scenario at least at the paper's own minimum
        if ev.scenario in PAPER_CORRELATION:
            for w in WHEELS:
                m = ev.metrics[w]
                assert m["corr"] >= PAPER_MIN_CORRELATION, (ev.scenario, w, m["corr"])
                # through the CAN frames: within 15 % of what the frames' sampling allows (measured:
                # 10 % at worst, Fig. 16 RR 0.722 of 0.803)
                assert m["can_corr"] >= 0.85 * m["can_ceiling"], (
                    ev.scenario,
                    w,
                    m["can_corr"],
                    m["can_ceiling"],
                )
    assert load_scenario("fig13_mu_transition_1800kg")
