"""The vehicle speed the estimator uses: the bus speed blended with the integrated accelerometer.

A held bus speed (it arrives every 10-20 ms) is brought to the tick by the acceleration over its
age, and the filter compares it with its own speed at the bus speed's instant: a complementary
filter whose speed follows the accelerometer between frames and the bus speed over ``tau_s``
(``EstimatorConfig.vx_filter_tau_s``). With ``tau_s <= 0`` the speed is the held bus speed brought
to the tick (the paper's configuration).

A complementary filter turns a constant accelerometer error ``b`` into a steady speed error ``b
tau``: 0.01 m/s for 0.2 m/s^2 (a 2 % road grade, the body's pitch, a sensor offset), 0.1 % of slip
at 10 m/s, where a wheel below its peak has its force from its slip. With ``bias_tau_s > 0``
(``EstimatorConfig.vx_filter_bias_tau_s``) a second state learns that error from the same
comparison with the bus speed, over ``bias_tau_s``, and the steady error is 0 (a PI complementary
filter: ``s^2 + s/tau + 1/(tau T_b)``, poles near ``-1/T_b`` and ``-1/tau`` for ``T_b >> tau``).
The learnt error is bounded by ``BIAS_MAX`` (a 20 % grade).
"""

from __future__ import annotations

from typing import Final

from brakesense.estimation.filters import ema_gain

NAN: Final = float("nan")
BIAS_MAX: Final = 2.0  # [m/s^2]


class SpeedFilter:
    __slots__ = ("dt", "alpha", "beta", "v", "bias")

    def __init__(self, dt_s: float, tau_s: float, bias_tau_s: float = 0.0) -> None:
        self.dt = dt_s
        self.alpha = ema_gain(dt_s, tau_s)
        # per tick: the bias moves by alpha / T_b of the speed's innovation, i.e. e / (tau T_b) dt
        self.beta = self.alpha / bias_tau_s if bias_tau_s > 0 and self.alpha < 1.0 else 0.0
        self.v = NAN
        self.bias = 0.0  # what the accelerometer reads less than the car's acceleration [m/s^2]

    def reset(self) -> None:
        """Start again from the next bus speed (the learnt accelerometer error too)."""
        self.v = NAN
        self.bias = 0.0

    def update(self, vx_bus: float, ax: float, vx_age_s: float) -> float:
        """One tick: the bus speed ``vx_bus`` sampled ``vx_age_s`` ago, the acceleration ``ax``; the
        speed."""
        v = self.v
        if self.alpha >= 1.0 or v != v:
            v = vx_bus + ax * vx_age_s  # the held bus speed, brought to this tick
        else:
            a = ax + self.bias
            # the bus speed is compared with the filter's speed at the bus speed's own instant
            e = vx_bus - v + a * vx_age_s - self.dt * a
            v += self.dt * a + self.alpha * e
            if v < 0.0:
                v = 0.0
            if self.beta > 0.0:
                b = self.bias + self.beta * e
                if b == b:  # a NaN input would stick in it until a reset
                    self.bias = BIAS_MAX if b > BIAS_MAX else -BIAS_MAX if b < -BIAS_MAX else b
        self.v = v
        return v
