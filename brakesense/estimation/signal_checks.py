"""Physical plausibility of the inputs: rates no car can reach, and signals that contradict each
other.

A bus signal within its DBC range can still be garbage: a node sending random but in-range wheel
speeds, an accelerometer that jumps, a steering angle that teleports. The sensor frames carry no E2E
protection of their own, so only physics can catch that: no wheel decelerates at 280 g. Every tick
the estimator (:class:`~.pipeline.Estimator`) runs the checks below on its inputs; a failed check
makes the estimates that depend on that input invalid on that very tick (so within one output
cycle), sets a reason (:class:`InputFault`, ``Estimate.input_faults``; a wheel's own rate goes to
that wheel's ``WheelFlag.WHEEL_SPEED_IMPLAUSIBLE``), and clears ``clean_s`` after the last failure.

Rates (the change between two samples over the time between them: a wheel speed's and the vehicle
speed's own sample instants, which the service knows; for the other signals, held between frames,
the time since the value last changed, at most their frame period (``frame_period_s``, from the
configuration's cycle times). A noise allowance covers quantisation and the sensors' noise on a
one-tick change of 1 kHz signals):

* **wheel speed**: fails when the change exceeds 100 g x dt + 1 m/s. A wheel's circumferential
  acceleration is brake torque (or tire force) over its inertia: 20-50 g when ABS lets a wheel
  lock or spin up again.
* **vehicle speed**: 2 g x dt + 2 m/s. No tire pushes a car harder than ~1.2 g; a real car's
  displayed speed jumps by up to 1.2 m/s from one frame to the next (the RAV4 log's SPEED).
* **longitudinal acceleration**: 1000 m/s^3 x dt + 8 m/s^2. Brake onset, ABS and road shocks give
  100-500 m/s^3; the allowance covers a stop's jolt in one 1 ms tick (6 m/s^2 in the CommonRoad
  plant, 5 in ours).
* **yaw rate**: 10 rad/s^2 x dt + 0.1 rad/s. A car's yaw acceleration is its tire moment over Iz:
  <= 5-8 rad/s^2 at the friction limit.
* **steering angle**: 2000 deg/s x dt + 5 deg. The DBC's own rate range; hands reach ~1000 deg/s.

Cross-checks (each must persist ``persist_s`` or the stated time before it fails: transients explain
short disagreements):

* **vehicle speed against the integrated accelerometer**: ``r = (V - integral of a_x) - its 1 s
  low-pass`` (the low-pass absorbs accelerometer bias and road grade); fails when ``|r| > 2 m/s +
  0.05 V``. A stuck or wrong vehicle speed drifts from the integral at the car's deceleration.
* **wheel speeds against the vehicle speed**, not braking: the median circumferential wheel speed
  (corrected for a curve as the wheel plausibility does) more than ``2 m/s + 0.15 V`` from ``V``.
* **lateral acceleration against yaw rate x speed** (above 3 m/s and ``|r V| <= 1.2 g``: beyond that
  the car slides and the side-slip rate makes up the difference): both low-passed over 0.1 s, ``|a_y
  - r V| > 4 m/s^2 + 0.5 |a_y|`` for 0.5 s.
* **brake switch against pressure** (only where the car sends both,
  ``SignalCheckConfig.brake_switch``): pressure above 10 bar with the switch off for 0.3 s. The
  brake is then applied by pressure but the switch, a hard-wired safety signal, says not: one of
  them is wrong.

Dependencies: a wheel's own rate makes that wheel invalid (the other wheels carry on); any other
failure makes every wheel's friction and force invalid on the failing tick (these inputs enter every
wheel's slip, load or friction window), no new friction window is taken, and the mass holds from the
next tick (the mass filter runs first in a tick; one 1 ms sample of a 40 ms filter). Ticks without
usable inputs (INVALID_INPUT) and ticks skipped over an outage count towards the clean time. All of
it is float comparisons on Python floats, no clock: the checks run on data time like the rest of the
estimator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import IntFlag
from typing import Final

from brakesense.estimation.filters import ema_gain
from brakesense.estimation.native import max4, min4
from brakesense.units import BAR, G

NAN: Final = math.nan
INF: Final = math.inf


class InputFault(IntFlag):
    """Why the inputs are implausible (``Estimate.input_faults``; one bit per check of the module
    doc)."""

    NONE = 0
    # a wheel speed changed faster than a wheel can (that wheel's bit in wheel_mask too)
    WHEEL_SPEED_RATE = 1
    VEHICLE_SPEED_RATE = 2
    # longitudinal acceleration (jerk) or yaw rate (yaw acceleration): the IMU's message
    IMU_RATE = 4
    STEERING_RATE = 8
    SPEED_VS_ACCEL = 16  # vehicle speed against the integrated accelerometer
    WHEELS_VS_SPEED = 32  # wheel speeds against the vehicle speed
    LAT_ACCEL_VS_YAW = 64  # lateral acceleration against yaw rate x speed
    BRAKE_SWITCH = 128  # pressure without the brake switch
    # eight bits: BS_Mass.InputFaults carries them as they are


# plain ints for the tick path (IntFlag arithmetic is slow)
_WHEEL_SPEED_RATE: Final = int(InputFault.WHEEL_SPEED_RATE)
_VEHICLE_SPEED_RATE: Final = int(InputFault.VEHICLE_SPEED_RATE)
_IMU_RATE: Final = int(InputFault.IMU_RATE)
_STEERING_RATE: Final = int(InputFault.STEERING_RATE)
_SPEED_VS_ACCEL: Final = int(InputFault.SPEED_VS_ACCEL)
_WHEELS_VS_SPEED: Final = int(InputFault.WHEELS_VS_SPEED)
_LAT_ACCEL_VS_YAW: Final = int(InputFault.LAT_ACCEL_VS_YAW)
_BRAKE_SWITCH: Final = int(InputFault.BRAKE_SWITCH)

# The faults that make every wheel's estimates invalid (everything but a single wheel's own rate).
VEHICLE_FAULTS: Final = 0xFF & ~_WHEEL_SPEED_RATE


def fault_names(mask: int) -> list[str]:
    """The names of the faults in ``mask`` (lower case, for logs, health and the monitor)."""
    return [str(f.name).lower() for f in InputFault if f and mask & f]


@dataclass(frozen=True)
class SignalCheckConfig:
    """Input plausibility thresholds (module doc); SI units."""

    enabled: bool = True
    clean_s: float = 0.5  # a fault clears this long after its last failure
    persist_s: float = 0.2  # a cross-check must fail this long in a row
    # below: no IMU rate, speed-vs-accelerometer or lateral check (stopping, parking)
    v_min_mps: float = 3.0
    # the longest frame period of the IMU and steering signals (the service sets it from the
    # configuration)
    frame_period_s: float = 0.02
    wheel_accel_max_mps2: float = 100.0 * G
    wheel_noise_mps: float = 1.0
    vx_accel_max_mps2: float = 2.0 * G
    vx_noise_mps: float = 2.0
    jerk_max_mps3: float = 1000.0
    ax_noise_mps2: float = 8.0
    yaw_accel_max_radps2: float = 10.0
    yaw_noise_radps: float = 0.1
    steer_rate_max_radps: float = math.radians(2000.0)
    steer_noise_rad: float = math.radians(5.0)
    speed_accel_tol_mps: float = 2.0
    speed_accel_tol_rel: float = 0.05
    speed_accel_tau_s: float = 1.0
    speed_accel_lat_max_mps2: float = 3.0  # |r V| above this: not going straight, the check rests
    wheels_speed_tol_mps: float = 2.0
    wheels_speed_tol_rel: float = 0.15
    lat_tol_mps2: float = 4.0
    lat_tol_rel: float = 0.5
    lat_steady_max_mps2: float = 1.2 * G  # |r V| above this is no steady curve: the car slides
    lat_filter_tau_s: float = 0.1
    lat_persist_s: float = 0.5
    brake_switch: bool = False  # check the switch against the pressure (the car sends both)
    brake_switch_pressure_Pa: float = 10.0 * BAR
    brake_switch_persist_s: float = 0.3

    def __post_init__(self) -> None:
        for f in fields(self):  # (not vars(): a compiled dataclass has no __dict__)
            name, v = f.name, getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"SignalCheckConfig.{name} must be > 0, got {v!r}")


_V_MAX: Final = 150.0  # [m/s]
_A_MAX: Final = 3.0 * G
_YAW_MAX: Final = 5.0  # [rad/s]


def _clip(v: float, lim: float) -> float:
    return lim if v > lim else (-lim if v < -lim else v)


# sample instants closer than this are the same sample (float rounding of t - age)
_SAME_INSTANT_S: Final = 1e-7


class _Rate:
    """Change of one held signal between samples, against ``rate x dt + noise``.

    ``timed``: the caller gives each value's own sample instant (the service knows when each wheel
    speed and vehicle speed arrived), so ``dt`` is the time between two samples, also when the value
    did not change. Otherwise ``dt`` is the time since the value last changed (a held value changes
    once per frame), at most ``dt_max`` (the signal's frame period) so that a value constant for a
    while does not excuse any jump: a real value changes by at most ``rate x period`` from one frame
    to the next."""

    __slots__ = ("rate", "noise", "timed", "dt_max", "last", "t_last")

    def __init__(self, rate: float, noise: float, timed: bool, dt_max: float = INF) -> None:
        self.rate = rate
        self.noise = noise
        self.timed = timed
        self.dt_max = dt_max
        self.forget()

    def forget(self) -> None:
        self.last = NAN
        self.t_last = NAN

    def bad(self, v: float, t: float) -> bool:
        """True when ``v`` (sampled at ``t``) is a change no car makes; the first value is the
        baseline."""
        last = self.last
        dt = t - self.t_last
        if self.timed:
            if -_SAME_INSTANT_S < dt < _SAME_INSTANT_S:
                return False  # the held sample again
            self.t_last = t
        elif v == last:
            return False
        else:
            self.t_last = t
            if dt > self.dt_max:
                dt = self.dt_max
        self.last = v
        if last != last or dt != dt:
            return False
        d = v - last
        return (d if d > 0.0 else -d) > self.rate * (dt if dt > 0.0 else 0.0) + self.noise


class _Latch:
    """A fault that sets after ``persist`` failing ticks in a row and clears ``clean`` ticks after
    the last."""

    __slots__ = ("persist", "clean", "run", "since")

    def __init__(self, persist: int, clean: int) -> None:
        self.persist = persist
        self.clean = clean
        self.run = 0
        self.since = clean  # ticks since the last failure that counted

    def update(self, failing: bool) -> bool:
        if failing:
            self.run += 1
            if self.run >= self.persist:
                self.since = 0
                return True
        else:
            self.run = 0
        if self.since < self.clean:
            self.since += 1
            return True
        return False

    def reset(self) -> None:
        self.run = 0
        self.since = self.clean


class SignalChecks:
    """The checks of the module doc; call :meth:`update` every tick with finite inputs,
    :meth:`forget` when the inputs were unknown (the next values are a new baseline)."""

    def __init__(self, dt: float, r_eff_m: float, cfg: SignalCheckConfig | None = None) -> None:
        self.cfg = cfg = cfg or SignalCheckConfig()
        self.dt = dt
        self.r_eff = r_eff_m
        self.wheels = [_Rate(cfg.wheel_accel_max_mps2, cfg.wheel_noise_mps, True) for _ in range(4)]
        self.vx = _Rate(cfg.vx_accel_max_mps2, cfg.vx_noise_mps, True)
        period = max(cfg.frame_period_s, dt)
        self.ax = _Rate(cfg.jerk_max_mps3, cfg.ax_noise_mps2, False, period)
        self.yaw = _Rate(cfg.yaw_accel_max_radps2, cfg.yaw_noise_radps, False, period)
        self.swa = _Rate(cfg.steer_rate_max_radps, cfg.steer_noise_rad, False, period)
        n = lambda s: max(1, int(round(s / dt)))  # noqa: E731
        clean, persist = n(cfg.clean_s), n(cfg.persist_s)
        self._wheel_latch = [_Latch(1, clean) for _ in range(4)]
        self._rate_latch = [_Latch(1, clean) for _ in range(3)]  # vx, IMU, swa
        self._speed_accel = _Latch(persist, clean)
        self._wheels_speed = _Latch(persist, clean)
        self._lat = _Latch(n(cfg.lat_persist_s), clean)
        self._switch = _Latch(n(cfg.brake_switch_persist_s), clean)
        self._hp = ema_gain(dt, cfg.speed_accel_tau_s)
        self._lp = ema_gain(dt, cfg.lat_filter_tau_s)
        self.faults = 0
        self.wheel_mask = 0
        self._jump = False
        self.forget()

    def forget(self) -> None:
        """The inputs were unknown: rates and integrals start again from the next values; latched
        faults run out their clean time."""
        for r in (*self.wheels, self.vx, self.ax, self.yaw, self.swa):
            r.forget()
        self._v_int = NAN  # integral of a_x, started at V
        self._r_lp = 0.0  # low-pass of V - integral
        self._ay_f = NAN
        self._ryaw_f = NAN

    def idle(self, n_ticks: int) -> None:
        """``n_ticks`` passed without a check (inputs unknown, an outage): they count towards the
        clean time."""
        for latch in (
            *self._wheel_latch,
            *self._rate_latch,
            self._speed_accel,
            self._wheels_speed,
            self._lat,
            self._switch,
        ):
            latch.run = 0
            latch.since = min(latch.clean, latch.since + n_ticks)

    def reset(self) -> None:
        self.forget()
        for latch in (
            *self._wheel_latch,
            *self._rate_latch,
            self._speed_accel,
            self._wheels_speed,
            self._lat,
            self._switch,
        ):
            latch.reset()
        self.faults = 0
        self.wheel_mask = 0

    def update(
        self,
        t: float,
        vx: float,
        vx_age: float,
        ax: float,
        ay: float,
        yaw: float,
        swa: float,
        omega: list[float],
        omega_age: list[float],
        v_wx: list[float],
        braking: bool,
        brake_on: bool,
        pressure_Pa: float,
    ) -> int:
        """One tick (``t`` data time [s]; ``v_wx``: eqs. 3-6 wheel-centre speeds); returns the fault
        mask and sets :attr:`wheel_mask` (wheels whose own speed rate failed)."""
        cfg = self.cfg
        moving = vx > cfg.v_min_mps  # a car coming to rest jolts and stops its spin within a tick
        faults = self._rate_checks(t, vx, vx_age, ax, yaw, swa, omega, omega_age, moving)
        jump = self._jump
        # The cross-checks' filters see the values clipped to what a car can do: the rate checks
        # have flagged anything beyond, and an absurd burst must not stay in an integral or a
        # low-pass for minutes.
        vx = _clip(vx, _V_MAX)
        ax = _clip(ax, _A_MAX)
        ay = _clip(ay, _A_MAX)
        yaw = _clip(yaw, _YAW_MAX)
        ry = yaw * vx
        ry_abs = ry if ry > 0.0 else -ry
        if self._speed_accel.update(self._speed_vs_accel(vx, ax, moving, jump, ry_abs)):
            faults |= _SPEED_VS_ACCEL
        # wheels against the vehicle speed (not braking: then every wheel may slip below it)
        far = False if braking else self._wheels_far(vx, omega, v_wx)
        if self._wheels_speed.update(far):
            faults |= _WHEELS_VS_SPEED
        if self._lat.update(self._lat_vs_yaw(ay, ry, ry_abs, moving, jump)):
            faults |= _LAT_ACCEL_VS_YAW
        if cfg.brake_switch and self._switch.update(
            not brake_on and pressure_Pa > cfg.brake_switch_pressure_Pa
        ):
            faults |= _BRAKE_SWITCH
        self.faults = faults
        return faults

    def _rate_checks(
        self,
        t: float,
        vx: float,
        vx_age: float,
        ax: float,
        yaw: float,
        swa: float,
        omega: list[float],
        omega_age: list[float],
        moving: bool,
    ) -> int:
        """The rate checks' faults; sets :attr:`wheel_mask` and whether a value jumped (the
        cross-checks restart then)."""
        r = self.r_eff
        faults = 0
        mask = 0
        wl = self._wheel_latch
        for i in range(4):
            if wl[i].update(self.wheels[i].bad(r * omega[i], t - omega_age[i])):
                mask |= 1 << i
        if mask:
            faults |= _WHEEL_SPEED_RATE
        rl = self._rate_latch
        vx_jump = self.vx.bad(vx, t - vx_age)
        if rl[0].update(vx_jump):
            faults |= _VEHICLE_SPEED_RATE
        imu_a = self.ax.bad(ax, t)  # both rates run every tick: each keeps its own last value
        imu_y = self.yaw.bad(yaw, t)
        if rl[1].update((imu_a or imu_y) and moving):
            faults |= _IMU_RATE
        if rl[2].update(self.swa.bad(swa, t)):
            faults |= _STEERING_RATE
        self.wheel_mask = mask
        self._jump = vx_jump or imu_a or imu_y
        return faults

    def _speed_vs_accel(
        self, vx: float, ax: float, moving: bool, jump: bool, ry_abs: float
    ) -> bool:
        """Vehicle speed against the integrated accelerometer (high-passed: bias and grade drift
        out). Only going nearly straight: in a curve the body's x axis turns (a_x = dV_x/dt - r
        V_y, V_y unknown), and a sliding or spinning car moves sideways while its a_x says little
        about its speed. A value that failed its rate check restarts the comparison: it is flagged
        already, and the next values are compared with each other, not with it."""
        cfg = self.cfg
        vi = self._v_int
        if vi != vi or not moving or jump or ry_abs > cfg.speed_accel_lat_max_mps2:
            vi = vx  # starts again from here
            self._r_lp = 0.0
        else:
            vi += ax * self.dt
        self._v_int = vi
        d = vx - vi
        self._r_lp += self._hp * (d - self._r_lp)
        res = d - self._r_lp
        return (res if res > 0.0 else -res) > cfg.speed_accel_tol_mps + cfg.speed_accel_tol_rel * vx

    def _wheels_far(self, vx: float, omega: list[float], v_wx: list[float]) -> bool:
        """The wheels' median speed (each brought to the CG by eqs. 3-6) far from the vehicle
        speed."""
        cfg = self.cfg
        r = self.r_eff
        vbar = 0.25 * (v_wx[0] + v_wx[1] + v_wx[2] + v_wx[3])
        a0 = r * omega[0] - (v_wx[0] - vbar)
        a1 = r * omega[1] - (v_wx[1] - vbar)
        a2 = r * omega[2] - (v_wx[2] - vbar)
        a3 = r * omega[3] - (v_wx[3] - vbar)
        lo = min4(a0, a1, a2, a3)
        hi = max4(a0, a1, a2, a3)
        dv = 0.5 * (a0 + a1 + a2 + a3 - lo - hi) - vx  # the median of four, without a list
        return (dv if dv > 0.0 else -dv) > cfg.wheels_speed_tol_mps + cfg.wheels_speed_tol_rel * vx

    def _lat_vs_yaw(self, ay: float, ry: float, ry_abs: float, moving: bool, jump: bool) -> bool:
        """Lateral acceleration against yaw rate x speed: r V beyond what tires can hold in a steady
        curve means the car slides (side-slip rate), where the two differ by physics, not by a
        fault."""
        cfg = self.cfg
        f = self._ay_f
        if f != f or jump:
            self._ay_f, self._ryaw_f = ay, ry
        else:
            self._ay_f = f + self._lp * (ay - f)
            self._ryaw_f += self._lp * (ry - self._ryaw_f)
        ayf = self._ay_f
        dl = ayf - self._ryaw_f
        return (
            moving
            and ry_abs <= cfg.lat_steady_max_mps2
            and (dl if dl > 0.0 else -dl)
            > cfg.lat_tol_mps2 + cfg.lat_tol_rel * (ayf if ayf > 0.0 else -ayf)
        )
