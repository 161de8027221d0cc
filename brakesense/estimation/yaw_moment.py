"""The yaw moment of the four brake forces, from how the car yaws and how it is steered (not in the
paper).

The force balance (:mod:`.force_balance`) pins the sum of the four forces; on a split-mu road it
cannot say which side brakes harder. The car can: more force on one side turns it towards that side,
and the driver holds it straight with counter-steer. With the lateral tire forces linear in the slip
angles (a single-track model, small angles, axle cornering stiffnesses ``C_f``, ``C_r``)::

    m a_y        = F_yf + F_yr
    I_z r_dot    = l_f F_yf - l_r F_yr + M_x
    M_x          = (t_f / 2)(F_x,FR - F_x,FL) + (t_r / 2)(F_x,RR - F_x,RL)
    F_yf / C_f - F_yr / C_r = delta - L r / V_x   (the two slip angles less the unknown side slip)

so, with the side slip eliminated and ``C_eq = C_f C_r / (C_f + C_r)``::

    F_yf = C_eq (delta - L r / V_x) + (C_eq / C_r) m a_y
    M_x  = I_z r_dot + l_r m a_y - L F_yf                                        (N m)

``delta`` is the road-wheel angle (steering-wheel angle / ratio). The stiffnesses are the tire
file's (``Pac2002Tire.cornering_stiffness``, two tires per axle): at the static axle loads, or, with
``ky`` given, while braking each wheel's at its own load and reduced by its slip ratio with the
Magic Formula's combined-slip weight ``G_yk = cos(atan(r_By1 kappa))`` (a braked tire near its peak
slip has 15-20 % less; the load transfer raises the front axle's and lowers the rear's). The
measurement's standard deviation is ``rel_sigma`` of the lateral term plus a floor for the yaw-rate
derivative's and accelerometer's noise. The inputs are low-passed
over ``tau_s`` (the tires' relaxation and the ABS cycle average out); ``FrictionFilter.observe_yaw``
takes ``M_x`` as a measurement of the friction states.
"""

from __future__ import annotations

import math
from typing import Final

from brakesense.estimation.filters import ema_gain

NAN: Final = float("nan")
INF: Final = float("inf")
# below this the slip-angle model is not used (r / V_x, and a driver steering at parking speed)
V_MIN_MPS: Final = 5.0
AY_MAX_MPS2: Final = 3.0  # the tires' linear range
OFFSET_TAU_S: Final = 1.0  # the offset is the model's mean over about this long before a braking


