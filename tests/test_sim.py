"""Physics of the simulator: checks a vehicle engineer would make, not shapes."""

import numpy as np
import pytest
from simcache import straight_brake

from brakesense.errors import ConfigError
from brakesense.sim.engine import simulate
from brakesense.sim.scenario import SCENARIO_DIR, load_scenario, scenario_runs
from brakesense.sprung_body import empty_static_deflections, static_spring_deflections
from brakesense.units import G
from brakesense.vehicle import load_vehicle

STANDSTILL = {"duration_s": 0.5, "driver": [{"t_s": 0.0, "action": "coast"}], "road": {"mu": 0.9}}


def braking_window(r, v_min=3.0):
    """Samples after the brake ramp while the car is faster than v_min (ABS still in charge)."""
    t, vx = r.t_s, r.truth["vx_mps"]
    return (t > 0.6) & (vx > v_min)


def test_static_vertical_loads_sum_to_weight(sim_one):
    for mass in (1642.0, 2100.0):
        r = sim_one({**STANDSTILL, "mass_kg": mass})
        fz = r.truth["fz_N"]
        np.testing.assert_allclose(fz.sum(axis=1), mass * G, rtol=1e-5)
        # Front axle carries more of the empty car (CG nearer the front axle: lf < lr).
        assert fz[0, :2].sum() > fz[0, 2:].sum()


def test_static_deflection_follows_payload_over_stiffness(sim_one):
    veh = load_vehicle()
    k, e = np.asarray(veh.k_spring_N_per_m), np.asarray(veh.e_projection)
    base = sim_one({**STANDSTILL, "mass_kg": veh.m_empty_kg}).sensors["defl_m"][0]
    np.testing.assert_allclose(base, veh.s0_m, atol=2e-6)  # shipped calibration = empty car at rest
    for payload in (150.0, 400.0):
        loaded = sim_one({**STANDSTILL, "mass_kg": veh.m_empty_kg + payload}).sensors["defl_m"][0]
        ds = loaded - base
        assert np.all(ds > 0)
        # eq. 14 summed over the corners: sum k_i e_i ds_i = payload * g
        assert (k * e * ds).sum() == pytest.approx(payload * G, rel=1e-4)


def test_payload_at_rear_compresses_rear_more():
    veh = load_vehicle()
    s = static_spring_deflections(veh, 300.0, (-1.2, 0.0, 0.6)) - empty_static_deflections(veh)
    assert s[2] > s[0] and s[3] > s[1]


def test_sum_of_longitudinal_forces_is_mass_times_acceleration(sim_one):
    veh = load_vehicle()
    r = sim_one(straight_brake(mu=0.8))
    dt = 0.001
    vx = r.truth["vx_mps"].astype(float)
    sel = braking_window(r)[:-1]
    m_ax = r.spec.mass_kg * np.diff(vx) / dt
    drag = 0.5 * veh.air_density_kg_m3 * veh.cd_a_m2 * vx[:-1] ** 2
    sum_fx = r.truth["fx_N"][:-1].astype(float).sum(axis=1) - drag
    np.testing.assert_allclose(m_ax[sel], sum_fx[sel], rtol=2e-3, atol=5.0)


@pytest.mark.parametrize("mu", [0.8, 0.3])
def test_abs_decelerates_near_the_friction_limit_without_exceeding_it(sim_one, mu):
    r = sim_one(straight_brake(mu=mu, speed_kph=50.0))
    sel = braking_window(r)
    decel = -r.truth["ax_mps2"][sel]
    assert decel.mean() >= 0.85 * mu * G
    # The tire's peak mu grows a little at low load (PDX2), so allow 3 % over the nominal mu.
    assert decel.max() <= 1.03 * mu * G


def test_wheels_lock_without_abs_and_not_with_it(sim_one):
    locked = sim_one(straight_brake(mu=0.5, abs_=False, speed_kph=50.0))
    sel = braking_window(locked)
    assert (locked.sensors["omega_radps"][sel] < 0.1).all(axis=0).sum() >= 2
    assert (locked.truth["slip"][sel] < -0.9).mean() > 0.5
    with_abs = sim_one(straight_brake(mu=0.5, abs_=True, speed_kph=50.0))
    sel = braking_window(with_abs)
    assert not (with_abs.sensors["omega_radps"][sel] < 0.1).any()
    # ABS stops shorter than locked wheels on the same road.
    assert with_abs.t_s[-1] < locked.t_s[-1]


