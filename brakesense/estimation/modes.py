"""The estimator's modes and per-wheel flags (numpy-free: the service, the monitor and the DBC's
value tables take them from here), and the rule that picks the mode of a tick."""

from __future__ import annotations

from enum import IntEnum, IntFlag


class Mode(IntEnum):
    """Estimator state of one tick (see brakesense.estimation.pipeline's doc for the
    transitions)."""

    INVALID_INPUT = 0
    STANDSTILL_MASS = 1
    DRIVING = 2
    INACTIVE_STEERING = 3
    BRAKE_WAIT_TRIGGER = 4
    BRAKE_ESTIMATING = 5
    BRAKE_LOW_SPEED = 6


MODE_NAMES = tuple(m.name for m in sorted(Mode))  # by value: what the records' state_name says


class WheelFlag(IntFlag):
    """Per-wheel diagnostics (``Estimate.wheel_flags``, uint8: all eight bits are used; widen it,
    and the recorder's schema, before adding a flag)."""

    NONE = 0
    # no valid mu: the brake force used the prior bound (friction_filter.FrictionPrior)
    MU_PRIOR = 1
    MU_UPDATED = 2  # the ANN produced a new mu on this tick
    SLIP_CLAMPED = 4  # |sigma| mu0/mu reached 1.02 (Alg. 3 line 7): wheel near lock or mu too low
    FZ_EXTRAPOLATED = 8  # load outside the map's curves (eq. 27-28 extrapolation)
    LOW_SPEED = 16  # max(r omega, V_wx) < slip_v_min: slip reported as 0
    # stuck, or far from the other wheels: this wheel's estimates are invalid
    WHEEL_SPEED_IMPLAUSIBLE = 32
    # deflection outside the suspension travel: this wheel's estimates are invalid
    DEFLECTION_IMPLAUSIBLE = 64
    # the brake forces were corrected to the accelerometer's total (force_balance module)
    FORCE_BALANCED = 128


def select_mode(
    steering_ok: bool,
    braking: bool,
    vx_mps: float,
    v_emit_mps: float,
    window_triggered: bool,
    mass_active: bool,
) -> Mode:
    """The mode of a tick with valid inputs: steering beyond Algorithm 2's limit first, then braking
    (below the last window's speed, before the trigger, or estimating), then standing still for the
    mass, else driving."""
    if not steering_ok:
        return Mode.INACTIVE_STEERING
    if braking:
        if vx_mps <= v_emit_mps:
            return Mode.BRAKE_LOW_SPEED
        if window_triggered:
            return Mode.BRAKE_ESTIMATING
        return Mode.BRAKE_WAIT_TRIGGER
    if mass_active:
        return Mode.STANDSTILL_MASS
    return Mode.DRIVING