class YawMoment:
    __slots__ = (
        "alpha",
        "alpha_off",
        "inv_dt",
        "c_eq",
        "c_eq_over_cr",
        "L",
        "lr",
        "iz",
        "inv_ratio",
        "half_t",
        "rel_sigma",
        "floor_Nm",
        "ky_amp",
        "ky_load",
        "r_by1",
        "cf0",
        "cr0",
        "c_eq0",
        "c_eq_over_cr0",
        "r_f",
        "ay_f",
        "delta_f",
        "rdot_f",
        "offset",
        "n_off",
        "value",
        "var",
        "ok",
    )

    def __init__(
        self,
        dt_s: float,
        tau_s: float,
        c_front_N_per_rad: float,
        c_rear_N_per_rad: float,
        lf_m: float,
        lr_m: float,
        iz_kgm2: float,
        steering_ratio: float,
        tf_m: float,
        tr_m: float,
        rel_sigma: float = 0.4,
        floor_Nm: float = 150.0,
        ky: tuple[float, float, float] | None = None,
    ) -> None:
        """``ky``: the tire's cornering stiffness as ``(A, B, r_By1)``, ``K_y(Fz) = A sin(2
        atan(Fz / B))`` and the combined-slip weight's ``r_By1``, for the stiffness at each wheel's
        load and slip while braking; None: the static axle stiffnesses throughout."""
        self.cf0, self.cr0 = c_front_N_per_rad, c_rear_N_per_rad
        self.ky_amp, self.ky_load, self.r_by1 = ky if ky is not None else (0.0, 1.0, 0.0)
        self.alpha = ema_gain(dt_s, tau_s)
        self.alpha_off = ema_gain(dt_s, OFFSET_TAU_S)
        self.inv_dt = 1.0 / dt_s
        self.c_eq = self.c_eq_over_cr = 0.0
        self._stiffness(self.cf0, self.cr0)
        self.c_eq0, self.c_eq_over_cr0 = self.c_eq, self.c_eq_over_cr
        self.L = lf_m + lr_m
        self.lr = lr_m
        self.iz = iz_kgm2
        self.inv_ratio = 1.0 / steering_ratio
        # lever arm of each wheel's braking force about the CG, + right / - left (M_x = sum half_t_i
        # * F_x,i)
        self.half_t = [-0.5 * tf_m, 0.5 * tf_m, -0.5 * tr_m, 0.5 * tr_m]
        self.rel_sigma = rel_sigma
        self.floor_Nm = floor_Nm
        self.reset()

    def reset(self) -> None:
        self.r_f = NAN
        self.ay_f = 0.0
        self.delta_f = 0.0
        self.rdot_f = 0.0
        self.offset = 0.0
        self.n_off = 0  # ticks the offset has been learnt over
        self.value = NAN
        self.var = INF
        self.ok = False

    def _stiffness(self, cf: float, cr: float) -> None:
        self.c_eq = cf * cr / (cf + cr)
        self.c_eq_over_cr = cf / (cf + cr)

    def _static_stiffness(self) -> None:
        self.c_eq, self.c_eq_over_cr = self.c_eq0, self.c_eq_over_cr0

    def _braked_stiffness(self, fz: list[float], slip: list[float]) -> None:
        """The axle stiffnesses at each wheel's load ``fz`` [N] and slip ratio ``slip``; the static
        ones where a load is not positive or a value is NaN (nothing to scale by)."""
        b, r = self.ky_load, self.r_by1
        cf = cr = 0.0
        for i in range(4):
            u, k = fz[i] / b, r * slip[i]
            if not (u > 0.0 and k == k):
                self._static_stiffness()
                return
            # sin(2 atan u) = 2u / (1 + u^2), cos(atan k) = 1 / sqrt(1 + k^2)
            c = 2.0 * u / (1.0 + u * u) / math.sqrt(1.0 + k * k)
            if i < 2:
                cf += c
            else:
                cr += c
        self._stiffness(self.ky_amp * cf, self.ky_amp * cr)

    def update(
        self,
        yaw_rate: float,
        ay: float,
        swa: float,
        vx: float,
        mass: float,
        braking: bool,
        fz: list[float],
        slip: list[float],
    ) -> bool:
        """One tick of the filters; :attr:`value` (M_x [N m]) and :attr:`var` where :attr:`ok`.
        While not braking the brake forces have no moment: what the model reads then is its offset
        (a steering-angle or yaw-rate sensor offset, a tire pull), learnt over ``OFFSET_TAU_S`` with
        the static stiffnesses and taken off while braking; ``fz`` [N] and ``slip`` per wheel give
        the braked stiffnesses (with ``ky``)."""
        a = self.alpha
        delta = swa * self.inv_ratio
        r_f = self.r_f
        if r_f != r_f:  # NaN: the first tick
            self.r_f = yaw_rate
            self.ay_f = ay
            self.delta_f = delta
            self.ok = False
            return False
        r_new = r_f + a * (yaw_rate - r_f)
        self.rdot_f = (
            r_new - r_f
        ) * self.inv_dt  # of the low-passed rate: as filtered as the other inputs
        self.r_f = r_new
        self.ay_f += a * (ay - self.ay_f)
        self.delta_f += a * (delta - self.delta_f)
        ok = vx > V_MIN_MPS and -AY_MAX_MPS2 < self.ay_f < AY_MAX_MPS2
        if not ok:
            self.ok = False
            return False
        if braking and self.ky_amp > 0.0:
            self._braked_stiffness(fz, slip)
        else:
            self._static_stiffness()
        may = mass * self.ay_f
        lat = self.c_eq * (self.delta_f - self.L * r_new / vx) + self.c_eq_over_cr * may
        m = self.iz * self.rdot_f + self.lr * may - self.L * lat
        if not braking:
            self.offset += (m - self.offset) * (1.0 if self.n_off == 0 else self.alpha_off)
            self.n_off += 1
        # the offset (learnt with the static stiffnesses) comes from the steering and yaw-rate
        # terms, which scale with C_eq: taken off at the stiffness of the moment
        self.value = m - self.offset * (self.c_eq / self.c_eq0)
        s = self.rel_sigma * self.L * lat
        self.var = s * s + self.floor_Nm * self.floor_Nm
        self.ok = ok
        return ok
