"""Eq. 26 / Algorithm 3: similarity-method brake force."""

import numpy as np
import pytest

from brakesense.estimation.brake_force import BrakeForceModel, brake_forces
from brakesense.estimation.tire_map import DEFAULT_FZ_CURVES_N, TireMap, build_tire_map
from brakesense.tire import Pac2002Tire

SMALL = TireMap(
    [1000.0, 3000.0],
    [0.0, 0.1, 0.2, 1.02],
    [[0.0, 800.0, 1000.0, 900.0], [0.0, 2400.0, 3000.0, 2700.0]],
)


@pytest.mark.parametrize(
    "fz, slip, mu, expect, clamped",
    [
        # p = |-0.05| * 1 / 0.5 = 0.1 -> FX0(1000, 0.1) = 800 -> Fx = -(0.5/1) * 800 = -400
        (1000.0, -0.05, 0.5, -400.0, False),
        # p = 0.03/0.2 = 0.15 -> FX0(2000, 0.15): curves 900 and 2700, a = 0.5 -> 1800 -> Fx =
        # -0.2*1800 = -360
        (2000.0, -0.03, 0.2, -360.0, False),
        # locked wheel: p = 1/0.5 = 2 -> clamp 1.02 -> FX0 = 900 -> -450
        (1000.0, -1.0, 0.5, -450.0, True),
        # positive slip (wheel faster than ground): same magnitude, positive sign
        (1000.0, 0.05, 0.5, 400.0, False),
        (1000.0, 0.0, 0.5, 0.0, False),
        # mu at or below 0 -> mu_min = 1e-3: p clamps, Fx = -1e-3 * 900 = -0.9
        (1000.0, -0.05, 0.0, -0.9, True),
    ],
)
def test_hand_values(fz, slip, mu, expect, clamped):
    assert brake_forces(fz, slip, mu, SMALL) == pytest.approx(expect)
    m = BrakeForceModel(SMALL)
    f, c = m.force(fz, slip, mu)
    assert f == pytest.approx(expect) and c == clamped


def test_update_four_wheels():
    m = BrakeForceModel(SMALL)
    fx = m.update(
        [1000.0, 2000.0, 1000.0, 1000.0], [-0.05, -0.03, -1.0, 0.05], [0.5, 0.2, 0.5, 0.5]
    )
    assert fx == pytest.approx([-400.0, -360.0, -450.0, 400.0])
    assert m.clamped == [False, False, True, False]
    # sensitivities (module doc): wheel 0 at p = 0.1 (a node: the segment above it), slope
    # (1000-800)/0.1 = 2000, dF/dln mu = 0.5 (800 - 0.1*2000) = 300; wheel 1 at p = 0.15, slopes
    # 2000 and 6000 blended at a = 0.5 = 4000, 0.2 (1800 - 0.15*4000) = 240; wheel 2 clamped: 0.5 *
    # 900 = 450 and no slip sensitivity; wheel 3 as wheel 0
    assert m.dmu == pytest.approx([300.0, 240.0, 450.0, 300.0])
    assert m.dslip == pytest.approx([2000.0, 4000.0, 0.0, 2000.0])


def test_sensitivities_are_the_derivatives_of_the_force(tmap):
    m = BrakeForceModel(tmap)
    for fz, s, mu in [
        (4000.0, -0.031, 0.8),
        (5500.0, -0.05, 0.3),
        (2500.0, -0.004, 0.5),
        (6000.0, -0.2, 0.9),
    ]:  # off grid nodes
        m.update([fz] * 4, [s] * 4, [mu] * 4)
        h = 1e-6
        dln = (m.force(fz, s, mu * (1 + h))[0] - m.force(fz, s, mu * (1 - h))[0]) / (2 * h)
        dsl = (m.force(fz, s + h, mu)[0] - m.force(fz, s - h, mu)[0]) / (2 * h)
        assert m.dmu[0] == pytest.approx(abs(dln), rel=1e-3, abs=1e-3)
        assert m.dslip[0] == pytest.approx(abs(dsl), rel=1e-3)
    m.update([4000.0] * 4, [-0.002] * 4, [1.0] * 4)  # linear range: the force hardly depends on mu
    assert m.dmu[0] < 0.05 * abs(m.fx[0])


@pytest.fixture(scope="module")
def tire():
    return Pac2002Tire.from_file()


@pytest.fixture(scope="module")
def tmap(tire):
    return build_tire_map(tire)


@pytest.mark.parametrize("mu", [0.1, 0.2, 0.35, 0.5, 0.75, 0.9, 1.0])
def test_similarity_exact_for_pac2002_below_peak(tire, tmap, mu):
    """With the map built from the tire, eq. 26 (sigma mu0/mu form) reproduces tire.fx0 at that
    mu."""
    model = BrakeForceModel(tmap)
    for fz in DEFAULT_FZ_CURVES_N:
        peak = float(tire.peak_slip(np.array(fz), mu))
        slip = -np.linspace(0.002, 1.0, 60) * peak
        truth = tire.fx0(slip, fz, mu)
        est = brake_forces(fz, slip, mu, tmap)
        assert np.all(np.abs(est - truth) <= 0.01 * np.abs(truth)), (mu, fz)
        sc = np.array([model.force(fz, s, mu)[0] for s in slip.tolist()])
        assert np.allclose(sc, est, rtol=1e-12)


def test_printed_eq26_form_would_not_preserve_slip_stiffness(tire, tmap):
    # documents why sigma*mu0/mu is used: (mu/mu0) FX0(mu sigma) is off by (mu)^2 in the linear
    # range
    fz, mu, slip = 4500.0, 0.3, -0.005
    truth = float(tire.fx0(slip, fz, mu))
    ours = float(brake_forces(fz, slip, mu, tmap))
    printed = -mu * float(tmap(fz, mu * abs(slip)))
    assert ours == pytest.approx(truth, rel=0.01)
    assert abs(printed / truth) < 0.2  # ~ mu^2 = 0.09


def test_update_equals_force_on_random_inputs(tmap):
    rng = np.random.default_rng(2)
    m = BrakeForceModel(tmap)
    for _ in range(200):
        fz = rng.uniform(-100, 10000, 4).tolist()
        sl = rng.uniform(-1.2, 0.3, 4).tolist()
        mu = rng.uniform(-0.1, 1.2, 4).tolist()
        fx = list(m.update(fz, sl, mu))
        ref = [m.force(a, b, c) for a, b, c in zip(fz, sl, mu)]
        assert fx == [r[0] for r in ref] and m.clamped == [r[1] for r in ref]
