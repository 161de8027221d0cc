"""The estimator's named filters, each alone: first-order gains, the speed filter, the slip Kalman
filter, the friction filter and its prior bound, and the mode rule (tests/test_pipeline.py checks
them inside the tick)."""

import math

import pytest
from test_pipeline import _kalman

from brakesense.estimation.filters import ema_gain, exp_decay
from brakesense.estimation.friction_filter import NS, FrictionFilter, FrictionPrior
from brakesense.estimation.modes import Mode, select_mode
from brakesense.estimation.slip_filter import SLIP_STOP_TAU_S, SlipFilter
from brakesense.estimation.speed_filter import BIAS_MAX, SpeedFilter

DT = 0.001
NAN = math.nan


def test_ema_gain():
    assert ema_gain(0.001, 0.004) == pytest.approx(0.25)
    assert ema_gain(0.02, 0.08) == pytest.approx(0.25)
    # a time constant below the step: no filter, not an overshoot
    assert ema_gain(0.01, 0.004) == 1.0
    assert (
        ema_gain(0.001, 0.0) == 1.0
        and ema_gain(0.001, -1.0) == 1.0
        and ema_gain(0.001, math.nan) == 1.0
    )


def test_exp_decay_is_the_exact_step_response():
    a = exp_decay(0.001, 0.04)
    x = 0.0
    for _ in range(40):  # one time constant
        x = a * x + (1 - a) * 1.0
    assert x == pytest.approx(1 - math.exp(-1), rel=1e-12)


# --- speed
# ------------------------------------------------------------------------------------------------


def test_speed_filter_brings_a_held_bus_speed_to_the_tick_and_follows_the_accelerometer():
    f = SpeedFilter(DT, 0.05)
    assert f.update(20.0, -8.0, 0.0) == 20.0  # the first value as it is
    g = SpeedFilter(DT, 0.05)
    # a held one brought to the tick
    assert g.update(20.0, -8.0, 0.005) == pytest.approx(20.0 - 8.0 * 0.005)
    # braking at 8 m/s^2, bus speed every 10 ms, exact: the filter tracks the truth whatever the
    # frame phase
    for k in range(1, 200):
        k0 = k - k % 10
        v = f.update(20.0 - 8.0 * k0 * DT, -8.0, (k - k0) * DT)
        assert v == pytest.approx(20.0 - 8.0 * k * DT, abs=1e-9)


def test_speed_filter_pulls_an_accelerometer_bias_back_to_the_bus_speed_over_its_time_constant():
    f = SpeedFilter(DT, 0.05)
    f.update(10.0, 0.0, 0.0)
    for _ in range(1000):  # 1 s of a 0.5 m/s^2 bias on a constant 10 m/s
        v = f.update(10.0, 0.5, 0.0)
    # the steady offset of a complementary filter: b tau
    assert v == pytest.approx(10.0 + 0.5 * 0.05, rel=0.05)


def test_speed_filter_learns_an_accelerometer_error_and_leaves_no_steady_speed_error():
    # a 2 % grade or a sensor offset, 0.5 m/s^2 on a constant 10 m/s: the bias state takes it
    f = SpeedFilter(DT, 0.05, bias_tau_s=1.0)
    f.update(10.0, 0.0, 0.0)
    for _ in range(8000):
        v = f.update(10.0, 0.5, 0.0)
    assert v == pytest.approx(10.0, abs=2e-4) and f.bias == pytest.approx(-0.5, abs=2e-3)
    # and while braking, with the bus speed held for 10 ms: the truth, whatever the frame phase
    for k in range(3000):
        k0 = k - k % 10
        v = f.update(10.0 - 3.0 * k0 * DT, -3.0 + 0.5, (k - k0) * DT)
    assert v == pytest.approx(10.0 - 3.0 * 2999 * DT, abs=1e-3)
    f.reset()
    assert f.bias == 0.0 and f.update(7.0, 0.0, 0.0) == 7.0


def test_speed_filter_without_a_learnt_error_is_the_plain_complementary_filter_bit_for_bit():
    import random

    rng = random.Random(5)
    f = SpeedFilter(DT, 0.05)
    v = 20.0
    f.update(v, 0.0, 0.0)
    for _ in range(2000):
        vx, ax, age = rng.uniform(0, 40), rng.uniform(-12, 4), rng.choice([0.0, 0.003, 0.009])
        # the filter before the learnt error existed
        want = max(0.0, v + (DT * ax + f.alpha * (vx - v + ax * age - DT * ax)))
        v = f.update(vx, ax, age)
        assert v == want


