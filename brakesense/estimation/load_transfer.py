"""Load transfer through the pitch and roll of the sprung mass (extends eqs. 7-10 in time).

Eqs. 7-10 are quasi-static: the load moves between the axles the instant the car decelerates. In a
car only the unsprung masses' share does; the sprung body's share goes through its springs and
dampers. The body pitches, and until the pitch settles part of the braking moment accelerates the
pitch instead of loading the front axle. Pitch of the sprung mass about its CG (no anti-dive
geometry)::

    I_y th'' + C_th th' + K_th th = M(t) = m_s h_s a_x
    K_th = sum_i k_w,i x_i^2,  C_th = sum_i c_w,i x_i^2

with wheel rates ``k_w = k e^2``, ``c_w = c e^2`` and the corners' ``x_i``; the struts carry
``M_s = K_th th + C_th th'`` (steady state: ``M_s = M``). The same for roll with ``I_x``, ``y_i``
and ``a_y``. For the shipped car the pitch mode is ~1.5 Hz with ~0.5 damping ratio: the strut moment
lags a brake application by ~50 ms and overshoots, which is what the tire loads, and so the brake
forces, do.

:class:`LoadTransfer` returns the *effective* moments that replace ``m h_c a_x`` and ``m h_c a_y``
in eqs. 7-10::

    M_x = m_s h_s a_x,pitch + m_u h_u a_x          M_y = m_s h_s a_y,roll + m_u h_u a_y

where ``a_x,pitch = M_s / (m_s h_s)`` is the acceleration the struts have transferred so far and
``m_s h_s = m h_c - m_u h_u``, the payload taken at the CG height ``h_c`` (its real height is not
observable from static deflections). With the filter settled, ``M_x = m h_c a_x``: eqs. 7-10
exactly.

Integrated semi-implicitly at the estimator's tick (stable for ``dt`` well below ``2 / omega_n``,
i.e. 0.17 s for the shipped car's roll mode); it starts settled at the first tick and after every
invalid input.

The model is the textbook sprung body without anti-dive/anti-squat geometry (the same structure as
the project's simulator). A real car's suspension links carry part of the braking moment straight to
the body, which shortens the lag: set ``load_dynamics=False`` where that matters more than the pitch
mode.
"""

from __future__ import annotations

import math

from brakesense.vehicle import VehicleParams


class LoadTransfer:
    """Pitch and roll filters of the module doc; :meth:`update` once per tick with finite inputs."""

    __slots__ = (
        "dt",
        "m_u_h_u",
        "hc",
        "k_p",
        "c_p",
        "i_p",
        "k_r",
        "c_r",
        "i_r",
        "th",
        "thd",
        "ph",
        "phd",
        "started",
    )

    def __init__(self, vehicle: VehicleParams, dt: float) -> None:
        self.dt = float(dt)
        e = vehicle.e_projection
        kw = [k * ei * ei for k, ei in zip(vehicle.k_spring_N_per_m, e)]
        cw = [c * ei * ei for c, ei in zip(vehicle.c_damper_Ns_per_m, e)]
        x: list[float] = vehicle.x_wheel_m.tolist()
        y: list[float] = vehicle.y_wheel_m.tolist()
        self.k_p: float = sum(k * xi * xi for k, xi in zip(kw, x))
        self.c_p: float = sum(c * xi * xi for c, xi in zip(cw, x))
        self.k_r: float = sum(k * yi * yi for k, yi in zip(kw, y))
        self.c_r: float = sum(c * yi * yi for c, yi in zip(cw, y))
        self.i_p = float(vehicle.iy_sprung_kgm2)
        self.i_r = float(vehicle.ix_sprung_kgm2)
        for name, v in (
            ("iy_sprung_kgm2", self.i_p),
            ("ix_sprung_kgm2", self.i_r),
            ("pitch stiffness", self.k_p),
            ("roll stiffness", self.k_r),
        ):
            if not v > 0:
                raise ValueError(
                    f"vehicle '{vehicle.name}': {name} must be > 0 for the load-transfer dynamics, "
                    f"got {v} (fix the vehicle file, or set EstimatorConfig.load_dynamics=False)"
                )
        self.m_u_h_u: float = vehicle.m_unsprung_total_kg * vehicle.h_unsprung_m
        self.hc: float = vehicle.hc_m
        self.reset()

    def reset(self) -> None:
        """Settle at the next :meth:`update` (start, or after an interruption)."""
        self.started = False
        self.th = self.thd = self.ph = self.phd = 0.0

    @property
    def pitch_rad(self) -> float:
        """Body pitch from the load transfer, nose down positive [rad] (0 before the first
        update)."""
        return -self.th

    def natural_frequencies_hz(self) -> tuple[float, float]:
        """(pitch, roll) undamped natural frequencies of the sprung mass [Hz]."""
        return (
            math.sqrt(self.k_p / self.i_p) / (2 * math.pi),
            math.sqrt(self.k_r / self.i_r) / (2 * math.pi),
        )

    def update(self, mass: float, ax: float, ay: float) -> tuple[float, float]:
        """One tick: total mass [kg], accelerations [m/s^2]; returns (M_x, M_y) [N m] of the module
        doc."""
        msh = mass * self.hc - self.m_u_h_u  # m_s h_s with the payload at the CG height
        mp = msh * ax
        mr = msh * ay
        if not self.started:
            self.th, self.thd = mp / self.k_p, 0.0
            self.ph, self.phd = mr / self.k_r, 0.0
            self.started = True
        else:
            dt = self.dt
            self.thd += dt * (mp - self.c_p * self.thd - self.k_p * self.th) / self.i_p
            self.th += dt * self.thd
            self.phd += dt * (mr - self.c_r * self.phd - self.k_r * self.ph) / self.i_r
            self.ph += dt * self.phd
        muh = self.m_u_h_u
        mx = self.k_p * self.th + self.c_p * self.thd + muh * ax
        my = self.k_r * self.ph + self.c_r * self.phd + muh * ay
        # overflowed (absurd inputs): start settled on the next tick
        if mx - mx != 0.0 or my - my != 0.0:
            self.started = False
        return mx, my
