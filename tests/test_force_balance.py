"""Force balance (brakesense.estimation.force_balance): sum of the brake forces = m a_x + air
drag."""

import math

import numpy as np
import pytest

from brakesense.estimation.force_balance import ForceBalance, ForceBalanceConfig
from brakesense.estimation.friction import ConstantFriction
from brakesense.estimation.pipeline import Estimator, EstimatorConfig, WheelFlag, run_offline
from brakesense.vehicle import VehicleParams

P = VehicleParams()
DRAG_20 = 0.5 * P.air_density_kg_m3 * P.cd_a_m2 * 20.0**2  # air drag at 20 m/s [N]


def balance(**kw) -> ForceBalance:
    fb = ForceBalance(P, 0.001, ForceBalanceConfig(tau_s=0.0, **kw))
    fb.update(-2.0)
    return fb


def test_scales_to_the_accelerometer_total_by_hand():
    fb = balance()  # without sensitivities the weighting falls back to one common factor
    fx = [-1000.0, -1000.0, -500.0, -500.0]
    r = fb.scale(fx, 1500.0, 20.0)
    want = 1500.0 * -2.0 + DRAG_20  # -2841.6 N: drag decelerates the car without any tire force
    assert r == pytest.approx(want / -3000.0, rel=1e-12)
    assert sum(fx) == pytest.approx(want, rel=1e-12)
    assert fx[0] / fx[2] == pytest.approx(2.0)  # the split between the wheels is kept
    assert fb.ratio == r


def test_proportional_weighting_ignores_sensitivities():
    fb = balance(weighting="proportional")
    fx = [-1000.0, -1000.0, -500.0, -500.0]
    fb.scale(fx, 1500.0, 20.0, [1000.0, 0.0, 0.0, 0.0], [0.0] * 4)
    assert fx[0] / fx[2] == pytest.approx(2.0) and fx[1] / fx[3] == pytest.approx(2.0)


def test_sensitivity_weighting_by_hand():
    # friction term only: w = (0.1 dF/dln mu)^2 = [1e4, 0, 2500, 0]; the residual R = want - have =
    # DRAG_20 goes 4/5 to wheel 0 and 1/5 to wheel 2; wheels whose force does not depend on mu are
    # left alone
    fb = balance(mu_rel_sigma=0.1, fz_rel_sigma=0.0, slip_sigma=0.0)
    fx = [-1000.0, -1000.0, -500.0, -500.0]
    r = fb.scale(fx, 1500.0, 20.0, [1000.0, 0.0, 500.0, 0.0], [5e4, 5e4, 5e4, 5e4])
    assert fx == pytest.approx(
        [-1000.0 + 0.8 * DRAG_20, -1000.0, -500.0 + 0.2 * DRAG_20, -500.0], rel=1e-12
    )
    assert sum(fx) == pytest.approx(1500.0 * -2.0 + DRAG_20, rel=1e-12)
    assert r == pytest.approx(sum(fx) / -3000.0) and fb.ratio == r


def test_sensitivity_weighting_all_terms_by_hand():
    # slip noise 0.001 at 20 m/s, at 10 m/s: 0.002; w_i = (0.1 dmu)^2 + (0.05 F)^2 + (0.002 dslip)^2
    fb = balance(mu_rel_sigma=0.1, fz_rel_sigma=0.05, slip_sigma=0.001, slip_sigma_v_ref_mps=20.0)
    fx = [-800.0, -800.0, -800.0, -800.0]
    dmu, dslip = [1000.0, 0.0, 0.0, 0.0], [0.0, 25000.0, 0.0, 0.0]
    w = [100.0**2 + 40.0**2, 40.0**2 + 50.0**2, 40.0**2, 40.0**2]
    want = 1500.0 * -2.0 + 0.5 * P.air_density_kg_m3 * P.cd_a_m2 * 10.0**2
    fb.scale(fx, 1500.0, 10.0, dmu, dslip)
    res = want + 3200.0
    assert fx == pytest.approx([-800.0 + res * wi / sum(w) for wi in w], rel=1e-12)
    # below 2 m/s the slip term stops growing: at 0.5 m/s it is the one at 2 m/s
    a, b = balance(slip_sigma=0.001), balance(slip_sigma=0.001)
    fa, fb_ = [-1000.0, -500.0, -500.0, -500.0], [-1000.0, -500.0, -500.0, -500.0]
    a.scale(fa, 1500.0, 0.5, [0.0] * 4, [3e4, 0.0, 0.0, 0.0])
    b.scale(fb_, 1500.0, 2.0, [0.0] * 4, [3e4, 0.0, 0.0, 0.0])
    assert fa == pytest.approx(fb_, rel=1e-3)  # drag differs by 0.5 rho CdA (4 - 0.25) ~ 2 N


