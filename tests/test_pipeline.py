"""The integrated estimator (Sec. 7): modes, mass -> loads, friction windows -> ANN, brake force,
determinism."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from test_friction import default_metadata, make_friction_onnx, random_weights

from brakesense.errors import FrictionModelError, FrictionModelNotFound, TireMapError
from brakesense.estimation.brake_force import brake_forces
from brakesense.estimation.force_balance import ForceBalanceConfig
from brakesense.estimation.friction import (
    DEFAULT_FEATURES,
    DEFAULT_MODEL_PATH,
    ConstantFriction,
    FrictionANN,
    ann_inputs,
    reference_forward,
)
from brakesense.estimation.friction_window import FrictionWindowConfig
from brakesense.estimation.pipeline import (
    Estimate,
    Estimator,
    EstimatorConfig,
    Mode,
    SensorSample,
    WheelFlag,
    extract_windows,
    run_offline,
)
from brakesense.estimation.signal_checks import SignalCheckConfig
from brakesense.estimation.tire_map import TireMap
from brakesense.units import BAR, G
from brakesense.vehicle import VehicleParams

P = VehicleParams()
DS = 0.01
M_TRUE = 1642.0 + 1332.8 / 9.80665  # see test_mass.py
SLIP = -0.05
DECEL = 6.1
T_BRAKE = 1.0


# The hand-computed checks follow the paper's arithmetic on the bus speed itself: speed filter off.
# The synthetic scenario steps speed, deceleration and steering within one tick, which no car does:
# the input checks (signal_checks, tested on their own) would rightly flag it, so they are off here.
NO_CHECKS = SignalCheckConfig(enabled=False)
PAPER = EstimatorConfig.paper(signal_checks=NO_CHECKS)


def prior_mu(ax, slip):
    """The estimator's mu without a valid estimate: max(|ax|/g, |slip|/p_peak), within [mu_min,
    mu_prior=1]."""
    from brakesense.estimation.brake_force import MU_MIN

    bound = np.maximum(abs(ax) / G, np.abs(np.asarray(slip)) / TireMap.load().peak_slip())
    return np.clip(bound, MU_MIN, 1.0)


def scenario(dt=0.001, t_end=5.3):
    """0-0.5 s standstill (payload on the springs), 0.5-1 s cruise at 25 m/s, braking at 6.1 m/s^2
    from 1 s with slip -0.05 on every wheel; SWA 30 deg for 2.0-2.1 s; NaN wheel speed for 2.5-2.505
    s."""
    t = np.arange(int(round(t_end / dt))) * dt
    vx = np.where(t < 0.5, 0.0, 25.0)
    braking = t >= T_BRAKE
    vx = np.where(braking, np.maximum(25.0 - DECEL * (t - T_BRAKE), 0.0), vx)
    ax = np.where(braking & (vx > 0), -DECEL, 0.0)
    slip = np.where(braking & (vx > 0), SLIP, 0.0)
    omega = np.repeat((vx * (1 + slip) / P.r_eff_m)[:, None], 4, axis=1)
    swa = np.where((t >= 2.0) & (t < 2.1), math.radians(30.0), 0.0)
    omega[(t >= 2.5) & (t < 2.505), 1] = np.nan
    return t, {
        "vx_mps": vx,
        "ax_mps2": ax,
        "ay_mps2": np.zeros_like(t),
        "yaw_rate_radps": np.zeros_like(t),
        "swa_rad": swa,
        "omega_radps": omega,
        "brake_on": braking,
        "brake_pressure_Pa": np.full_like(t, np.nan),
        "deflection_m": np.full((len(t), 4), DS),
    }


@pytest.fixture(scope="module")
def weights():
    return random_weights(7)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory, weights):
    return make_friction_onnx(tmp_path_factory.mktemp("m") / "friction.onnx", weights)


@pytest.fixture(scope="module")
def tmap():
    return TireMap.load()


@pytest.fixture(scope="module")
def run(model_path):
    est = Estimator(P, PAPER, model_path=model_path)
    t, s = scenario()
    return t, s, run_offline(est, s)


def test_missing_model_and_map_name_the_commands(tmp_path, model_path):
    with pytest.raises(FrictionModelNotFound, match="brakesense train"):
        Estimator(P, model_path=tmp_path / "none.onnx")
    with pytest.raises(TireMapError, match="brakesense tire-map --out"):
        Estimator(P, model_path=model_path, tire_map_path=tmp_path / "none.npz")


@pytest.mark.skipif(DEFAULT_MODEL_PATH.is_file(), reason="a default friction model is installed")
def test_missing_default_model_names_train_command():
    with pytest.raises(FrictionModelNotFound, match="brakesense train"):
        Estimator(P)


def test_window_and_v0_mode_must_match_the_model(tmp_path, weights):
    p = make_friction_onnx(tmp_path / "w10.onnx", weights, default_metadata(window_s=0.01))
    with pytest.raises(FrictionModelError, match="10 ms.*20 ms"):
        Estimator(P, model_path=p)
    Estimator(P, EstimatorConfig(friction=FrictionWindowConfig(window_s=0.01)), model_path=p)
    p2 = make_friction_onnx(
        tmp_path / "pw.onnx", weights, default_metadata(**{"brakesense.v0_mode": "per_window"})
    )
    with pytest.raises(FrictionModelError, match="V0 mode"):
        Estimator(P, model_path=p2)


def test_modes(run):
    t, _, out = run
    st = out["state"]

    def at(ts):
        return Mode(st[int(round(ts / 0.001))])

    assert at(0.2) == Mode.STANDSTILL_MASS
    assert at(0.7) == Mode.DRIVING
    assert at(1.05) == Mode.BRAKE_WAIT_TRIGGER  # 25 - 6.1*0.05 = 24.7 > 0.97*25 = 24.25
    assert at(1.2) == Mode.BRAKE_ESTIMATING
    assert at(2.05) == Mode.INACTIVE_STEERING
    assert at(2.502) == Mode.INVALID_INPUT
    assert at(5.0) == Mode.BRAKE_LOW_SPEED  # vx = 25 - 6.1*4 = 0.6 m/s < 5 km/h


def test_mass_feeds_loads(run):
    t, _, out = run
    k = int(0.7 / 0.001)
    assert out["mass_valid"][k] and not out["mass_active"][k]
    assert out["mass_kg"][k] == pytest.approx(M_TRUE, rel=1e-6)
    assert out["fz_N"][k].sum() == pytest.approx(M_TRUE * G, rel=1e-6)  # ax = ay = 0
    assert not out["mass_valid"][10] and out["mass_active"][10]


def test_prior_slip_is_low_passed_so_an_abs_overshoot_is_not_friction(tmap):
    # a wheel that jumps to 12 % slip at brake onset (an ABS cycle's first overshoot); ax small, so
    # the slip bound decides. Filters on V_x and slip off: the bound's slip is |slip| low-passed
    # over 20 ms, |s| (1 - (1 - dt/tau)^n) after n ticks, against the instantaneous |s| of the
    # paper configuration.
    n, s_w = 200, -0.12
    vx = np.full(n, 25.0)
    omega = np.full((n, 4), 25.0 / P.r_eff_m)
    omega[:, 0] *= 1 + s_w
    sig = {
        "vx_mps": vx,
        "ax_mps2": np.full(n, -0.5),
        "ay_mps2": np.zeros(n),
        "yaw_rate_radps": np.zeros(n),
        "swa_rad": np.zeros(n),
        "omega_radps": omega,
        "brake_on": np.ones(n, bool),
        "brake_pressure_Pa": np.full(n, np.nan),
        "deflection_m": np.full((n, 4), DS),
    }
    cfg = EstimatorConfig(
        vx_filter_tau_s=0.0,
        slip_filter_q_per_s=0.0,
        force_balance=ForceBalanceConfig(enabled=False),
    )
    out = run_offline(Estimator(P, cfg, ann=ConstantFriction(0.5), tire_map=tmap), sig)
    paper = run_offline(Estimator(P, PAPER, ann=ConstantFriction(0.5), tire_map=tmap), sig)
    p_peak = tmap.peak_slip()
    for k in (0, 9, 49):
        lp = 0.12 * (1 - (1 - 0.001 / 0.02) ** (k + 1))
        assert out["mu_used"][k, 0] == pytest.approx(max(lp / p_peak, 0.5 / G), rel=1e-9)
    assert paper["mu_used"][9, 0] == pytest.approx(0.12 / p_peak, rel=1e-9)
    assert out["mu_used"][9, 0] < 0.7 * paper["mu_used"][9, 0]


def test_prior_before_first_window_then_ann(run, weights):
    t, s, out = run
    k_wait = int(round(1.05 / 0.001))
    assert np.all(np.isnan(out["mu"][k_wait])) and np.all(np.isinf(out["mu_age_s"][k_wait]))
    assert not out["mu_valid"][k_wait].any()
    # -0.05 / 0.129 = 0.387 > 6.1 / g = 0.622? no: the deceleration bound 0.622 is the larger one
    assert out["mu_used"][k_wait] == pytest.approx(
        prior_mu(s["ax_mps2"][k_wait], out["slip"][k_wait])
    )
    assert out["mu_used"][k_wait] == pytest.approx([DECEL / G] * 4, rel=1e-3)
    assert np.all(out["wheel_flags"][k_wait] & WheelFlag.MU_PRIOR)
    # first window: 0.97 V0 = 24.25 reached after 0.75/6.1 = 0.12295 s -> samples 1.123 ... 1.142
    ready = np.flatnonzero(out["window_ready"])
    assert t[ready[0]] == pytest.approx(1.142)
    assert np.allclose(np.diff(t[ready[:20]]), 0.02)
    k = ready[0]
    x = ann_inputs(25.0, -DECEL, np.full(4, SLIP), out["mass_kg"][k])
    assert out["mu"][k] == pytest.approx(reference_forward(weights, x), abs=2e-5)
    assert np.all(out["mu_age_s"][k] == 0.0) and out["mu_valid"][k].all()
    assert np.all(out["wheel_flags"][k] & WheelFlag.MU_UPDATED)
    assert out["mu_age_s"][k + 7] == pytest.approx([0.007] * 4)
    assert np.all(out["mu_used"][k + 7] == out["mu"][k])


def test_brake_force_is_eq26_with_the_current_mu(run, tmap):
    t, s, out = run
    for ts in (1.05, 1.3, 3.0):
        k = int(round(ts / 0.001))
        expect = brake_forces(out["fz_N"][k], out["slip"][k], out["mu_used"][k], tmap)
        assert out["fx_N"][k] == pytest.approx(expect, rel=1e-12)
        assert np.all(out["fx_N"][k] < 0) and out["fx_valid"][k].all()
        assert out["slip"][k] == pytest.approx([SLIP] * 4, abs=1e-9)
    k = int(0.7 / 0.001)
    assert np.all(out["fx_N"][k] == 0.0) and out["fx_valid"][k].all() and not out["brake_active"][k]


def test_inactive_and_invalid_ticks(run):
    t, s, out = run
    k = int(round(2.05 / 0.001))
    assert not out["fx_valid"][k].any() and np.all(np.isfinite(out["fx_N"][k]))
    assert not out["window_ready"][
        int(2.0 / 0.001) : int(2.1 / 0.001)
    ].any()  # no sampling while steering
    k = int(round(2.502 / 0.001))
    assert np.all(np.isnan(out["fx_N"][k])) and not out["fx_valid"][k].any()
    assert np.all(np.isfinite(out["mu"][k]))  # held through the invalid ticks
    assert out["v0_mps"][k] == 25.0  # V0 kept


@pytest.mark.parametrize(
    "bad",
    [
        dict(vx_age_s=math.nan),
        dict(omega_age_s=[0.0, math.inf, 0.0, 0.0]),
        dict(omega_age_s=[0.0, 0.0, 0.0]),
    ],
)
def test_an_unknown_sample_age_is_invalid_input(bad):
    est = Estimator(P, EstimatorConfig(), ann=ConstantFriction(0.8))
    base = dict(
        vx_mps=20.0,
        ax_mps2=-3.0,
        ay_mps2=0.0,
        yaw_rate_radps=0.0,
        swa_rad=0.0,
        omega_radps=np.full(4, 19.0 / P.r_eff_m),
        brake_on=True,
    )
    assert est.step(SensorSample(**base)).state != Mode.INVALID_INPUT
    e = est.step(SensorSample(**base, **bad))
    assert e.state == Mode.INVALID_INPUT and np.all(np.isnan(e.fx_N))
    # and the next good sample goes on
    assert est.step(SensorSample(**base)).state != Mode.INVALID_INPUT


def test_mu_validity_expires_and_prior_returns(model_path):
    est = Estimator(
        P,
        EstimatorConfig.paper(mu_valid_max_age_s=0.5, signal_checks=NO_CHECKS),
        model_path=model_path,
    )
    t, s = scenario(t_end=2.0)
    s["brake_on"] = (t >= 1.0) & (t < 1.5)  # release after 0.5 s, keep rolling
    out = run_offline(est, s)
    last = np.flatnonzero(out["window_ready"])[-1]
    k_ok = last + 499
    k_old = last + 501
    assert out["mu_valid"][k_ok].all() and not out["mu_valid"][k_old].any()
    assert np.all(out["mu"][k_old] == out["mu"][last])  # value still held and reported
    assert out["mu_age_s"][k_old] == pytest.approx([0.501] * 4)
    assert out["mu_used"][k_old] == pytest.approx(prior_mu(s["ax_mps2"][k_old], out["slip"][k_old]))


def test_brake_from_pressure_only(model_path):
    est = Estimator(P, PAPER, model_path=model_path)
    base = dict(
        vx_mps=20.0,
        ax_mps2=-3.0,
        ay_mps2=0.0,
        yaw_rate_radps=0.0,
        swa_rad=0.0,
        omega_radps=np.full(4, 19.0 / P.r_eff_m),
    )
    e = est.step(SensorSample(**base, brake_on=False, brake_pressure_Pa=10 * BAR))
    assert e.brake_active and e.state == Mode.BRAKE_WAIT_TRIGGER and np.all(e.fx_N < 0)
    e = est.step(SensorSample(**base, brake_on=False, brake_pressure_Pa=math.nan))
    assert not e.brake_active and np.all(e.fx_N == 0.0)
    assert np.isnan(e.v0_mps)


def _same(a: dict, b: dict) -> bool:
    return all(np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f") for k in a)


def test_determinism_bit_identical(model_path):
    t, s = scenario(t_end=2.0)
    rng = np.random.default_rng(3)
    s["vx_mps"] = s["vx_mps"] + rng.normal(0, 0.03, len(t))
    s["omega_radps"] = s["omega_radps"] + rng.normal(0, 0.05, s["omega_radps"].shape)
    e1 = Estimator(P, model_path=model_path)
    e2 = Estimator(P, model_path=model_path)
    o1 = run_offline(e1, s)
    o2 = run_offline(e2, s)
    assert _same(o1, o2)
    e1.reset()
    assert _same(o1, run_offline(e1, s))
    assert o1["window_ready"].sum() > 10


def test_run_offline_validates_keys(model_path):
    est = Estimator(P, PAPER, model_path=model_path)
    t, s = scenario(t_end=0.01)
    with pytest.raises(ValueError, match="unknown sample keys"):
        run_offline(est, {**s, "speed": s["vx_mps"]})
    with pytest.raises(ValueError, match="missing sample keys"):
        run_offline(est, {k: v for k, v in s.items() if k != "ax_mps2"})
    with pytest.raises(ValueError, match="shape"):
        run_offline(est, {**s, "omega_radps": s["omega_radps"][:, :3]})
    minimal = {
        k: s[k]
        for k in ("vx_mps", "ax_mps2", "ay_mps2", "yaw_rate_radps", "swa_rad", "omega_radps")
    }
    out = run_offline(est, minimal)
    assert out["fx_N"].shape == (len(t), 4) and out["state"].dtype == np.int8


def test_extract_windows_matches_the_estimator(run):
    t, s, out = run
    w = extract_windows(P, s, PAPER)
    ready = np.flatnonzero(out["window_ready"])
    assert (
        np.allclose(w["t_s"], t[ready])
        and np.array_equal(w["index"], ready)
        and w["n_samples"] == 20
    )
    assert w["x"].shape == (len(ready), 4, 4)
    assert np.all(w["v0_mps"] == 25.0)
    assert np.allclose(w["decel_mps2"], -DECEL, rtol=1e-6)
    assert np.allclose(w["slip"], SLIP, atol=1e-9)
    w2 = extract_windows(P, s, PAPER, mass_kg=2000.0)
    assert np.allclose(w2["x"][:, :, 3], 2000.0 / DEFAULT_FEATURES.mass_kg)


def test_constant_friction_and_estimate_copy(tmap):
    # the observer off: the network's output is the estimate (with it, the force balance corrects
    # it)
    est = Estimator(
        P,
        EstimatorConfig(signal_checks=NO_CHECKS, mu_observer_q_per_s=0.0),
        ann=ConstantFriction(0.4),
        tire_map=tmap,
    )
    t, s = scenario(t_end=1.5)
    out = run_offline(est, s)
    k = np.flatnonzero(out["window_ready"])[0]
    assert np.all(out["mu"][k] == 0.4)
    e = est.estimate
    c = e.copy()
    c.mu[:] = 9.0
    assert not np.any(e.mu == 9.0)
    d = e.as_dict()
    assert d["state"] == Mode(e.state).name and len(d["fx_N"]) == 4
    json.dumps(d)
    assert isinstance(c, Estimate)


def test_other_sample_rate_gives_same_windows_in_time(model_path):
    cfg = EstimatorConfig(dt_s=0.0005, vx_filter_tau_s=0.0, friction=FrictionWindowConfig.paper())
    est = Estimator(P, cfg, model_path=model_path)
    t, s = scenario(dt=0.0005, t_end=1.5)
    out = run_offline(est, s)
    ready = np.flatnonzero(out["window_ready"])
    # 0.97 V0 after 0.12295 s -> first sample at 1.1230, 40 samples -> ends at 1.14250
    assert t[ready[0]] == pytest.approx(1.1425)
    assert np.allclose(np.diff(t[ready]), 0.02)


def test_real_ann_object_reused(model_path):
    ann = FrictionANN(model_path)
    est = Estimator(P, ann=ann)
    assert est.ann is ann


def _straight(vx: float, ax: float, wheel_mps: float, brake: bool) -> SensorSample:
    """Driving straight: bus speed, accelerometer, every wheel at ``wheel_mps`` on its rim."""
    return SensorSample(
        vx_mps=vx,
        ax_mps2=ax,
        ay_mps2=0.0,
        yaw_rate_radps=0.0,
        swa_rad=0.0,
        omega_radps=np.full(4, wheel_mps / P.r_eff_m),
        brake_on=brake,
    )


def _steady_pitch_rad(ax: float) -> float:
    """The estimator's own body pitch in a steady deceleration ``ax``."""
    probe = Estimator(P, EstimatorConfig(signal_checks=NO_CHECKS), ann=ConstantFriction(0.8))
    for _ in range(1500):
        probe.step(_straight(20.0, ax, 20.0, False))
    assert probe.load_transfer is not None
    return probe.load_transfer.pitch_rad