def test_split_mu_braking_yaws_towards_the_high_mu_side(sim_one):
    r = sim_one(straight_brake(mu=[0.8, 0.3, 0.8, 0.3], speed_kph=100.0, duration_s=3.0))
    sel = braking_window(r)
    yaw = r.sensors["yaw_rate_radps"][sel]
    assert yaw.max() > 0.02  # left (high mu) brakes harder: yaw to the left, positive
    assert abs(yaw.min()) < yaw.max()
    fx = r.truth["fx_N"][sel]
    assert fx[:, 0].mean() < fx[:, 1].mean()  # more braking force on the high-mu left front


def test_patch_reaches_front_wheels_before_rear(sim_one):
    d = straight_brake(mu=0.9, speed_kph=60.0)
    d["road"]["patch"] = [{"start_m": 8.0, "end_m": 30.0, "mu": 0.2, "side": "both"}]
    r = sim_one(d)
    mu = r.truth["mu"]
    first = [int(np.argmax(mu[:, j] < 0.5)) for j in range(4)]
    assert first[0] == first[1] < first[2] == first[3]
    veh = r.spec.vehicle
    x = r.truth["x_m"]
    assert x[first[2]] - x[first[0]] == pytest.approx(veh.wheelbase_m, abs=0.05)


def test_step_change_during_braking_changes_deceleration(sim_one):
    d = straight_brake(mu=0.9, speed_kph=100.0, duration_s=2.6)
    d["road"]["change"] = [{"t_s": 1.5, "mu": 0.2}]
    r = sim_one(d)
    ax = r.truth["ax_mps2"]
    assert -ax[(r.t_s > 1.0) & (r.t_s < 1.5)].mean() > 0.8 * G
    assert -ax[(r.t_s > 2.0) & (r.t_s < 2.5)].mean() == pytest.approx(0.2 * G, rel=0.15)


def test_same_seed_same_output_other_seed_other_noise():
    # two separate simulate() calls (not the session's shared runs): the same seed must draw the
    # same noise
    def run(seed):
        return simulate(scenario_runs(straight_brake(speed_kph=40.0, noise=True, seed=seed)))[0]

    a, b, c = run(5), run(5), run(6)
    for k in a.sensors:
        np.testing.assert_array_equal(a.sensors[k], b.sensors[k])
    assert not np.array_equal(a.sensors["vx_mps"], c.sensors["vx_mps"])
    np.testing.assert_array_equal(a.truth["fx_N"], c.truth["fx_N"])  # noise never feeds the physics


def test_batch_equals_single_runs(sim_one):
    d = straight_brake(speed_kph=40.0, noise=True, seed=2)
    d["sweep"] = {"road.mu": [0.3, 0.9]}
    batch = simulate(scenario_runs(d))
    single = sim_one(straight_brake(mu=0.9, speed_kph=40.0, noise=True, seed=2))
    np.testing.assert_allclose(batch[1].truth["fx_N"], single.truth["fx_N"], rtol=1e-6, atol=1e-3)
    assert batch[0].t_s[-1] > batch[1].t_s[-1]  # low mu stops later; each run keeps its own length


def test_mild_steering_while_braking_builds_lateral_acceleration(sim_one):
    d = straight_brake(mu=0.9, speed_kph=80.0)
    d["steering"] = {"t_s": [0.0, 0.2], "swa_deg": [0.0, 15.0]}
    r = sim_one(d)
    sel = braking_window(r, 5.0)
    assert r.truth["ay_mps2"][sel].mean() > 0.3
    assert r.sensors["yaw_rate_radps"][sel].mean() > 0.0
    # Outer (right) wheels carry more load in a left turn.
    assert (r.truth["fz_N"][sel, 1] > r.truth["fz_N"][sel, 0]).mean() > 0.9


def test_every_shipped_scenario_parses():
    files = sorted(SCENARIO_DIR.glob("*.toml"))
    assert len(files) >= 9
    counts = {f.stem: len(load_scenario(f)) for f in files}
    assert counts["training_set"] == 90