def test_speed_filter_bounds_the_learnt_error():
    f = SpeedFilter(DT, 0.05, bias_tau_s=0.2)
    f.update(10.0, 0.0, 0.0)
    for _ in range(5000):  # an accelerometer stuck at 30 m/s^2: no car's offset
        f.update(10.0, 30.0, 0.0)
    assert f.bias == -BIAS_MAX
    assert SpeedFilter(DT, 0.0, bias_tau_s=1.0).beta == 0.0  # no filter, nothing to learn


def test_speed_filter_never_goes_below_standstill_and_restarts_from_the_bus():
    f = SpeedFilter(DT, 0.05)
    f.update(0.1, 0.0, 0.0)
    assert f.update(0.0, -100.0, 0.0) == 0.0
    f.reset()
    assert f.update(7.0, 0.0, 0.0) == 7.0
    paper = SpeedFilter(DT, 0.0)  # no filter: the held bus value brought to the tick, every tick
    paper.update(7.0, 0.0, 0.0)
    assert paper.update(9.0, 1.0, 0.002) == 9.002


# --- slip
# ------------------------------------------------------------------------------------------------


def test_slip_filter_is_a_kalman_filter_with_noise_over_speed_squared():
    q_per_s, sigma, v = 1e-3, 0.02, 20.0
    f = SlipFilter(DT, q_per_s, sigma, 0.0, 0.5)
    zs = [0.0, -0.05, -0.05, -0.05]
    got = [f.update([z] * 4, [0.0] * 4, [v] * 4, [False] * 4)[0] for z in zs]
    # test_pipeline's filter by hand: the first sample taken as it is, then a step to -0.05, one
    # tick apart
    assert got == pytest.approx(_kalman(v, q_per_s * DT, sigma, [1, 1, 1]), rel=1e-12, abs=1e-15)


def test_slip_filter_takes_a_held_sample_once_and_a_jump_at_once():
    f = SlipFilter(DT, 1e-3, 0.02, 0.0, 0.5)
    f.update([0.0] * 4, [0.0] * 4, [20.0] * 4, [False] * 4)
    held = [
        f.update([-0.05] * 4, [a] * 4, [20.0] * 4, [False] * 4)[0] for a in (0.001, 0.002, 0.003)
    ]
    # the same bus sample, a tick older each time: no new measurement
    assert held == [
        0.0,
        0.0,
        0.0,
    ]
    jumpy = SlipFilter(DT, 1e-3, 0.02, 3.0, 0.5)
    calm = SlipFilter(DT, 1e-3, 0.02, 0.0, 0.5)
    for flt in (jumpy, calm):
        for _ in range(300):
            flt.update([0.0] * 4, [0.0] * 4, [2.5] * 4, [False] * 4)
    r = (0.02 / 2.5) ** 2
    # the innovation put at 3 sigma
    assert jumpy.update([-0.05] * 4, [0.0] * 4, [2.5] * 4, [False] * 4)[0] == pytest.approx(
        -0.05 * (1 - r * 9 / 0.05**2), rel=1e-9
    )
    assert (
        -0.05 * 0.13 < calm.update([-0.05] * 4, [0.0] * 4, [2.5] * 4, [False] * 4)[0] < -0.05 * 0.10
    )


def test_slip_filter_below_the_speed_guard_goes_to_the_guard_value_over_its_stop_time():
    f = SlipFilter(DT, 1e-3, 0.02, 6.0, 0.5)
    f.update([-1.0] * 4, [0.0] * 4, [3.0] * 4, [False] * 4)  # a locked wheel
    n = int(SLIP_STOP_TAU_S / DT)
    for _ in range(5 * n):
        s = f.update([0.0] * 4, [0.0] * 4, [0.1] * 4, [True] * 4)[0]
    assert -0.01 < s <= 0.0  # gone within five stop times
    off = SlipFilter(DT, 0.0, 0.02, 6.0, 0.5)  # the paper's: eq. 2 itself
    assert off.update([-0.3, -0.2, -0.1, 0.0], [0.0] * 4, [3.0] * 4, [False] * 4) == [
        -0.3,
        -0.2,
        -0.1,
        0.0,
    ]