def test_sensitivity_weighting_limits_each_wheel_factor():
    # all of the correction wants to go to wheel 0, whose factor stops at ratio_max = 2
    fb = balance(mu_rel_sigma=0.1, fz_rel_sigma=0.0, slip_sigma=0.0)
    fb.update(-8.0)
    fb.update(-8.0)  # tau 0: ax = -8 -> want = -12000 + drag, far beyond what wheel 0 may take
    fx = [-1000.0, -1000.0, -500.0, -500.0]
    fb.scale(fx, 1500.0, 0.0, [1000.0, 0.0, 0.0, 0.0], [0.0] * 4)
    assert fx == [-2000.0, -1000.0, -500.0, -500.0]
    # what a wheel at its limit cannot take goes to the others by their weights: the total is still
    # reached
    fb3 = balance(mu_rel_sigma=0.1, fz_rel_sigma=0.0, slip_sigma=0.0)
    # wheel 0: a lightly braked wheel with most of the weight
    fx3 = [
        -100.0,
        -1000.0,
        -1000.0,
        -1000.0,
    ]
    want = 1500.0 * -2.0 + DRAG_20
    fb3.scale(fx3, 1500.0, 20.0, [3000.0, 1000.0, 1000.0, 0.0], [0.0] * 4)
    assert fx3[0] == -50.0  # factor 0.5 (ratio_min): the correction here is positive (less braking)
    # the rest split 1:1, wheel 3 has no weight
    assert fx3[1] == pytest.approx(fx3[2]) and fx3[3] == -1000.0
    assert sum(fx3) == pytest.approx(want, rel=1e-12)
    # no wheel with any error variance (e.g. only zero forces and sensitivities): one common factor
    fb2 = balance(mu_rel_sigma=0.1, fz_rel_sigma=0.0, slip_sigma=0.0)
    fx2 = [-1000.0, -1000.0, -500.0, -500.0]
    fb2.scale(fx2, 1500.0, 20.0, [0.0] * 4, [0.0] * 4)
    assert fx2[0] / fx2[2] == pytest.approx(2.0) and sum(fx2) == pytest.approx(
        1500.0 * -2.0 + DRAG_20
    )


@pytest.mark.parametrize("have, expect", [(-1000.0, 2.0), (-20000.0, 0.5)])
def test_factor_is_limited(have, expect):
    fb = balance()
    fx = [have / 4] * 4
    assert fb.scale(fx, 1500.0, 0.0) == expect
    assert sum(fx) == pytest.approx(have * expect)


@pytest.mark.parametrize(
    "ax, fx, why",
    [
        (0.3, [-100.0] * 4, "accelerating: the brake forces do not make the total"),
        (-2.0, [-50.0] * 4, "estimated total below min_total_N: nothing to divide by"),
        (-0.1, [-500.0] * 4, "accelerometer total below min_total_N"),
        (math.nan, [-500.0] * 4, "no accelerometer"),
    ],
)
def test_no_scaling(ax, fx, why):
    fb = ForceBalance(P, 0.001, ForceBalanceConfig(tau_s=0.0))
    fb.update(ax)
    before = list(fx)
    assert fb.scale(fx, 1500.0, 0.0) == 1.0, why
    assert fx == before and fb.ratio == 1.0


def test_accelerometer_low_pass_starts_at_the_first_sample():
    fb = ForceBalance(P, 0.001, ForceBalanceConfig(tau_s=0.004))
    fb.update(-8.0)
    assert fb.ax_f == -8.0
    fb.update(0.0)
    assert fb.ax_f == pytest.approx(-8.0 * (1 - 0.25))
    fb.reset()
    assert math.isnan(fb.ax_f) and fb.ratio == 1.0


@pytest.mark.parametrize(
    "kw",
    [
        dict(tau_s=-1.0),
        dict(min_total_N=0.0),
        dict(ratio_min=1.5),
        dict(ratio_max=0.9),
        dict(mu_rel_sigma=-0.1),
        dict(mu_rel_sigma=0.0, fz_rel_sigma=0.0, slip_sigma=0.0),
        dict(slip_sigma_v_ref_mps=0.0),
    ],
)
def test_bad_config_says_what_is_allowed(kw):
    with pytest.raises(ValueError, match="ForceBalanceConfig: need"):
        ForceBalanceConfig(**kw)


def test_proportional_weighting_needs_no_error_model():
    fb = balance(weighting="proportional", mu_rel_sigma=0.0, fz_rel_sigma=0.0, slip_sigma=0.0)
    fx = [-1000.0, -1000.0, -500.0, -500.0]
    r = fb.scale(fx, 1500.0, 20.0, [1000.0] * 4, [1.0] * 4)  # sensitivities given, not read
    assert r == pytest.approx((1500.0 * -2.0 + DRAG_20) / -3000.0)
    assert fx == pytest.approx([-1000.0 * r, -1000.0 * r, -500.0 * r, -500.0 * r])


