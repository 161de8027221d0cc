"""Algorithm 1: mass from static suspension deflections."""

import math

import pytest

from brakesense.estimation.mass import MassConfig, MassEstimator
from brakesense.units import KPH
from brakesense.vehicle import VehicleParams

# k = (38000, 38000, 36000, 36000) N/m, e = (0.92, 0.92, 0.88, 0.88), s0 = 0, m_empty 1642
P = VehicleParams()
DS = 0.01  # 10 mm more compression on every spring
# dm = (2*38000*0.92 + 2*36000*0.88) * 0.01 / 9.80665 = (69920 + 63360) * 0.01 / 9.80665 = 135.90772
# kg
M_TRUE = 1642.0 + 1332.8 / 9.80665


def test_raw_mass_hand():
    est = MassEstimator(P, 0.001)
    assert est.raw_mass([DS] * 4) == pytest.approx(M_TRUE)
    assert M_TRUE == pytest.approx(1777.90772, abs=1e-4)
    assert est.raw_mass([0.0] * 4) == pytest.approx(1642.0)  # s = s0: empty mass (m_u + m_s0)


def test_first_step_is_the_lowpass_formula():
    est = MassEstimator(P, 0.001)  # alpha = exp(-0.001/0.04) = 0.975309912
    est.update(0.0, 0.0, [DS] * 4)
    alpha = math.exp(-0.001 / 0.04)
    assert alpha == pytest.approx(0.975309912)
    assert est.value == pytest.approx(alpha * 1642.0 + (1 - alpha) * M_TRUE)
    assert est.active and not est.valid


@pytest.mark.parametrize("dt", [0.001, 0.0005, 0.01])
def test_converges_within_1pct_of_step_well_under_0p3s(dt):
    est = MassEstimator(P, dt)
    t_conv = None
    n = int(round(0.3 / dt))
    for k in range(n):
        m = est.update(1.0 * KPH, math.radians(5.0), [DS] * 4)
        if t_conv is None and abs(m - M_TRUE) < 0.01 * (M_TRUE - 1642.0):
            t_conv = (k + 1) * dt
    # tau ln(100) = 0.184 s, independent of the sample rate
    assert t_conv is not None and t_conv < 0.2
    assert t_conv == pytest.approx(0.04 * math.log(100), abs=dt + 1e-9)
    assert abs(est.value - M_TRUE) < 0.01 * M_TRUE
    assert est.valid  # 0.3 s > 5 tau = 0.2 s of measurements


def test_holds_above_10kph_and_beyond_20deg():
    # the gates alone
    est = MassEstimator(P, 0.001, MassConfig(still_dev_frac=math.inf, still_after_s=0.0))
    for _ in range(100):
        est.update(0.0, 0.0, [DS] * 4)
    held = est.value
    for vx, swa in [
        (10.0 * KPH, 0.0),
        (20.0, 0.0),
        (0.0, math.radians(20.5)),
        (0.0, -math.radians(30)),
    ]:
        for _ in range(50):
            assert est.update(vx, swa, [0.05] * 4) == held
            assert not est.active
    # boundaries: 20 deg counts as "<= 20", 10 km/h does not count as "< 10"
    est.update(0.0, math.radians(20.0), [DS] * 4)
    assert est.active


def test_missing_deflections_stay_nominal_and_not_valid():
    est = MassEstimator(P, 0.001, MassConfig(nominal_kg=1700.0))
    for _ in range(1000):
        est.update(0.0, 0.0, [math.nan, DS, DS, DS])
    assert est.value == 1700.0 and not est.valid and not est.active
    for _ in range(10):
        est.update(0.0, 0.0, [math.inf] * 4)
    assert est.value == 1700.0
    for _ in range(300):
        est.update(math.nan, 0.0, [DS] * 4)
    assert est.value == 1700.0


def test_valid_is_kept_while_holding_and_reset():
    est = MassEstimator(P, 0.001)
    for _ in range(250):
        est.update(0.0, 0.0, [DS] * 4)
    assert est.valid
    est.update(30.0, 0.0, [math.nan] * 4)
    assert est.valid and not est.active
    est.reset()
    assert est.value == 1642.0 and not est.valid


def test_pulling_away_below_10_kph_does_not_disturb_the_estimate():
    """Deflections under 0.5 g of acceleration are not static: the estimate holds while |ax| > 1
    m/s^2."""
    from brakesense.sim.engine import simulate
    from brakesense.sim.scenario import load_scenario
    from brakesense.vehicle import load_vehicle

    r = simulate(load_scenario("fig12_mass_2180"))[0]
    veh = load_vehicle()
    est = MassEstimator(veh, 0.001)
    values = [
        est.update(
            float(r.sensors["vx_mps"][k]),
            0.0,
            r.sensors["defl_m"][k].tolist(),
            float(r.sensors["ax_mps2"][k]),
        )
        for k in range(r.n)
    ]
    assert abs(values[-1] - 2180.0) / 2180.0 < 0.002
    # Algorithm 1 as printed
    paper = MassEstimator(
        veh, 0.001, MassConfig(accel_max_mps2=math.inf, still_dev_frac=math.inf, still_after_s=0.0)
    )
    for k in range(r.n):
        paper.update(
            float(r.sensors["vx_mps"][k]),
            0.0,
            r.sensors["defl_m"][k].tolist(),
            float(r.sensors["ax_mps2"][k]),
        )
    assert abs(paper.value - 2180.0) > abs(values[-1] - 2180.0)