@pytest.mark.parametrize(
    "bad, fragment",
    [
        ({"duration_s": 1.0, "bogus": 1}, "unknown scenario key"),
        ({"duration_s": 1.0, "road": {"mu": 3.0}}, "mu values must lie"),
        ({"duration_s": 1.0, "driver": [{"action": "fly"}]}, "action 'fly'"),
        ({"duration_s": 1.0, "mass_kg": 900.0}, "below the vehicle's empty mass"),
        ({"duration_s": 1.0, "vehicle": "no_such_car"}, "vehicle 'no_such_car' not found"),
        ({"duration_s": 1.0, "sensors": {"noise_std": {"speedo": 1.0}}}, "not a sensor signal"),
        ({"duration_s": 1.0, "sweep": {"driver.7.target_kph": [1.0]}}, "does not exist"),
    ],
)
def test_bad_scenarios_say_what_is_wrong(bad, fragment):
    with pytest.raises(ConfigError, match=fragment):
        scenario_runs(bad)


def test_missing_scenario_file_lists_shipped_ones():
    with pytest.raises(ConfigError, match="fig13_mu_transition_1800kg"):
        load_scenario("nope.toml")


@pytest.mark.slow
def test_every_shipped_scenario_simulates(tmp_path):
    for f in sorted(SCENARIO_DIR.glob("*.toml")):
        results = simulate(load_scenario(f))
        for r in results:
            assert np.isfinite(r.truth["fx_N"]).all(), f.stem
            assert (r.truth["vx_mps"] >= 0).all()


def test_abs_tuning_fixed_thresholds_hold_the_slip_the_scenario_names():
    from brakesense.sim.engine import simulate
    from brakesense.sim.scenario import scenario_runs

    def run(tuning):
        data = {
            "name": "t",
            "duration_s": 2.0,
            "initial_speed_kph": 80.0,
            "road": {"mu": 0.3},
            "driver": [{"t_s": 0.0, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.1}],
        }
        if tuning:
            data["abs_tuning"] = tuning
        return simulate(scenario_runs(data))[0]

    own, fixed = (
        run({}),
        run({"strategy": "fixed", "slip_dump": 0.12, "slip_build": 0.08, "select_low": False}),
    )
    on = own.t_s > 0.5
    p90_own = float(np.percentile(-own.truth["kappa"][on], 90))
    p90_fixed = float(np.percentile(-fixed.truth["kappa"][on], 90))
    assert p90_own < 0.06  # held around the peak slip of mu 0.3 (about 4 %)
    assert 0.10 < p90_fixed < 0.15  # let run past the peak up to the fixed dump threshold of 12 %
    with pytest.raises(ConfigError, match="slip_build must be below slip_dump"):
        scenario_runs({"duration_s": 1.0, "abs_tuning": {"slip_dump": 0.1, "slip_build": 0.2}})
    with pytest.raises(ConfigError, match="strategy"):
        scenario_runs({"duration_s": 1.0, "abs_tuning": {"strategy": "bosch"}})


def test_abs_tuning_mistakes_are_one_line_errors():
    base = {"duration_s": 1.0}
    with pytest.raises(ConfigError, match="needs slip_dump and slip_build"):
        scenario_runs({**base, "abs_tuning": {"strategy": "fixed"}})
    with pytest.raises(ConfigError, match="slip ratio"):
        scenario_runs(
            {**base, "abs_tuning": {"strategy": "fixed", "slip_dump": 1.2, "slip_build": 0.8}}
        )
    with pytest.raises(ConfigError, match="true or false"):
        scenario_runs({**base, "abs_tuning": {"select_low": "false"}})


@pytest.mark.parametrize(
    "bad, fragment",
    [
        ({"road": {"mu_": 0.3}}, "did you mean 'mu'"),
        ({"driver": [{"action": "brake", "presure_bar": 100.0}]}, "did you mean 'pressure_bar'"),
        ({"sensors": {"noize": True}}, "did you mean 'noise'"),
        ({"road": {"change": [{"t_s": 1.0, "mu": 0.3, "wheel": ["FL"]}]}}, "did you mean 'wheels'"),
        (
            {"road": {"patch": [{"start_m": 1.0, "end_m": 2.0, "mu": 0.3, "sides": "left"}]}},
            "did you mean 'side'",
        ),
    ],
)
def test_a_typo_inside_a_scenario_table_is_an_error_with_the_closest_key(bad, fragment):
    with pytest.raises(ConfigError, match=fragment):
        scenario_runs({"duration_s": 1.0, **bad})
