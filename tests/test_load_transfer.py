"""Load transfer through the sprung mass's pitch and roll (brakesense.estimation.load_transfer)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from brakesense.estimation.kinematics import WheelKinematics, vertical_loads
from brakesense.estimation.load_transfer import LoadTransfer
from brakesense.vehicle import VehicleParams

P = VehicleParams()
M = 1850.0
DT = 0.001


def test_starts_settled_on_eqs_7_10():
    lt = LoadTransfer(P, DT)
    mx, my = lt.update(M, -6.0, 2.0)
    assert mx == pytest.approx(M * P.hc_m * -6.0, rel=1e-12)
    assert my == pytest.approx(M * P.hc_m * 2.0, rel=1e-12)
    kin = WheelKinematics(P)
    dyn = list(kin.loads_from_moments(M, mx, my))
    assert dyn == pytest.approx(vertical_loads(M, -6.0, 2.0, P).tolist(), rel=1e-12)
    assert sum(dyn) == pytest.approx(M * 9.80665, rel=1e-12)


def test_pitch_stiffness_and_frequency_by_hand():
    lt = LoadTransfer(P, DT)
    kf = P.k_spring_N_per_m[0] * P.e_projection[0] ** 2
    kr = P.k_spring_N_per_m[2] * P.e_projection[2] ** 2
    assert lt.k_p == pytest.approx(2 * kf * P.lf_m**2 + 2 * kr * P.lr_m**2)
    f_pitch, f_roll = lt.natural_frequencies_hz()
    assert f_pitch == pytest.approx(math.sqrt(lt.k_p / P.iy_sprung_kgm2) / (2 * math.pi))
    assert 0.8 < f_pitch < 2.5 and 0.8 < f_roll < 3.0  # passenger-car ride modes


def test_brake_step_loads_the_front_late_and_overshoots():
    lt = LoadTransfer(P, DT)
    lt.update(M, 0.0, 0.0)
    ax = -8.0
    mx = np.array([lt.update(M, ax, 0.0)[0] for _ in range(3000)])
    steady = M * P.hc_m * ax
    unsprung = P.m_unsprung_total_kg * P.h_unsprung_m * ax
    # the unsprung masses transfer at once; the sprung share grows through the struts (damper first)
    assert abs(mx[0]) < 0.2 * abs(steady) and abs(mx[0]) > abs(unsprung)
    k10 = int(0.02 / DT)
    assert abs(mx[k10]) < 0.6 * abs(steady)
    assert mx.min() < steady * 1.05  # overshoot of an under-damped pitch mode
    assert mx[-1] == pytest.approx(steady, rel=1e-3)  # settles on eqs. 7-10 within 3 s


def test_reset_settles_again():
    lt = LoadTransfer(P, DT)
    lt.update(M, 0.0, 0.0)
    lt.update(M, -8.0, 0.0)
    lt.reset()
    assert lt.update(M, -8.0, 1.0) == pytest.approx(
        (M * P.hc_m * -8.0, M * P.hc_m * 1.0), rel=1e-12
    )


def test_vehicle_without_inertia_says_how_to_fix_it():
    with pytest.raises(ValueError, match="iy_sprung_kgm2 must be > 0.*load_dynamics=False"):
        LoadTransfer(replace(P, iy_sprung_kgm2=0.0), DT)


def test_estimator_loads_follow_the_pitch_only_by_default():
    from brakesense.estimation import ConstantFriction, Estimator, EstimatorConfig, SensorSample

    def loads_after_step(cfg):
        est = Estimator(P, cfg, ann=ConstantFriction(0.8))
        for k in range(21):
            ax = 0.0 if k == 0 else -8.0
            e = est.step(
                SensorSample(
                    vx_mps=20.0,
                    ax_mps2=ax,
                    ay_mps2=0.0,
                    yaw_rate_radps=0.0,
                    swa_rad=0.0,
                    omega_radps=np.full(4, 20.0 / P.r_eff_m),
                )
            )
        return e.fz_N.copy(), e.mass_kg

    quasi = lambda m: vertical_loads(m, -8.0, 0.0, P)  # noqa: E731
    fz, m = loads_after_step(EstimatorConfig.paper())
    assert fz == pytest.approx(quasi(m), rel=1e-12)
    fz, m = loads_after_step(EstimatorConfig())
    assert fz[0] < quasi(m)[0] - 300.0  # 20 ms after the step the front has not taken its load yet
    assert fz.sum() == pytest.approx(quasi(m).sum(), rel=1e-12)