# --- friction
# ------------------------------------------------------------------------------------------------


def test_friction_filter_low_passes_consecutive_windows_and_restarts_after_a_gap():
    # gain 0.5 per window
    f = FrictionFilter(DT, window_s=0.02, tau_s=0.04, mu_max=1.2, max_age_s=10.0)
    assert f.update(0, [0.8, 0.8, 0.8, 0.8], 0) == 0b1111 and f.mu == [0.8] * 4
    f.update(20, [0.4, 0.4, 0.4, 0.4], 0)
    assert f.mu == pytest.approx([0.6] * 4)
    f.update(20 + 51, [0.2] * 4, 0)  # 2.55 windows later: the low-pass starts again
    assert f.mu == pytest.approx([0.2] * 4)


def test_friction_filter_refuses_impossible_outputs_and_implausible_wheels_and_ages_its_values():
    f = FrictionFilter(DT, window_s=0.02, tau_s=0.0, mu_max=1.2, max_age_s=0.5)
    assert f.update(0, [NAN, -0.1, 1.5, 0.7], 0) == 0b1000
    # wheel FL found implausible: not taken
    assert f.update(1, [0.5, 0.5, 0.5, 0.5], 0b0001) == 0b1110
    f.refresh(501)
    assert (
        f.valid == [False, True, True, True]
        and f.age[0] == math.inf
        and f.age[1] == pytest.approx(0.5)
    )
    f.refresh(502)
    assert f.valid == [False] * 4 and f.mu[1:] == [0.5, 0.5, 0.5]  # kept, no longer valid
    f.reset()
    f.refresh(0)
    assert f.valid == [False] * 4 and all(math.isnan(m) for m in f.mu)


def test_friction_prior_is_the_larger_of_the_deceleration_and_slip_bounds_within_its_limits():
    p = FrictionPrior(DT, 0.0, p_peak=0.1, prior=1.0, mu_min=0.05)
    p.update([-0.03, -0.3, 0.0, -0.001])  # no low-pass (tau 0): |slip| itself
    used = [0.0] * 4
    mask = p.fill(used, [0.9, NAN, NAN, NAN], [True, False, False, False], decel_bound=0.2)
    assert mask == 0b1110
    # estimate; slip bound capped at the prior; ax bound
    assert used == pytest.approx([0.9, 1.0, 0.2, 0.2])
    assert p.value(3, 0.01) == 0.05  # the floor
    slow = FrictionPrior(DT, 0.02, p_peak=0.1, prior=1.0, mu_min=0.05)
    slow.update([-0.1] * 4)
    # an ABS overshoot of one tick barely counts
    assert slow.slip_abs[0] == pytest.approx(0.1 * DT / 0.02)
    slow.update([math.inf] * 4)
    slow.update([math.inf] * 4)  # inf - inf: NaN
    assert slow.slip_abs == [0.0] * 4  # an absurd input's overflow does not stick


# --- mode
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "steering_ok, braking, vx, triggered, mass_active, mode",
    [
        (False, True, 20.0, True, False, Mode.INACTIVE_STEERING),
        (True, True, 2.0, True, False, Mode.BRAKE_LOW_SPEED),
        (True, True, 20.0, True, False, Mode.BRAKE_ESTIMATING),
        (True, True, 20.0, False, False, Mode.BRAKE_WAIT_TRIGGER),
        (True, False, 0.0, False, True, Mode.STANDSTILL_MASS),
        (True, False, 20.0, False, False, Mode.DRIVING),
    ],
)
def test_the_mode_of_a_tick(steering_ok, braking, vx, triggered, mass_active, mode):
    assert select_mode(steering_ok, braking, vx, 10 / 3.6, triggered, mass_active) is mode


# --- the friction observer (friction_filter module doc)
# ---------------------------------------------------------


def _observer(**kw):
    f = FrictionFilter(
        DT, window_s=0.02, tau_s=0.15, mu_max=1.2, max_age_s=10.0, q_per_s=0.05, **kw
    )
    return f


