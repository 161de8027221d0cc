"""Sprung body on four springs: static equilibrium and the ride (heave, pitch, roll) coordinates.

Coordinates are *compressions*: heave ``h`` (down positive), pitch ``p`` (front compresses, nose
down positive) and roll ``q`` (left compresses positive). Corner i's wheel travel (bump positive) is
``u_i = h + x_i p + y_i q``; the strut compresses ``s_i = e_i u_i`` (what the deflection sensor
reads); the vertical force on the body is ``k_i e_i s_i = k_i e_i^2 u_i`` (plus damping). Inertial
forces act at the sprung CG height (pitch and roll centres at ground level: no anti-dive or
anti-squat geometry), so steady load transfer through the springs is m_s a h_s / l, and the whole
car transfers m a h_c / l as eqs. 7-10 assume.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from brakesense.units import G
from brakesense.vehicle import VehicleParams


@dataclass(frozen=True)
class SprungBody:
    """Sprung-mass properties of one loaded vehicle (empty car plus payload)."""

    m_s: float  # sprung mass [kg]
    x_s: float  # sprung CG, x from the empty-car CG [m]
    y_s: float
    h_s: float  # sprung CG height [m]
    i_x: float  # roll inertia about the sprung CG [kg m^2]
    i_y: float  # pitch inertia


def empty_sprung_cg(p: VehicleParams) -> tuple[float, float]:
    """(x, height) of the empty sprung CG such that the whole empty car's CG is at x=0, height
    hc."""
    mu = np.asarray(p.m_unsprung_kg)
    ms0 = p.m_sprung_empty_kg
    x_s0 = -float(mu @ p.x_wheel_m) / ms0
    h_s0 = (p.m_empty_kg * p.hc_m - p.m_unsprung_total_kg * p.h_unsprung_m) / ms0
    return x_s0, h_s0


def sprung_body(
    p: VehicleParams, payload_kg: float, payload_xyz_m: tuple[float, float, float]
) -> SprungBody:
    """Empty sprung mass plus a point payload at (x, y, z) [m] (z: height above ground)."""
    x_s0, h_s0 = empty_sprung_cg(p)
    ms0 = p.m_sprung_empty_kg
    px, py, pz = payload_xyz_m
    m_s = ms0 + payload_kg
    x_s = (ms0 * x_s0 + payload_kg * px) / m_s
    y_s = payload_kg * py / m_s
    h_s = (ms0 * h_s0 + payload_kg * pz) / m_s
    # Parallel-axis terms keep the inertias consistent as the payload moves the CG.
    i_x = (
        p.ix_sprung_kgm2
        + ms0 * (h_s0 - h_s) ** 2
        + payload_kg * ((py - y_s) ** 2 + (pz - h_s) ** 2)
    )
    i_y = (
        p.iy_sprung_kgm2
        + ms0 * ((x_s0 - x_s) ** 2 + (h_s0 - h_s) ** 2)
        + payload_kg * ((px - x_s) ** 2 + (pz - h_s) ** 2)
    )
    return SprungBody(m_s, x_s, y_s, h_s, i_x, i_y)


def corner_matrix(p: VehicleParams) -> np.ndarray:
    """A (4x3) with u = A @ [h, p, q]."""
    return np.column_stack([np.ones(4), p.x_wheel_m, p.y_wheel_m])


def static_ride(p: VehicleParams, body: SprungBody) -> np.ndarray:
    """Static [h, p, q] that balances gravity on the sprung CG with the four springs."""
    a = corner_matrix(p)
    k = a.T @ (p.wheel_rate_N_per_m[:, None] * a)
    rhs = body.m_s * G * np.array([1.0, body.x_s, body.y_s])
    return np.linalg.solve(k, rhs)


def static_spring_deflections(
    p: VehicleParams, payload_kg: float, payload_xyz_m: tuple[float, float, float]
) -> np.ndarray:
    """Strut deflections s_i [m] at rest for the given payload."""
    body = sprung_body(p, payload_kg, payload_xyz_m)
    return np.asarray(p.e_projection) * (corner_matrix(p) @ static_ride(p, body))


def empty_static_deflections(p: VehicleParams) -> np.ndarray:
    """Spring deflections s0 [m] of the empty vehicle at rest (what the factory calibration
    records).

    The sprung body is a rigid plate on four springs: heave, pitch and roll balance gravity. The
    empty sprung CG sits where the whole-car CG is at the origin once the unsprung masses are
    counted.
    """
    return static_spring_deflections(p, payload_kg=0.0, payload_xyz_m=(0.0, 0.0, 0.0))
