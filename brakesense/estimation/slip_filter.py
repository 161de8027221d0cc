"""The slip each wheel's brake force is read at: eq. 2's slip through a per-wheel Kalman filter.

The slip is modelled as a random walk (variance ``q`` per tick,
``EstimatorConfig.slip_filter_q_per_s``) measured by each new wheel-speed sample with noise
``(wheel_speed_noise_mps / V)^2``: a held bus value (its age grew by a tick) is no new measurement.
An innovation beyond ``slip_filter_jump_sigma`` standard deviations raises the variance first, so
that a real jump (an ABS release) comes through at once. Below eq. 2's speed guard the slip is 0 by
definition (the car is stopping): the filter goes to it over ``SLIP_STOP_TAU_S``, whatever the noise
model would say there, so that a locked wheel's -1 does not linger into the standstill. Disabled
(``q`` or the noise 0, the paper's configuration), the slip is eq. 2's own.
"""

from __future__ import annotations

from typing import Final

from brakesense.estimation.filters import ema_gain

SLIP_STOP_TAU_S: Final = 0.02
NAN: Final = float("nan")
INF: Final = float("inf")


class SlipFilter:
    __slots__ = ("enabled", "q", "r", "jump", "stop", "half_dt", "v_min", "slip", "p", "age")

    def __init__(
        self, dt_s: float, q_per_s: float, noise_mps: float, jump_sigma: float, v_min_mps: float
    ) -> None:
        self.enabled = q_per_s > 0 and noise_mps > 0
        self.q = q_per_s * dt_s  # variance growth per tick
        self.r = noise_mps**2  # [m^2/s^2], over V^2 per sample
        self.jump = 1.0 / (jump_sigma * jump_sigma) if jump_sigma > 0 else 0.0
        self.stop = ema_gain(dt_s, SLIP_STOP_TAU_S)
        self.half_dt = 0.5 * dt_s
        self.v_min = v_min_mps
        self.slip = [NAN, NAN, NAN, NAN]  # the filtered slip per wheel
        self.p = [0.0, 0.0, 0.0, 0.0]  # its variance
        # the last tick's wheel-speed ages: one not a tick older is new
        self.age = [
            INF,
            INF,
            INF,
            INF,
        ]

    def reset(self) -> None:
        """Start again from the next samples."""
        self.slip[:] = (NAN, NAN, NAN, NAN)
        self.p[:] = (0.0, 0.0, 0.0, 0.0)
        self.age[:] = (INF, INF, INF, INF)

    def update(
        self, slip: list[float], ages: list[float], v_wx: list[float], low: list[bool]
    ) -> list[float]:
        """One tick: eq. 2's slip, the wheel speeds' ages, the wheel-centre speeds (eqs. 3-6) and
        eq. 2's speed guard per wheel; returns the filtered slip (this filter's list, updated in
        place)."""
        sf = self.slip
        if not self.enabled:
            sf[:] = slip
            return sf
        pv = self.p
        last = self.age
        q = self.q
        r = self.r
        jump = self.jump
        stop = self.stop
        half = self.half_dt
        vmin = self.v_min
        for i in range(4):
            ag = ages[i]
            if low[i]:
                f = sf[i]
                sf[i] = slip[i] if f != f else f + stop * (slip[i] - f)
                pv[i] = r / (vmin * vmin)
                last[i] = ag
                continue
            p = pv[i] + q
            # a held value is a tick older; a new one younger, also with some jitter
            if ag < last[i] + half:
                d = v_wx[i]
                if d < vmin:
                    d = vmin
                rv = r / (d * d)
                f = sf[i]
                if f != f:  # first sample after a (re)start
                    sf[i] = slip[i]
                    p = rv
                else:
                    inn = slip[i] - f
                    # variance at which this innovation is jump_sigma sigmas
                    e2 = inn * inn * jump - rv
                    if e2 > p:
                        p = e2
                    g = p / (p + rv)
                    sf[i] = f + g * inn
                    p -= g * p
            pv[i] = p
            last[i] = ag
        return sf