def _estimates(f, mu, k=0):
    f.update(k, mu, 0)
    f.refresh(k)


def test_friction_observer_takes_the_ann_outputs_as_kalman_measurements():
    f = _observer(ann_rel_sigma=0.15)
    _estimates(f, [0.8, 0.8, 0.8, 0.8])
    assert f.mu == pytest.approx([0.8] * 4)  # a first output is taken as it is
    f.update(20, [0.4, 0.8, 0.8, 0.8], 0)
    p = 0.15**2 + 0.05 * 0.020  # its variance after one window of random walk
    gain = p / (p + 0.15**2)
    assert f.mu[0] == pytest.approx(math.exp(math.log(0.8) + gain * math.log(0.4 / 0.8)), rel=1e-12)
    assert f.mu[1:] == pytest.approx([0.8] * 3)
    # after a gap of 3 windows: starts again from the output
    f.update(20 + 60, [0.4, 0.8, 0.8, 0.8], 0)
    assert f.mu[0] == pytest.approx(0.4)


def test_an_ann_output_from_a_window_in_the_tires_linear_range_counts_for_less():
    # wheel 0 at half the peak's normalised slip, wheel 1 at a tenth of it (select-low's other
    # rear wheel), wheels 2-3 at the peak: the same reading moves them by their information
    f = _observer(ann_rel_sigma=0.15, linear_slip=0.06)
    slip = [-0.03 * 0.8, -0.006 * 0.8, -0.12 * 0.8, -0.12 * 0.8]  # |s| = p mu at mu 0.8
    f.update(0, [0.8] * 4, 0, slip)
    f.update(20, [0.4] * 4, 0, [x / 2 for x in slip])  # read at 0.4: the same normalised slips
    p = 0.15**2 + 0.05 * 0.020
    r = 0.15**2
    moved = [math.log(0.8 / m) / math.log(2.0) for m in f.mu]
    assert moved[2] == moved[3] == pytest.approx(p / (p + r), rel=1e-9)  # at the peak: as before
    # the first outputs too started with those variances (at most the prior's)
    p0 = min(r * (0.06 / 0.03) ** 2, 0.5**2) + 0.05 * 0.020
    assert moved[0] == pytest.approx(p0 / (p0 + r * (0.06 / 0.03) ** 2), rel=1e-9)
    p1 = 0.5**2  # started at the prior's variance, which the random walk never exceeds
    assert moved[1] == pytest.approx(p1 / (p1 + r * 25.0), rel=1e-9)  # capped at 5 sigma
    assert moved[2] > moved[0] > moved[1]
    # without the slips (or the setting off) every output alike
    g = _observer(ann_rel_sigma=0.15)
    g.update(0, [0.8] * 4, 0, slip)
    g.update(20, [0.4] * 4, 0, slip)
    assert g.mu == pytest.approx([f.mu[2]] * 4, rel=1e-12)


def test_friction_observer_corrects_only_the_wheels_whose_force_depends_on_their_friction():
    f = _observer()
    _estimates(f, [0.8, 0.8, 0.8, 0.8])
    # the front wheels at their peak (dF/d ln mu = F), the rear ones in the tire's linear range (0);
    # the car decelerates less than the four forces say
    fx, dmu, dslip = [-3000.0, -3000.0, -1000.0, -1000.0], [3000.0, 3000.0, 0.0, 0.0], [0.0] * 4
    for k in range(1, 51):
        f.observe(k, fx, dmu, dslip, -6000.0, 0.02**2, 1e-6)
    assert f.mu[0] == f.mu[1] < 0.7 and f.mu[2] == f.mu[3] == pytest.approx(0.8, abs=1e-12)
    before = (list(f.y), list(f.mu))
    f.observe(51, fx, dmu, dslip, float("nan"), 0.02**2, 1e-6)  # a NaN total changes nothing
    f.observe(52, [NAN] * 4, dmu, dslip, -6000.0, 0.02**2, 1e-6)  # nor do NaN forces
    # nor four wheels in their linear range
    f.observe(53, fx, [0.0] * 4, dslip, -6000.0, 0.02**2, 1e-6)
    assert (f.y, f.mu) == (before[0], before[1])  # (the variances grow with the time that passed)


