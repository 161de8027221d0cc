"""The vehicle speed the estimator uses: the bus speed blended with the integrated accelerometer.

A held bus speed (it arrives every 10-20 ms) is brought to the tick by the acceleration over its
age, and the filter compares it with its own speed at the bus speed's instant: a complementary
filter whose speed follows the accelerometer between frames and the bus speed over ``tau_s``
(``EstimatorConfig.vx_filter_tau_s``). With ``tau_s <= 0`` the speed is the held bus speed brought
to the tick (the paper's configuration).
"""

from __future__ import annotations

from typing import Final

from brakesense.estimation.filters import ema_gain

NAN: Final = float("nan")


class SpeedFilter:
    __slots__ = ("dt", "alpha", "v")

    def __init__(self, dt_s: float, tau_s: float) -> None:
        self.dt = dt_s
        self.alpha = ema_gain(dt_s, tau_s)
        self.v = NAN

    def reset(self) -> None:
        """Start again from the next bus speed."""
        self.v = NAN

    def update(self, vx_bus: float, ax: float, vx_age_s: float) -> float:
        """One tick: the bus speed ``vx_bus`` sampled ``vx_age_s`` ago, the acceleration ``ax``; the
        speed."""
        v = self.v
        if self.alpha >= 1.0 or v != v:
            v = vx_bus + ax * vx_age_s  # the held bus speed, brought to this tick
        else:
            # the bus speed is compared with the filter's speed at the bus speed's own instant
            v += self.dt * ax + self.alpha * (vx_bus - v + ax * vx_age_s - self.dt * ax)
            if v < 0.0:
                v = 0.0
        self.v = v
        return v
