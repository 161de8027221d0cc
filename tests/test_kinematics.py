"""Eqs. 2-10: wheel-axle velocities, slip ratio, vertical loads (hand-computed values)."""

import math

import numpy as np
import pytest

from brakesense.estimation.kinematics import (
    WheelKinematics,
    slip_ratio,
    steer_angle,
    vertical_loads,
    wheel_axle_velocities,
)
from brakesense.units import G
from brakesense.vehicle import VehicleParams

P = VehicleParams()  # lf 1.12, lr 1.58, hc 0.55, tf 1.58, tr 1.55, r_eff 0.334, ratio 15.5


def test_steer_angle():
    assert steer_angle(0.31, 15.5) == pytest.approx(0.02)


def test_wheel_axle_velocities_hand():
    # vx = 20 m/s, yaw rate 0.1 rad/s, delta = 0.02 rad, vy = 0
    # FL: (20 - 0.1*1.58/2) cos(0.02) + (0 + 0.1*1.12) sin(0.02) = 19.921*0.9998000067 +
    # 0.112*0.0199986667 FR: (20 + 0.079) cos(0.02) + 0.112 sin(0.02);  RL: 20 - 0.1*1.55/2 =
    # 19.9225;  RR: 20.0775
    v = wheel_axle_velocities(20.0, 0.1, 0.02, P.lf_m, P.tf_m, P.tr_m)
    assert v == pytest.approx([19.919255783, 20.077224185, 19.9225, 20.0775], abs=1e-8)
    # the lateral-velocity term (eq. 3-4 with V_y, see module doc): vy = 0.5 adds 0.5*sin(0.02) to
    # the fronts
    v2 = wheel_axle_velocities(20.0, 0.1, 0.02, P.lf_m, P.tf_m, P.tr_m, vy=0.5)
    assert v2[:2] - v[:2] == pytest.approx([0.5 * math.sin(0.02)] * 2)
    assert v2[2:] == pytest.approx(v[2:])


def test_wheel_axle_velocities_broadcast_and_out():
    vx = np.array([10.0, 20.0, 30.0])
    out = np.empty((3, 4))
    res = wheel_axle_velocities(vx, 0.0, 0.0, P.lf_m, P.tf_m, P.tr_m, out=out)
    assert res is out
    assert np.allclose(out, vx[:, None])


def test_slip_ratio_hand():
    r_omega = np.array([18.0, 22.0, 0.0, 0.15])
    v = np.array([20.0, 20.0, 20.0, 0.1])
    # braking (18-20)/20 = -0.1; driving (22-20)/22 = 0.090909; locked (0-20)/20 = -1; standstill
    # guard -> 0
    s = slip_ratio(r_omega, v)
    assert s == pytest.approx([-0.1, 2.0 / 22.0, -1.0, 0.0])
    out = np.full(4, 7.0)
    slip_ratio(r_omega, v, out=out)
    assert out == pytest.approx([-0.1, 2.0 / 22.0, -1.0, 0.0])


def test_vertical_loads_hand():
    # m = 1800, ax = -5 (braking), ay = 2 (left), l = 2.7
    # g lr/(2l) = 9.80665*1.58/5.4 = 2.869353148; hc/(2l) = 0.55/5.4 = 0.101851852
    # front lateral hc lr/(tf l) = 0.55*1.58/(1.58*2.7) = 0.203703704
    # rear lateral hc lf/(tr l) = 0.55*1.12/(1.55*2.7) = 0.147192354
    # FL = 1800*(2.869353148 + 5*0.101851852 - 2*0.203703704) = 5348.169
    fz = vertical_loads(1800.0, -5.0, 2.0, P)
    assert fz == pytest.approx([5348.169, 6814.835667, 2214.590194, 3274.375140], abs=1e-5)


def test_vertical_loads_balance_forces_and_moments():
    m, ax, ay = 1900.0, -7.0, 3.0
    fz = vertical_loads(m, ax, ay, P)
    assert fz.sum() == pytest.approx(m * G)
    # pitch: front*lf - rear*lr = -m ax hc
    assert (fz[0] + fz[1]) * P.lf_m - (fz[2] + fz[3]) * P.lr_m == pytest.approx(-m * ax * P.hc_m)
    # roll: only with t_f on the front and t_r on the rear (the paper's typo fixed) is it m ay hc
    roll = (fz[1] - fz[0]) * P.tf_m / 2 + (fz[3] - fz[2]) * P.tr_m / 2
    assert roll == pytest.approx(m * ay * P.hc_m)