def test_friction_observer_scales_the_prior_bound_of_wheels_without_an_estimate_during_a_braking():
    f = _observer()
    f.refresh(0)  # no estimate on any wheel
    assert f.prior_factor() == 1.0
    # an ice braking read as mu ~ 1 from the slip a production ABS allows: four wheels at their
    # peak, whose forces scale with the factor, and a car that decelerates at a tenth of what they
    # say
    for k in range(1, 201):
        c = f.prior_factor()
        f.observe(k, [-3000.0 * c] * 4, [3000.0 * c] * 4, [0.0] * 4, -1200.0, 0.02**2, 1e-6)
    # NaN: no estimate
    assert f.prior_factor() == pytest.approx(0.1, rel=0.05) and all(m != m for m in f.mu)
    f.end_braking()
    assert f.prior_factor() == 1.0
    # a bound held at a limit (not in ``free``) does not move with the factor: no wind-up while the
    # forces cannot follow it
    for k in range(201, 401):
        f.observe(k, [-1000.0] * 4, [1000.0] * 4, [0.0] * 4, -9000.0, 0.02**2, 1e-6, free=0)
    assert f.prior_factor() == 1.0


def test_friction_prior_scales_only_its_slip_bound_and_says_which_wheels_follow_the_factor():
    p = FrictionPrior(DT, tau_s=0.0, p_peak=0.1, prior=1.0, mu_min=0.01)
    p.update([-0.09, -0.03, -0.2, -0.0005])
    used = [0.0] * 4
    assert p.fill(used, [NAN] * 4, [False] * 4, 0.2, 0.5) == 15
    # 0.9 x 0.5; the deceleration bound; 2 x 0.5 = 1; decel
    assert used == pytest.approx([0.45, 0.2, 1.0, 0.2])
    assert p.free == 0b0001
    assert used == [p.value(i, 0.2, 0.5) for i in range(4)]  # the same bound, one wheel at a time


def test_friction_observer_tells_the_sides_apart_from_the_yaw_moment():
    f = _observer()
    _estimates(f, [0.5, 0.5, 0.5, 0.5])
    half_t = [-0.79, 0.79, -0.775, 0.775]
    # equal forces: no yaw moment, but the car needs -1000 N m
    fx, dmu = (
        [-2000.0] * 4,
        [2000.0] * 4,
    )
    for k in range(1, 51):
        f.observe_yaw(k, fx, dmu, [0.0] * 4, half_t, -1000.0, 300.0**2, 0.02**2, 1e-6)
    assert f.mu[1] > 0.5 > f.mu[0] and f.mu[3] > 0.5 > f.mu[2]  # the right side brakes harder


def _drive(f, outputs, windows, k0=0, v_mps=20.0):
    """``windows`` ANN windows of 20 ms at ``v_mps``, each wheel's output from ``outputs``."""
    k = k0
    for _ in range(windows):
        for _ in range(20):
            f.travel(v_mps)
            k += 1
        _estimates(f, list(outputs), k)
    return k


def _rear_window(f, outputs, k):
    """One window of :func:`_drive`; returns its last tick and whether the RL state moved as its own
    ANN output alone moves it (the scalar Kalman update by hand: one window of random walk, the
    ANN's variance 0.15^2), i.e. was not measured by its front's track too."""
    y, p = f.y[2], f.P[(NS + 1) * 2] + 0.05 * 0.020
    k = _drive(f, outputs, 1, k)
    alone = y + p / (p + 0.15**2) * (math.log(outputs[2]) - y)
    return k, f.y[2] == pytest.approx(alone, rel=1e-12)