def test_unknown_weighting_lists_the_choices():
    with pytest.raises(ValueError, match="sensitivity.*proportional"):
        ForceBalanceConfig(weighting="equal")


def _braking(n=400, wheel_nan=False):
    v = 20.0 - 5.0 * np.arange(n) * 0.001
    om = np.repeat((v * 0.97 / P.r_eff_m)[:, None], 4, axis=1)
    if wheel_nan:
        om[:, 3] *= 2.0  # a wheel twice as fast as the other three: implausible
    return {
        "vx_mps": v,
        "ax_mps2": np.full(n, -5.0),
        "ay_mps2": np.zeros(n),
        "yaw_rate_radps": np.zeros(n),
        "swa_rad": np.zeros(n),
        "omega_radps": om,
        "brake_on": np.ones(n, bool),
    }


def test_estimator_forces_add_up_to_m_ax_plus_drag():
    # mu far too low
    est = Estimator(P, EstimatorConfig(load_dynamics=False), ann=ConstantFriction(0.3))
    out = run_offline(est, _braking())
    k = 300
    vx = 20.0 - 5.0 * k * 0.001  # no noise: the filtered speed is the bus speed
    assert np.all(out["wheel_flags"][k] & WheelFlag.FORCE_BALANCED)
    assert out["fx_N"][k].sum() == pytest.approx(
        out["mass_kg"][k] * -5.0 + 0.5 * P.air_density_kg_m3 * P.cd_a_m2 * vx**2, rel=1e-9
    )


def test_wheel_with_positive_slip_keeps_zero_and_the_others_take_the_balance():
    # FR spins 0.5 % faster than the ground while braking (noise on a lightly braked wheel): its
    # force is 0 and stays 0, and the other three carry the whole total
    sig = _braking()
    sig["omega_radps"][:, 1] = sig["vx_mps"] * 1.005 / P.r_eff_m
    est = Estimator(P, EstimatorConfig(load_dynamics=False), ann=ConstantFriction(0.8))
    out = run_offline(est, sig)
    k = 300
    vx = 20.0 - 5.0 * k * 0.001
    assert out["fx_N"][k, 1] == 0.0 and out["wheel_flags"][k, 1] & WheelFlag.FORCE_BALANCED
    assert out["fx_N"][k].sum() == pytest.approx(
        out["mass_kg"][k] * -5.0 + 0.5 * P.air_density_kg_m3 * P.cd_a_m2 * vx**2, rel=1e-9
    )


def test_balance_takes_the_accelerometer_pitch_out():
    """Nose down by the pitch angle, the accelerometer reads a_x - g sin(pitch): the balance adds it
    back. (The V_x filter is off: it takes the same pitch out of its own input, and its
    speed would move the drag term of ``want``.)"""
    est = Estimator(P, EstimatorConfig(vx_filter_tau_s=0.0), ann=ConstantFriction(0.3))
    out = run_offline(est, _braking())
    k = 300
    vx = 20.0 - 5.0 * k * 0.001
    pitch = est.load_transfer.pitch_rad  # settled from the first tick: a constant -5 m/s^2
    m = out["mass_kg"][k]
    assert pitch == pytest.approx(
        (m * P.hc_m - P.m_unsprung_total_kg * P.h_unsprung_m) * 5.0 / est.load_transfer.k_p,
        rel=1e-9,
    )
    assert 0.005 < pitch < 0.05  # nose down, ~1 deg
    want = m * (-5.0 + 9.80665 * np.sin(pitch)) + 0.5 * P.air_density_kg_m3 * P.cd_a_m2 * vx**2
    assert out["fx_N"][k].sum() == pytest.approx(want, rel=1e-9)


def test_paper_config_does_not_balance():
    out = run_offline(Estimator(P, EstimatorConfig.paper(), ann=ConstantFriction(0.3)), _braking())
    assert not np.any(out["wheel_flags"] & WheelFlag.FORCE_BALANCED)


def test_no_balance_when_a_wheel_is_implausible():
    out = run_offline(
        Estimator(P, EstimatorConfig(), ann=ConstantFriction(0.3)), _braking(wheel_nan=True)
    )
    k = 300
    assert out["wheel_flags"][k, 3] & WheelFlag.WHEEL_SPEED_IMPLAUSIBLE
    assert not np.any(out["wheel_flags"][k] & WheelFlag.FORCE_BALANCED)
    assert np.isnan(out["fx_N"][k, 3]) and np.all(np.isfinite(out["fx_N"][k, :3]))