def test_wheel_kinematics_matches_vectorised():
    rng = np.random.default_rng(0)
    kin = WheelKinematics(P)
    for _ in range(200):
        vx = rng.uniform(-1, 40)
        yaw = rng.uniform(-0.5, 0.5)
        swa = rng.uniform(-0.6, 0.6)
        omega = rng.uniform(0, 130, 4)
        m, ax, ay = rng.uniform(1500, 2500), rng.uniform(-10, 4), rng.uniform(-6, 6)
        kin.update(vx, yaw, swa, omega.tolist())
        vwx = wheel_axle_velocities(vx, yaw, swa / P.steering_ratio, P.lf_m, P.tf_m, P.tr_m)
        assert kin.v_wx == pytest.approx(vwx, rel=1e-12, abs=1e-12)
        assert kin.slip == pytest.approx(slip_ratio(P.r_eff_m * omega, vwx), rel=1e-12, abs=1e-12)
        assert kin.loads(m, ax, ay) == pytest.approx(vertical_loads(m, ax, ay, P), rel=1e-12)


def test_wheel_kinematics_low_speed_guard():
    kin = WheelKinematics(P, v_min=0.5)
    kin.update(0.3, 0.0, 0.0, [0.0, 0.0, 0.0, 0.0])
    assert kin.slip == [0.0] * 4 and kin.low_speed == [True] * 4
    kin.update(10.0, 0.0, 0.0, [9.0 / P.r_eff_m] * 4)
    assert kin.slip == pytest.approx([-0.1] * 4) and kin.low_speed == [False] * 4


def test_wheel_speed_age_compares_with_the_vehicle_speed_of_its_instant():
    # braking at 8 m/s^2: a wheel speed sampled 10 ms ago met the car when it was 0.08 m/s faster
    kin = WheelKinematics(P)
    kin.update(20.0, 0.0, 0.0, [19.0 / P.r_eff_m] * 4, 0.0, -8.0, [0.0, 0.01, 0.005, 0.0])
    assert kin.v_wx == pytest.approx([20.0, 20.08, 20.04, 20.0], rel=1e-12)
    assert kin.slip == pytest.approx(
        [-1.0 / 20.0, -1.08 / 20.08, -1.04 / 20.04, -1.0 / 20.0], rel=1e-12
    )
    kin.update(20.0, 0.0, 0.0, [19.0 / P.r_eff_m] * 4, 0.0, -8.0, None)  # no ages: this instant
    assert kin.v_wx == pytest.approx([20.0] * 4, rel=1e-12)


def test_loads_from_moments_with_measured_shares():
    from brakesense.estimation.kinematics import WheelKinematics
    from brakesense.vehicle import VehicleParams

    p = VehicleParams()
    kin = WheelKinematics(p)
    m, ax, ay = 1900.0, -6.0, 1.5
    eq = list(kin.loads(m, ax, ay))
    l = p.lf_m + p.lr_m
    nominal = [p.lr_m / (2 * l)] * 2 + [p.lf_m / (2 * l)] * 2
    mx, my = m * p.hc_m * ax, m * p.hc_m * ay
    assert list(kin.loads_from_moments(m, mx, my)) == pytest.approx(eq, rel=1e-12)
    assert list(kin.loads_from_moments(m, mx, my, nominal)) == pytest.approx(eq, rel=1e-12)
    share = [0.24, 0.22, 0.28, 0.26]  # heavier rear and left
    fz = list(kin.loads_from_moments(m, mx, my, share))
    g = 9.80665
    assert sum(fz) == pytest.approx(m * g, rel=1e-12)
    dx = -mx / (2 * l)  # braking moves load forward
    front = share[0] + share[1]
    assert fz[0] == pytest.approx(m * g * share[0] + dx - my * front / p.tf_m, rel=1e-12)
    assert fz[3] == pytest.approx(m * g * share[3] - dx + my * (1 - front) / p.tr_m, rel=1e-12)