def test_friction_observer_measures_each_rear_wheel_by_its_front_a_wheelbase_of_travel_earlier():
    # split mu: the fronts read 0.3 left / 0.5 right, the rears' networks the sides swapped (as on
    # the CommonRoad plant); each rear runs in its front's track
    on, off = _observer(track_m=2.5, track_rel_sigma=0.1), _observer()
    read = [0.3, 0.5, 0.42, 0.37]
    # 20 m/s: 0.4 m per window; the first window's front states are kept where the car was 0.4 m
    # into the braking, which the rears (2.5 m behind) pass in the 8th window (3.2 m)
    k = _drive(on, read, 7)
    _drive(off, read, 7)
    assert on.mu == off.mu  # no front estimate of the road behind the rears yet
    k = _drive(on, read, 1, k)
    _drive(off, read, 1, k - 20)
    assert on.mu[:2] == off.mu[:2] and on.mu[2] < off.mu[2] and on.mu[3] > off.mu[3]
    _drive(on, read, 100, k)
    _drive(off, read, 100, k)
    assert off.mu[2:] == pytest.approx([0.42, 0.37], rel=1e-9)  # the networks alone
    assert on.mu[:2] == pytest.approx([0.3, 0.5], rel=1e-9)  # the fronts as they were
    # each rear between its own networks and its front, nearer the front (two measurements, the
    # front's the more certain after 100 windows)
    assert 0.3 < on.mu[2] < math.sqrt(0.3 * 0.42) and math.sqrt(0.5 * 0.37) < on.mu[3] < 0.5


def test_a_rear_wheel_far_from_its_fronts_road_or_behind_a_road_change_is_not_measured_by_it():
    # the rears on another surface than their fronts' track (an ice strip under them only)
    on, off = _observer(track_m=2.5, track_rel_sigma=0.1), _observer()
    _drive(on, [0.8, 0.8, 0.2, 0.2], 50)
    _drive(off, [0.8, 0.8, 0.2, 0.2], 50)
    assert on.mu == off.mu and on.P == off.P  # never taken
    # the road changes under all four wheels at once: once the fronts' states have left the road
    # their history holds (two windows, as their own outputs move them), a rear is no longer pulled
    # back to the road it left: it takes its own output alone
    on = _observer(track_m=2.5, track_rel_sigma=0.1)
    k = _drive(on, [0.3] * 4, 50)
    alone = []
    for _ in range(6):
        k, took_own_alone = _rear_window(on, [0.9] * 4, k)
        alone.append(took_own_alone)
    assert alone == [False, False, True, True, True, True]


def test_the_track_history_counts_forward_travel_only_and_starts_again_on_reset():
    f = _observer(track_m=2.5, track_rel_sigma=0.1)
    f.travel(-5.0)  # reversing: the rears lead, no track to follow
    f.travel(0.0)
    assert f.s_m == 0.0
    _drive(f, [0.3, 0.5, 0.42, 0.37], 20)
    assert f.s_m == pytest.approx(8.0)
    f.reset()
    assert f.s_m == 0.0
    # after the reset the car travels 3.2 m without a window: a kept front state of before it
    # would now lie behind the rears, and must not be taken
    for _ in range(160):
        f.travel(20.0)
    off = _observer()
    for _ in range(160):
        off.travel(20.0)
    _drive(f, [0.8, 0.8, 0.5, 0.5], 1, 160)
    _drive(off, [0.8, 0.8, 0.5, 0.5], 1, 160)
    assert f.mu == off.mu == pytest.approx([0.8, 0.8, 0.5, 0.5])  # nothing of before the reset


def test_a_wheel_found_implausible_clears_the_fronts_states_kept_for_the_rears():
    # what the balance taught while a wheel was wrong is in the fronts' kept states too: after
    # distrust() a rear takes its own outputs alone until the fronts have new ones a wheelbase back
    f = _observer(track_m=2.5, track_rel_sigma=0.1)
    k = _drive(f, [1.2, 1.2, 0.8, 0.8], 50)
    f.distrust()
    for _ in range(6):  # 2.4 m: not yet a wheelbase of new front states
        k, took_own_alone = _rear_window(f, [0.8] * 4, k)
        assert took_own_alone


def test_a_windows_outputs_sharing_an_error_move_the_common_level_less_than_the_sides():
    shared, alone = _observer(ann_common_sigma=0.2), _observer()
    k = _drive(shared, [0.5] * 4, 1)
    _drive(alone, [0.5] * 4, 1)
    # the sides apart, the mean (of ln mu) unchanged: the three contrasts, each the ANN's own error,
    # move both alike
    side = [0.5 * math.exp(0.2), 0.5 * math.exp(-0.2)] * 2
    k = _drive(shared, side, 1, k)
    _drive(alone, side, 1, k - 20)
    assert shared.mu == pytest.approx(alone.mu, rel=1e-12) and shared.mu[0] > 0.5 > shared.mu[1]
    # all four up together: what the window's common input may have done, so the level moves less
    up = [v * 1.4 for v in side]
    k = _drive(shared, up, 1, k)
    _drive(alone, up, 1, k - 20)
    assert all(a < b for a, b in zip(shared.mu, alone.mu))
    assert shared.mu[0] / shared.mu[1] == pytest.approx(alone.mu[0] / alone.mu[1], rel=1e-9)
    # a braking's first window, and a window without an output on one wheel: each output its own
    # measurement, as without
    shared, alone = _observer(ann_common_sigma=0.2), _observer()
    for f in (shared, alone):
        _drive(f, [0.3, 0.3, 0.3, float("nan")], 2)
    assert shared.mu[:3] == alone.mu[:3] and shared.P == alone.P