def test_speed_filter_removes_bus_noise_without_bias():
    """The complementary V_x filter: noisy 10 ms bus speed + accelerometer -> slip noise ~10x
    lower."""
    rng = np.random.default_rng(3)
    dt, n = 0.001, 3000
    t = np.arange(n) * dt
    v_true = 25.0 - 6.0 * t
    v_bus = v_true + rng.normal(0.0, 0.03, n)
    v_bus = v_bus[(np.arange(n) // 10) * 10]  # sample-and-hold of a 10 ms CAN cycle
    r_omega = v_true * 0.95  # 5 % braking slip
    # a body-fixed accelerometer: nose down it also reads g sin(pitch)
    ax_read = -6.0 - G * math.sin(_steady_pitch_rad(-6.0))
    outs = {}
    for tau in (0.0, 0.05):
        est = Estimator(P, EstimatorConfig(vx_filter_tau_s=tau), ann=ConstantFriction(0.8))
        slips = []
        for k in range(n):
            e = est.step(
                SensorSample(
                    vx_mps=v_bus[k],
                    ax_mps2=ax_read,
                    ay_mps2=0.0,
                    yaw_rate_radps=0.0,
                    swa_rad=0.0,
                    omega_radps=np.full(4, r_omega[k] / P.r_eff_m),
                    brake_on=True,
                )
            )
            slips.append(e.slip[0])
        outs[tau] = np.array(slips[500:])
    assert outs[0.0].std() > 2.5 * outs[0.05].std()
    # the bus speed is held for up to 10 ms while the car slows: ~0.03 m/s, i.e. < 0.4 % slip at 7
    # m/s
    assert outs[0.05].mean() == pytest.approx(-0.05, abs=0.004)


class _SequenceFriction(ConstantFriction):
    """Answers the given values in turn, the same for every wheel."""

    def __init__(self, values):
        super().__init__()
        self.values = list(values)
        self.calls = 0

    def predict_features(self, v0_mps, decel_mps2, slip, mass_kg):
        v = self.values[min(self.calls, len(self.values) - 1)]
        self.calls += 1
        return [v, v, v, v]


def test_friction_filter_is_an_ema_over_the_windows_of_a_braking():
    t, s = scenario(t_end=2.4)
    answers = [0.8, 0.4, 0.4] + [0.6] * 200
    # the low-pass is the friction filter with the observer off; alpha 0.02/0.08
    est = Estimator(
        P,
        EstimatorConfig(mu_filter_tau_s=0.08, signal_checks=NO_CHECKS, mu_observer_q_per_s=0.0),
        ann=_SequenceFriction(answers),
    )
    out = run_offline(est, s)
    ready = np.flatnonzero(out["window_ready"])
    mu = out["mu"][ready, 0]
    assert mu[:3] == pytest.approx(
        [0.8, 0.8 + 0.25 * (0.4 - 0.8), 0.7 + 0.25 * (0.4 - 0.7)], abs=1e-12
    )
    assert np.all(out["mu_used"][ready[1] : ready[2], 0] == mu[1])  # held between windows
    # SWA 30 deg for 2.0-2.1 s stops the windows for longer than 2.5 windows: the next one starts
    # afresh
    after = ready[t[ready] > 2.1][0]
    assert out["mu"][after, 0] == 0.6
    raw = run_offline(
        Estimator(
            P,
            EstimatorConfig(mu_filter_tau_s=0.0, signal_checks=NO_CHECKS, mu_observer_q_per_s=0.0),
            ann=_SequenceFriction(answers),
        ),
        s,
    )
    assert raw["mu"][ready[:3], 0] == pytest.approx([0.8, 0.4, 0.4])


@pytest.mark.parametrize(
    "name",
    [
        "vx_filter_tau_s",
        "vx_filter_bias_tau_s",
        "slip_filter_q_per_s",
        "wheel_speed_noise_mps",
        "slip_filter_jump_sigma",
        "mu_filter_tau_s",
        "prior_slip_tau_s",
        "mu_observer_q_per_s",
        "mu_observer_corr_s",
        "mu_yaw_rel_sigma",
        "mu_yaw_corr_s",
        "mu_track_rel_sigma",
    ],
)
def test_negative_filter_constant_is_refused(name):
    with pytest.raises(ValueError, match=f"EstimatorConfig.{name} must be >= 0"):
        EstimatorConfig(**{name: -0.01})


def test_a_learnt_accelerometer_error_needs_a_speed_filter_four_times_faster():
    EstimatorConfig(vx_filter_bias_tau_s=0.2)  # 4 x 0.05 s: critically damped
    for kw in ({"vx_filter_bias_tau_s": 0.1}, {"vx_filter_tau_s": 0.0, "vx_filter_bias_tau_s": 1}):
        with pytest.raises(ValueError, match="vx_filter_bias_tau_s must be 0 or >= 4"):
            EstimatorConfig(**kw)


def _slip_steps(vx, cfg, n=3, ages=None, settle=1):
    """Filtered slip per tick: ``settle`` ticks of slip 0, then ``n`` of -0.05, at constant speed
    ``vx`` (``ages``: the wheel-speed age on each tick, as the service passes held bus values
    on)."""
    est = Estimator(P, cfg, ann=ConstantFriction(0.8))
    out = []
    for k in range(settle + n):
        sl = 0.0 if k < settle else -0.05
        age = 0.0 if ages is None else ages[k]
        est.step(
            SensorSample(
                vx_mps=vx,
                ax_mps2=0.0,
                ay_mps2=0.0,
                yaw_rate_radps=0.0,
                swa_rad=0.0,
                omega_radps=np.full(4, vx * (1 + sl) / P.r_eff_m),
                brake_on=True,
                omega_age_s=np.full(4, age),
            )
        )
        out.append(est.slip_force[0])
    return out


def _kalman(vx, q, sigma, steps, jump_sigma=0.0, settle=1):
    """The scalar filter by hand: random walk (variance q per tick), measurement noise (sigma /
    vx)^2; ``settle`` samples of slip 0, then -0.05 with ``steps[j]`` ticks of prediction before
    each; the estimates."""
    r = (sigma / vx) ** 2
    x, p = 0.0, r  # the first sample is taken as it is
    xs = [x]
    for n, z in [(1, 0.0)] * (settle - 1) + [(n, -0.05) for n in steps]:
        p += n * q
        if jump_sigma and (z - x) ** 2 / jump_sigma**2 - r > p:
            p = (z - x) ** 2 / jump_sigma**2 - r
        g = p / (p + r)
        x += g * (z - x)
        p *= 1 - g
        xs.append(x)
    return xs


def test_slip_kalman_filter_gain_by_hand():
    cfg = EstimatorConfig(
        slip_filter_q_per_s=1e-3, wheel_speed_noise_mps=0.02, slip_filter_jump_sigma=0.0
    )
    q = 1e-3 * cfg.dt_s
    # the measurement noise grows as 1/V: 64 times the variance at 1/8 of the speed
    for vx in (
        20.0,
        2.5,
    ):
        assert _slip_steps(vx, cfg, 3) == pytest.approx(
            _kalman(vx, q, 0.02, [1, 1, 1]), rel=1e-9, abs=1e-15
        )
    fast, slow = _slip_steps(20.0, cfg, 1)[1], _slip_steps(2.5, cfg, 1)[1]
    assert -0.05 < fast < slow < 0.0  # less of the step comes through at low speed
    # no filter
    assert _slip_steps(2.5, EstimatorConfig.paper(), 1)[1] == pytest.approx(-0.05, rel=1e-12)


def test_slip_filter_updates_once_per_held_bus_sample():
    # a wheel speed held for 10 ticks (age 0, 1, ..., 9 ms) is one measurement, taken when it
    # arrived: the filter holds between arrivals, and the next arrival's gain has 10 ticks of
    # variance growth behind it
    cfg = EstimatorConfig(
        slip_filter_q_per_s=1e-3, wheel_speed_noise_mps=0.02, slip_filter_jump_sigma=0.0
    )
    ages = [(k % 10) * 1e-3 for k in range(31)]
    got = _slip_steps(20.0, cfg, 30, ages)
    want = _kalman(20.0, 1e-3 * cfg.dt_s, 0.02, [10, 10, 10])
    # the helper's slip steps on tick 1, but ticks 1-9 are tick 0's sample held (their age grows),
    # so the filter sees the step with the sample of tick 10
    assert got[:10] == pytest.approx([0.0] * 10, abs=1e-15)
    assert got[10:20] == pytest.approx([want[1]] * 10, rel=1e-9)
    assert got[20:30] == pytest.approx([want[2]] * 10, rel=1e-9)
    assert got[30] == pytest.approx(want[3], rel=1e-9)


def test_slip_filter_takes_a_jump_mostly_at_once():
    # at 2.5 m/s the settled filter passes ~12 % of a step (sigma of the noise 0.8 % of slip); a 5 %
    # step is 6 sigma of noise alone: with jump_sigma 3 the variance is raised so that the step sits
    # at 3 sigma and the gain is 1 - r 3^2 / 0.05^2 = 0.77
    cfg = EstimatorConfig(
        slip_filter_q_per_s=1e-3, wheel_speed_noise_mps=0.02, slip_filter_jump_sigma=3.0
    )
    q = 1e-3 * cfg.dt_s
    got = _slip_steps(2.5, cfg, 3, settle=300)
    assert got[299:] == pytest.approx(
        _kalman(2.5, q, 0.02, [1, 1, 1], 3.0, settle=300)[299:], rel=1e-9, abs=1e-15
    )
    r = (0.02 / 2.5) ** 2
    assert got[300] == pytest.approx(-0.05 * (1 - r * 9 / 0.05**2), rel=1e-9)
    without = _slip_steps(2.5, replace(cfg, slip_filter_jump_sigma=0.0), 1, settle=300)[300]
    assert without == pytest.approx(_kalman(2.5, q, 0.02, [1], settle=300)[300], rel=1e-9)
    assert -0.05 * 0.13 < without < -0.05 * 0.10
    # a step within the noise (here 0.5 sigma) is filtered as before
    noisy = replace(cfg, wheel_speed_noise_mps=0.02 * 0.05 / 0.008 * 2)
    assert _slip_steps(2.5, noisy, 2, settle=300) == _slip_steps(
        2.5, replace(noisy, slip_filter_jump_sigma=0.0), 2, settle=300
    )


@pytest.mark.parametrize("held_ms", [1, 10])
def test_a_locked_wheel_force_ends_with_the_stop(held_ms):
    # wheels locked (omega 0) while the car slides to a stop at 8 m/s^2, brake held: slip -1 until
    # eq. 2's speed guard, then 0. The force must end with the motion, also when the wheel speeds
    # come every 10 ms (the slip filter's noise model alone would fade the -1 out over a second at
    # standstill)
    est = Estimator(P, EstimatorConfig(), ann=ConstantFriction(0.5))
    fx, t_stop = [], None
    for k in range(1000):
        vx = max(0.0, 3.0 - 8.0 * k * 1e-3)
        if vx == 0.0 and t_stop is None:
            t_stop = k
        e = est.step(
            SensorSample(
                vx_mps=vx,
                ax_mps2=-8.0 if vx > 0 else 0.0,
                ay_mps2=0.0,
                yaw_rate_radps=0.0,
                swa_rad=0.0,
                omega_radps=np.zeros(4),
                brake_on=True,
                omega_age_s=np.full(4, (k % held_ms) * 1e-3),
                vx_age_s=(k % held_ms) * 1e-3,
            )
        )
        fx.append(e.fx_N.copy())
    fx = np.array(fx)
    assert np.all(fx[t_stop - 100 : t_stop - 30] < -500.0)  # sliding: mu Fz
    assert np.all(np.abs(fx[t_stop + 150 :]) < 20.0)  # stopped: the force is gone within 0.15 s
    assert np.all(np.abs(fx[t_stop + 300 :]) < 0.1)


def test_held_speed_and_wheels_of_one_instant_give_the_slip_of_that_instant():
    # a free-rolling car braking at 8 m/s^2, bus speed and wheel speeds sampled together every 10 ms
    # and held: with their ages the slip stays 0, with or without the V_x filter (the paper's
    # configuration has none). The accelerometer here is level: the load transfer's pitch, which
    # the V_x filter takes out of a body-fixed one, is off (its own test).
    for cfg in (EstimatorConfig(load_dynamics=False), EstimatorConfig.paper()):
        est = Estimator(P, cfg, ann=ConstantFriction(0.8))
        slips = []
        for k in range(200):
            k0 = k - k % 10
            v0 = 20.0 - 8.0 * k0 * 1e-3
            age = (k - k0) * 1e-3
            e = est.step(
                SensorSample(
                    vx_mps=v0,
                    ax_mps2=-8.0,
                    ay_mps2=0.0,
                    yaw_rate_radps=0.0,
                    swa_rad=0.0,
                    omega_radps=np.full(4, v0 / P.r_eff_m),
                    brake_on=False,
                    vx_age_s=age,
                    omega_age_s=np.full(4, age),
                )
            )
            slips.append(e.slip.copy())
        assert np.abs(np.array(slips)[20:]).max() < 1e-9, cfg.vx_filter_tau_s


def test_a_new_wheel_sample_counts_also_when_frames_jitter_within_a_tick():
    # ages 0.2 ms then 0.5 ms on consecutive ticks: the second is a new frame (a held one would be
    # 1.2 ms)
    cfg = EstimatorConfig(
        slip_filter_q_per_s=1e-3, wheel_speed_noise_mps=0.02, slip_filter_jump_sigma=0.0
    )
    got = _slip_steps(20.0, cfg, 2, ages=[0.0002, 0.0005, 0.0015])
    want = _kalman(20.0, 1e-3 * cfg.dt_s, 0.02, [1])
    assert got[1] == pytest.approx(want[1], rel=1e-9)  # updated with the step
    assert got[2] == got[1]  # 1.5 ms: the 0.5 ms frame, held


def test_the_friction_observer_corrects_a_network_that_reads_the_wrong_friction():
    """A network stuck at 0.8 on a 0.4 road: the force balance (the car decelerates less than 0.8
    allows) takes the estimate towards the road; with the observer off the network's 0.8 is the
    estimate."""
    from simcache import simulated, straight_brake

    run = simulated(straight_brake(mu=0.4, noise=True, seed=3))
    s = run.sensors
    samples = {
        "vx_mps": s["vx_mps"],
        "ax_mps2": s["ax_mps2"],
        "ay_mps2": s["ay_mps2"],
        "yaw_rate_radps": s["yaw_rate_radps"],
        "swa_rad": s["swa_rad"],
        "omega_radps": s["omega_radps"],
        "brake_pressure_Pa": s["p_master_Pa"],
        "deflection_m": s["defl_m"],
    }
    car = run.spec.vehicle
    on = run_offline(Estimator(car, EstimatorConfig(), ann=ConstantFriction(0.8)), samples)
    off = run_offline(
        Estimator(car, EstimatorConfig(mu_observer_q_per_s=0.0), ann=ConstantFriction(0.8)), samples
    )
    braking = on["mu_valid"][:, 0] & (run.truth["vx_mps"] > 5.0)
    assert braking.sum() > 1000
    assert np.all(off["mu"][braking] == 0.8)
    # the second half of the braking
    late = np.flatnonzero(braking)[len(np.flatnonzero(braking)) // 2 :]
    assert np.abs(on["mu"][late] - 0.4).mean() < 0.1


def test_a_link_outage_loses_the_front_states_kept_for_the_rears_track():
    """The rears are matched to the fronts' kept states by the distance travelled since; ticks not
    run (a link outage; an invalid or faulted tick alike, the same restart) leave that distance
    unknown, so the states go."""
    from simcache import simulated, straight_brake

    run = simulated(straight_brake(mu=0.6))
    s = run.sensors
    half = int(1.5 / run.spec.dt_s)  # 1.2 s into the braking
    samples = {
        "vx_mps": s["vx_mps"][:half],
        "ax_mps2": s["ax_mps2"][:half],
        "ay_mps2": s["ay_mps2"][:half],
        "yaw_rate_radps": s["yaw_rate_radps"][:half],
        "swa_rad": s["swa_rad"][:half],
        "omega_radps": s["omega_radps"][:half],
        "brake_pressure_Pa": s["p_master_Pa"][:half],
        "deflection_m": s["defl_m"][:half],
    }
    est = Estimator(run.spec.vehicle, EstimatorConfig(), ann=ConstantFriction(0.6))
    run_offline(est, samples)
    kept = est.friction_filter._trk_s
    assert sum(x > -math.inf for x in kept) > 20  # a window's fronts kept every 20 ms
    est.skip(50)
    assert all(x == -math.inf for x in est.friction_filter._trk_s)


def _steady_braking_slips(cfg: EstimatorConfig, ax_read: float, n: int = 2500) -> np.ndarray:
    """Slip of wheel 0 in a steady 6 m/s^2 braking at 5 % slip, bus speed exact every tick and
    the accelerometer reading ``ax_read``."""
    est = Estimator(P, cfg, ann=ConstantFriction(0.8))
    slips = []
    for k in range(n):
        v = 25.0 - 6.0 * k * 1e-3
        slips.append(est.step(_straight(v, ax_read, 0.95 * v, True)).slip[0])
    return np.array(slips[1000:])


def test_the_speed_filter_takes_the_body_pitch_out_of_the_accelerometer():
    # Nose down in braking the accelerometer also reads g sin(pitch): integrated by the V_x filter
    # it would bias the speed low by tau g sin(pitch) and the slip towards less braking, where the
    # force is steepest in slip.
    # (the levelling alone: the filter's learnt accelerometer error would take the rest over ~1 s,
    # after the brake onset, where the pitch comes at once)
    cfg = EstimatorConfig(signal_checks=NO_CHECKS, vx_filter_bias_tau_s=0.0)
    pitch = _steady_pitch_rad(-6.0)
    assert 0.005 < pitch < 0.05  # the car's own pitch at 0.6 g
    ax_read = -6.0 - G * math.sin(pitch)
    levelled = _steady_braking_slips(cfg, ax_read)
    unlevelled = _steady_braking_slips(replace(cfg, load_dynamics=False), ax_read)
    bias = cfg.vx_filter_tau_s * G * math.sin(pitch) / 15.0  # at the run's mean speed
    assert unlevelled.mean() + 0.05 > 0.5 * bias  # less braking read: what the levelling removes
    assert abs(levelled.mean() + 0.05) < 0.1 * bias


def test_the_estimator_can_learn_an_accelerometer_offset_out_of_its_speed():
    # a 0.3 m/s^2 offset (a 3 % grade): ~0.1 % of slip at 15 m/s with the plain filter, none once
    # the filter has learnt it (vx_filter_bias_tau_s, off by default)
    cfg = EstimatorConfig(signal_checks=NO_CHECKS, load_dynamics=False)
    ax_read = -6.0 + 0.3
    plain = _steady_braking_slips(cfg, ax_read)
    learnt = _steady_braking_slips(replace(cfg, vx_filter_bias_tau_s=0.3), ax_read)
    bias = cfg.vx_filter_tau_s * 0.3 / 15.0
    assert plain.mean() + 0.05 < -0.5 * bias  # more braking read: the speed runs high
    assert abs(learnt.mean() + 0.05) < 0.1 * bias
