"""The estimator's inputs held between their frames, and the 1 ms tick's sample made from them.

A bus message brings its signals every 10-20 ms; the estimator runs every 1 ms of data time. Per
input slot this keeps the latest value, the data time until which it is fresh (the frame's time plus
the input's timeout) and the data time of the frame that brought it [us]. :meth:`HeldInputs.fill`
writes the :class:`~brakesense.estimation.pipeline.SensorSample` of one tick: a value that is no
longer fresh reads NaN (the estimator's missing signal), each wheel speed carries its age, and a
car without a vehicle-speed signal gets the fastest plausible wheel's.

Pure and deterministic (data time only, no I/O), so it is part of the compiled core: the service
core (:class:`brakesense.service.core.InputAggregator`) decodes the frames and stores their values
here, and every tick of live, replay and evaluation runs :meth:`HeldInputs.fill`. The slot numbers
come from the service's input table; nothing here knows a signal name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from brakesense.estimation.pipeline import SensorSample

NAN: Final = math.nan
NEVER_US: Final = -(1 << 62)  # an ``until`` of a value never received: never fresh


@dataclass(frozen=True)
class InputSlots:
    """Where each estimator input sits in the held lists (the service's input table)."""

    n: int  # number of slots
    wheels: tuple[int, int, int, int]  # wheel speeds FL, FR, RL, RR [rad/s]
    deflections: tuple[int, int, int, int]  # spring deflections FL, FR, RL, RR [m]
    vx: int
    ax: int
    ay: int
    yaw: int
    swa: int
    brake_pressure: int
    brake_switch: int


class HeldInputs:
    """Latest value, freshness and stamp per input slot; :meth:`fill` makes a tick's sample.

    ``values``, ``until`` and ``stamp`` are written by the frame decoder (one entry per slot);
    ``configured`` says which inputs the configuration maps; ``stale_groups``: (InputStale bit, the
    configured slots of that group) for the bitmask :meth:`fill` returns; ``r_eff_m``: the rolling
    radius the wheel-speed fallback for a missing vehicle speed uses."""

    def __init__(
        self,
        slots: InputSlots,
        configured: list[bool],
        stale_groups: list[tuple[int, list[int]]],
        r_eff_m: float,
    ) -> None:
        n = slots.n
        if len(configured) != n:
            raise ValueError(f"HeldInputs: {len(configured)} configured flags for {n} slots")
        self.slots = slots
        self.values: list[float] = [NAN] * n
        self.until: list[int] = [NEVER_US] * n  # fresh while t_us <= until
        self.stamp: list[int] = [0] * n  # data time of the frame that brought the value [us]
        self.configured: list[bool] = list(configured)
        self.stale_groups = stale_groups
        self.r_eff = r_eff_m
        self.ever_fresh = False  # all four wheel speeds were fresh on some tick
        # the slots as native ints: fill() reads them every tick, a tuple index would box them
        w, d = slots.wheels, slots.deflections
        self._w0, self._w1, self._w2, self._w3 = w[0], w[1], w[2], w[3]
        self._d0, self._d1, self._d2, self._d3 = d[0], d[1], d[2], d[3]
        self._vx = slots.vx
        self._ax = slots.ax
        self._ay = slots.ay
        self._yaw = slots.yaw
        self._swa = slots.swa
        self._bp = slots.brake_pressure
        self._bs = slots.brake_switch
        # the lists fill() writes the per-wheel values into: a sample made by new_sample() holds
        # these very lists, so a tick copies nothing
        self.omega: list[float] = [NAN] * 4
        self.omega_age: list[float] = [0.0] * 4
        self.deflection: list[float] = [NAN] * 4

    def new_sample(self) -> SensorSample:
        """A sample whose per-wheel lists are this object's (what the service reuses every tick)."""
        return SensorSample(
            NAN,
            NAN,
            NAN,
            NAN,
            NAN,
            self.omega,  # type: ignore[arg-type]  # a list, as the service's samples hold
            False,
            NAN,
            self.deflection,  # type: ignore[arg-type]
            True,
            0.0,
            self.omega_age,  # type: ignore[arg-type]
        )

    def _held(self, i: int, t: int) -> float:
        """Slot ``i``'s value if fresh at ``t``, NaN otherwise; 0 for an input not configured (a
        car without that signal: the estimator takes it as zero)."""
        if not self.configured[i]:
            return 0.0
        return self.values[i] if t <= self.until[i] else NAN

    def _wheel(self, k: int, i: int, t: int) -> bool:
        """Wheel ``k`` from slot ``i`` into the held lists; False when its speed is not fresh."""
        if t <= self.until[i]:
            self.omega[k] = self.values[i]
            a = t - self.stamp[i]
            # never negative (a frame stamped ahead of a stepped-back clock)
            self.omega_age[k] = a * 1e-6 if a > 0 else 0.0
            return True
        self.omega[k] = NAN
        return False

    def _deflection(self, k: int, i: int, t: int) -> None:
        self.deflection[k] = self.values[i] if self.configured[i] and t <= self.until[i] else NAN

    def fill(self, t: int, s: SensorSample, bad_wheels: int = 0) -> int:
        """Write the inputs at data time ``t`` [us] into ``s``; returns the stale-group bitmask.
        ``bad_wheels``: bitmask of wheels whose speed the estimator found implausible (left out of
        the vehicle-speed fallback)."""
        fresh = self._wheel(0, self._w0, t)
        fresh = self._wheel(1, self._w1, t) and fresh
        fresh = self._wheel(2, self._w2, t) and fresh
        fresh = self._wheel(3, self._w3, t) and fresh
        self._vehicle_speed(t, s, fresh, bad_wheels)
        s.ax_mps2 = self._held(self._ax, t)
        s.ay_mps2 = self._held(self._ay, t)
        s.yaw_rate_radps = self._held(self._yaw, t)
        s.swa_rad = self._held(self._swa, t)
        bp, bs = self._bp, self._bs
        bp_fresh = self.configured[bp] and t <= self.until[bp]
        bs_fresh = self.configured[bs] and t <= self.until[bs]
        s.brake_pressure_Pa = self.values[bp] if bp_fresh else NAN
        s.brake_on = bs_fresh and self.values[bs] > 0.5
        # every configured brake input stale: braking unknown
        s.brake_valid = bp_fresh or bs_fresh
        self._deflection(0, self._d0, t)
        self._deflection(1, self._d1, t)
        self._deflection(2, self._d2, t)
        self._deflection(3, self._d3, t)
        _share(s, self.omega, self.omega_age, self.deflection)
        if fresh:
            self.ever_fresh = True
        return self._stale_mask(t)

    def _vehicle_speed(self, t: int, s: SensorSample, wheels_fresh: bool, bad_wheels: int) -> None:
        """The vehicle speed and its age: the signal, or without one the fastest plausible wheel
        (all four if none is), with that wheel's age."""
        vx = self._vx
        if self.configured[vx]:
            s.vx_mps = self.values[vx] if t <= self.until[vx] else NAN
            a = t - self.stamp[vx]
            s.vx_age_s = a * 1e-6 if a > 0 else 0.0
        elif not wheels_fresh:
            s.vx_mps = NAN
        else:
            om = self.omega
            skip = bad_wheels if bad_wheels != 15 else 0
            j = -1
            for k in range(4):
                if not skip >> k & 1 and (j < 0 or om[k] > om[j]):
                    j = k
            s.vx_mps = om[j] * self.r_eff
            s.vx_age_s = self.omega_age[j]

    def _stale_mask(self, t: int) -> int:
        until = self.until
        mask = 0
        for bit, group in self.stale_groups:
            for i in group:
                if t > until[i]:
                    mask |= bit
                    break
        return mask


def _share(s: SensorSample, omega: list[float], age: list[float], defl: list[float]) -> None:
    """The held per-wheel values into a sample that does not hold the lists themselves (one made
    elsewhere: a test's, with lists or arrays of its own)."""
    if s.omega_radps is not omega:
        s.omega_radps[:] = omega
    if s.omega_age_s is not age:
        s.omega_age_s[:] = age
    if s.deflection_m is not defl:
        s.deflection_m[:] = defl