def test_friction_observer_is_off_without_a_random_walk():
    f = FrictionFilter(DT, window_s=0.02, tau_s=0.04, mu_max=1.2, max_age_s=10.0)
    _estimates(f, [0.8, 0.8, 0.8, 0.8])
    f.observe(1, [-3000.0] * 4, [3000.0] * 4, [0.0] * 4, -1000.0, 0.02**2, 1e-6)
    f.observe_yaw(
        1, [-3000.0] * 4, [3000.0] * 4, [0.0] * 4, [-0.8, 0.8, -0.8, 0.8], 1000.0, 1.0, 0.0, 0.0
    )
    assert not f.observer and f.mu == [0.8] * 4 and f.prior_factor() == 1.0


# --- the yaw moment of the brake forces (yaw_moment module doc)
# --------------------------------------------------


def _yaw(**kw):
    from brakesense.estimation.yaw_moment import YawMoment

    return YawMoment(DT, 0.05, 80e3, 100e3, 1.2, 1.5, 2900.0, 15.0, 1.6, 1.6, **kw)


FZ = [4000.0] * 4  # wheel loads [N] (used only with ky)
FREE = [0.0] * 4  # slip ratios: free rolling


def test_yaw_moment_of_a_steady_counter_steer_is_the_front_axle_force_times_the_wheelbase():
    y = _yaw()
    delta = 0.01  # road-wheel angle [rad]: the driver holds the car straight against the brakes
    for _ in range(1000):
        y.update(0.0, 0.0, delta * 15.0, 20.0, 1600.0, True, FZ, FREE)
    c_eq = 80e3 * 100e3 / 180e3
    assert y.ok and y.value == pytest.approx(-2.7 * c_eq * delta, rel=1e-6)
    assert y.var == pytest.approx((0.4 * 2.7 * c_eq * delta) ** 2 + 150.0**2, rel=1e-6)


def test_yaw_moment_is_zero_driving_straight_and_not_given_slow_or_cornering_hard():
    y = _yaw()
    for _ in range(300):
        y.update(0.0, 0.0, 0.0, 20.0, 1600.0, True, FZ, FREE)
    assert y.ok and y.value == pytest.approx(0.0, abs=1e-9)
    y.update(0.0, 0.0, 0.0, 3.0, 1600.0, True, FZ, FREE)
    assert not y.ok  # below 5 m/s
    y.reset()
    for _ in range(300):
        y.update(0.0, 6.0, 0.0, 20.0, 1600.0, True, FZ, FREE)
    assert not y.ok  # 6 m/s^2: outside the tires' linear range


def test_yaw_moment_of_a_steady_turn_the_model_explains_is_zero():
    y = _yaw()
    v, r = 20.0, 0.1  # a 200 m turn, 2 m/s^2; the steering that the single-track model needs for it
    ay = v * r
    cf, cr, lr, m = 80e3, 100e3, 1.5, 1600.0
    fyf = m * ay * lr / 2.7
    fyr = m * ay - fyf
    delta = fyf / cf - fyr / cr + 2.7 * r / v
    for _ in range(2000):
        y.update(r, ay, delta * 15.0, v, m, True, FZ, FREE)
    assert y.ok and y.value == pytest.approx(0.0, abs=1e-6)