def test_corner_shares_start_nominal_and_follow_a_boot_payload():
    est = MassEstimator(P, 0.001)
    l = P.lf_m + P.lr_m
    nominal = [P.lr_m / (2 * l)] * 2 + [P.lf_m / (2 * l)] * 2
    assert est.corner_share == pytest.approx(nominal, rel=1e-12)
    defl = [0.0, 0.0, 0.02, 0.02]  # only the rear springs compress: a payload over the rear axle
    for _ in range(1000):
        est.update(0.0, 0.0, defl)
    dm_rear = 36000.0 * 0.88 * 0.02 / 9.80665  # per rear corner [kg]
    m0_rear = 1642.0 * P.lf_m / (2 * l)
    assert est.value == pytest.approx(1642.0 + 2 * dm_rear, rel=1e-6)
    assert est.corner_share[2] == pytest.approx(
        (m0_rear + dm_rear) / (1642.0 + 2 * dm_rear), rel=1e-6
    )
    assert sum(est.corner_share) == pytest.approx(1.0, rel=1e-12)
    est.update(50.0, 0.0, [0.1] * 4)  # above 10 km/h: held
    assert est.corner_share[2] == pytest.approx(
        (m0_rear + dm_rear) / (1642.0 + 2 * dm_rear), rel=1e-6
    )
    est.reset()
    assert est.corner_share == pytest.approx(nominal, rel=1e-12)


def test_corner_shares_do_not_take_a_grade_for_payload():
    """At rest on a 8 % grade (nose down) the accelerometer reads g sin(grade) and the front springs
    carry the eqs. 7-10 transfer of it: the shares stay the car's own."""
    from brakesense.estimation.kinematics import vertical_loads

    g = 9.80665
    ax = -g * math.sin(math.atan(0.08))  # facing downhill: specific force backwards
    m = 1642.0
    level = vertical_loads(m, 0.0, 0.0, P)
    graded = vertical_loads(m, ax, 0.0, P)
    k_e = [38000.0 * 0.92, 38000.0 * 0.92, 36000.0 * 0.88, 36000.0 * 0.88]
    # s0 = 0: only the transfer compresses springs
    defl = [(graded[i] - level[i]) / k_e[i] for i in range(4)]
    est = MassEstimator(P, 0.001)
    nominal = list(est.corner_share)
    for _ in range(1000):
        est.update(0.0, 0.0, defl, ax, 0.0)
    assert est.corner_share == pytest.approx(nominal, abs=1e-9)
    assert est.value == pytest.approx(m, rel=1e-9)


def _rock(config: MassConfig):
    """Parked, then the body heaves +-10 mm (+-9 % of the raw mass) at 1.3 Hz, decaying, ax ~ 0."""
    est = MassEstimator(P, 0.001, config)
    est.update(0.0, 0.0, [DS] * 4)
    assert est.active  # parked from the start: weighed at once
    for _ in range(300):
        est.update(0.0, 0.0, [DS] * 4)
    settled, worst, active = est.value, 0.0, []
    for k in range(1500):
        t = k * 0.001
        d = DS + 0.010 * math.exp(-t / 0.6) * math.sin(2 * math.pi * 1.3 * t)
        est.update(0.0, 0.0, [d] * 4)
        active.append(est.active)
        worst = max(worst, abs(est.value - settled) / settled)
    return settled, worst, active, est


def test_a_rocking_body_is_not_weighed_until_it_is_still():
    settled, worst, active, est = _rock(MassConfig())
    # not while it rocks (only the first ms of the swing, within 1 % of the mean)
    assert sum(active[:800]) < 30
    assert worst < 0.01  # held through it, to within what the check lets through (still_dev_frac)
    for _ in range(1500):
        est.update(0.0, 0.0, [DS] * 4)
    assert est.active and abs(est.value - settled) < 0.001 * settled
    _, worst_unchecked, _, _ = _rock(MassConfig(still_dev_frac=math.inf, still_after_s=0.0))
    assert worst_unchecked > 0.05  # what the check keeps out


def test_the_instant_a_braking_ends_is_not_weighed():
    """At the stop the body still leans on its front springs, steadily, at a sum like at rest: the
    first 0.1 s after the car last moved are not weighed (then it swings, and the departures see
    that)."""
    est = MassEstimator(P, 0.001)
    for _ in range(300):
        est.update(0.0, 0.0, [DS] * 4)
    shares = list(est.corner_share)
    # nose down: front compressed, rear extended
    lean = [
        DS + 0.03,
        DS + 0.03,
        DS - 0.03,
        DS - 0.03,
    ]
    for _ in range(500):  # braking to the stop
        est.update(2.0, 0.0, lean, -8.0)
    active = []
    for _ in range(99):  # stopped, still leaning, ax back near 0
        est.update(0.0, 0.0, lean, -0.3)
        active.append(est.active)
    assert not any(active) and est.corner_share == pytest.approx(shares)
    # an unknown acceleration is not motion: the quiet time runs on
    est.update(0.0, 0.0, lean, math.nan)
    est.update(0.0, 0.0, lean, -0.3)
    assert est.active


def test_body_at_rest_settings_are_checked():
    with pytest.raises(ValueError, match="still_tau_s"):
        MassConfig(still_tau_s=0.0)
    with pytest.raises(ValueError, match="still_dev_frac"):
        MassConfig(still_dev_frac=-0.01)