def test_yaw_moment_learns_its_offset_while_not_braking_and_takes_it_off_while_braking():
    y = _yaw()
    swa_offset = 0.01 * 15.0  # a steering-angle sensor 8.6 deg off
    for _ in range(3000):
        y.update(0.0, 0.0, swa_offset, 20.0, 1600.0, False, FZ, FREE)  # driving straight
    assert y.value == pytest.approx(0.0, abs=1.0)
    for _ in range(500):  # braking: 0.01 rad of counter-steer
        y.update(0.0, 0.0, swa_offset + 0.01 * 15.0, 20.0, 1600.0, True, FZ, FREE)
    assert y.value == pytest.approx(-2.7 * 80e3 * 100e3 / 180e3 * 0.01, rel=1e-3)


def test_braked_yaw_moment_uses_each_wheels_loaded_and_slipping_cornering_stiffness():
    """With the tire's K_y(Fz) = A sin(2 atan(Fz / B)) at loads that give the static axle
    stiffnesses, free rolling reads what the static model reads; at 10 % slip on every wheel the
    combined-slip weight cos(atan(r_By1 0.1)) scales both axles, so the counter-steer moment."""
    a, b, r_by1 = 60e3, 4000.0, 6.46

    def load(k_tire: float) -> float:  # the load at which one tire has this stiffness
        return b * math.tan(0.5 * math.asin(k_tire / a))

    fz = [load(40e3)] * 2 + [load(50e3)] * 2
    delta = 0.01
    moments = []
    for slip in (FREE, [-0.1] * 4):
        y = _yaw(ky=(a, b, r_by1))
        for _ in range(1000):
            y.update(0.0, 0.0, delta * 15.0, 20.0, 1600.0, True, fz, slip)
        moments.append(y.value)
    c_eq = 80e3 * 100e3 / 180e3
    assert moments[0] == pytest.approx(-2.7 * c_eq * delta, rel=1e-9)
    assert moments[1] == pytest.approx(moments[0] * math.cos(math.atan(r_by1 * 0.1)), rel=1e-9)


def test_braked_yaw_moment_takes_off_a_steering_offset_at_the_braked_stiffness():
    """A steering-angle sensor offset learnt while rolling (static stiffnesses) leaves nothing
    while braking at 10 % slip: the moment is the counter-steer's at the braked stiffness."""
    a, b, r_by1 = 60e3, 4000.0, 6.46
    fz = [b * math.tan(0.5 * math.asin(k / a)) for k in (40e3, 40e3, 50e3, 50e3)]
    y = _yaw(ky=(a, b, r_by1))
    swa_offset = 0.01 * 15.0
    for _ in range(3000):
        y.update(0.0, 0.0, swa_offset, 20.0, 1600.0, False, fz, FREE)
    for _ in range(500):
        y.update(0.0, 0.0, swa_offset + 0.01 * 15.0, 20.0, 1600.0, True, fz, [-0.1] * 4)
    g = math.cos(math.atan(r_by1 * 0.1))
    assert y.value == pytest.approx(-2.7 * g * 80e3 * 100e3 / 180e3 * 0.01, rel=1e-3)


def test_braked_yaw_moment_falls_back_to_the_static_stiffness_without_a_load():
    y, static = _yaw(ky=(60e3, 4000.0, 6.46)), _yaw()
    for bad in ([4000.0, 4000.0, 0.0, 4000.0], [4000.0, math.nan, 4000.0, 4000.0]):
        for yy in (y, static):
            yy.reset()
            for _ in range(1000):
                yy.update(0.0, 0.0, 0.15, 20.0, 1600.0, True, bad, [-0.1] * 4)
        assert y.value == pytest.approx(static.value, rel=1e-12)


def test_friction_observer_distrusts_what_the_balance_taught_once_a_wheel_is_found_implausible():
    f = _observer(ann_rel_sigma=0.15)
    _estimates(f, [0.8, 0.8, 0.8, 0.8])
    for k in range(1, 51):  # the balance has made the states confident and correlated
        f.observe(k, [-3000.0] * 4, [3000.0] * 4, [0.0] * 4, -11000.0, 0.02**2, 1e-6)
    assert f.P[0] < 0.15**2 and f.P[1] != 0.0
    y = list(f.y)
    f.distrust()
    # the values stay; the next ANN outputs weigh as much as they did after a restart
    assert f.y == y
    assert (
        all(f.P[6 * i] == pytest.approx(0.15**2) for i in range(4))
        and f.P[1] == f.P[5 * 4 - 1] == 0.0
    )
