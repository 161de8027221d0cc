"""Wheel kinematics and vertical loads (paper Sec. 3, eqs. 2-10).

Conventions (SI, vehicle frame of :mod:`brakesense.vehicle`): x forward, y left, z up; wheel order
FL, FR, RL, RR. ``ax > 0`` accelerates forward (braking gives ``ax < 0``), ``ay > 0`` points left (a
left turn), ``yaw_rate > 0`` turns left. Slip ratio is negative while braking (eq. 2), matching
:mod:`brakesense.tire`.

Two forms of every function:

* numpy functions (``wheel_axle_velocities``, ``slip_ratio``, ``vertical_loads``) that broadcast
  over any leading shape ``[..., 4]`` (time series, tests, training-data generation), with ``out=``
  parameters;
* :class:`WheelKinematics`, the per-tick form the live estimator uses: constants folded once, plain
  Python float arithmetic on the four wheels (cheaper than numpy on 4-element arrays), results
  written into preallocated lists. The two forms are checked against each other in the tests.

Deviations from the paper as printed, both typos in the source:

* eqs. 3-4 print ``(V_x + psi_dot*l_f) sin(delta)``. The front wheel-centre velocity is
  ``(V_x -/+ psi_dot*t_f/2, V_y + psi_dot*l_f)`` and its component along the wheel heading ``delta``
  is ``v_x cos(delta) + v_y sin(delta)``, so the lateral velocity ``V_y`` belongs there (the paper's
  own text says eqs. 3-6 are built from V_x, V_y and the yaw rate). With ``V_x`` in that term a 20
  deg steering-wheel angle at 100 km/h would add ~0.6 m/s, i.e. a 2 % slip error. ``V_y`` is not
  measured on the bus; the estimator passes ``vy = 0`` (small at |SWA| <= 20 deg, where the
  estimator is active).
* eqs. 7-8 (front wheels) print the rear track ``t_r`` and eqs. 9-10 (rear wheels) the front track
  ``t_f`` in the lateral load-transfer term. The lateral load transferred across an axle acts over
  *that* axle's track, so the front uses ``t_f`` and the rear ``t_r``; that is what is implemented.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from brakesense.units import G
from brakesense.vehicle import VehicleParams

# below this max(r*omega, V_wx) the slip ratio is reported as 0 (eq. 2 guard)
SLIP_V_MIN_MPS: Final = 0.2


def steer_angle(swa_rad: float | np.ndarray, steering_ratio: float) -> float | np.ndarray:
    """Road-wheel steer angle delta = SWA / steering_ratio [rad]."""
    return swa_rad / steering_ratio


def wheel_axle_velocities(
    vx: float | np.ndarray,
    yaw_rate: float | np.ndarray,
    delta: float | np.ndarray,
    lf: float,
    tf: float,
    tr: float,
    vy: float | np.ndarray = 0.0,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Longitudinal velocity of each wheel axle in its own heading, V_wx,i [m/s] (eqs. 3-6).

    ``vx`` [m/s], ``yaw_rate`` [rad/s], ``delta`` road-wheel steer angle [rad] (front wheels only),
    ``vy`` [m/s] lateral velocity of the CG (see module doc for the eq. 3-4 correction). Scalars or
    arrays of shape ``[...]``; returns ``[..., 4]`` (FL, FR, RL, RR), written into ``out`` if given.

        V_wx,FL = (V_x - psi_dot t_f/2) cos(delta) + (V_y + psi_dot l_f) sin(delta)     (3)
        V_wx,FR = (V_x + psi_dot t_f/2) cos(delta) + (V_y + psi_dot l_f) sin(delta)     (4)
        V_wx,RL =  V_x - psi_dot t_r/2                                                  (5)
        V_wx,RR =  V_x + psi_dot t_r/2                                                  (6)
    """
    vx = np.asarray(vx, dtype=float)
    yaw_rate = np.asarray(yaw_rate, dtype=float)
    delta = np.asarray(delta, dtype=float)
    shape = np.broadcast_shapes(vx.shape, yaw_rate.shape, delta.shape, np.shape(vy))
    if out is None:
        out = np.empty(shape + (4,))
    c, s = np.cos(delta), np.sin(delta)
    lat = (vy + yaw_rate * lf) * s
    out[..., 0] = (vx - yaw_rate * (0.5 * tf)) * c + lat
    out[..., 1] = (vx + yaw_rate * (0.5 * tf)) * c + lat
    out[..., 2] = vx - yaw_rate * (0.5 * tr)
    out[..., 3] = vx + yaw_rate * (0.5 * tr)
    return out


def slip_ratio(
    r_omega: np.ndarray,
    v_wx: np.ndarray,
    v_min: float = SLIP_V_MIN_MPS,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Longitudinal slip ratio sigma = (r*omega - V_wx) / max(r*omega, V_wx) [-] (eq. 2).

    ``r_omega`` = r_eff * omega_i [m/s] and ``v_wx`` [m/s], broadcastable arrays. Negative when
    braking, -1 for a locked wheel. Where ``max(r*omega, V_wx) < v_min`` (standstill: 0/0) the slip
    is 0.
    """
    r_omega = np.asarray(r_omega, dtype=float)
    v_wx = np.asarray(v_wx, dtype=float)
    den = np.maximum(r_omega, v_wx)
    moving = den >= v_min
    res = np.divide(r_omega - v_wx, den, out=out, where=moving)
    if out is None:
        res = np.where(moving, res, 0.0)
    else:
        res[~moving] = 0.0
    return res


def vertical_loads(
    mass: float | np.ndarray,
    ax: float | np.ndarray,
    ay: float | np.ndarray,
    vehicle: VehicleParams,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Quasi-static vertical tire loads F_z,i [N] (eqs. 7-10, track widths corrected, see module
    doc).

    ``mass`` total vehicle mass m_v [kg], ``ax``/``ay`` [m/s^2] (signs in module doc). Geometry from
    ``vehicle``: l_f, l_r, h_c, t_f, t_r; l = l_f + l_r.

        F_z,FL = m [g l_r/(2l) - a_x h_c/(2l) - a_y h_c l_r/(t_f l)]     (7)
        F_z,FR = m [g l_r/(2l) - a_x h_c/(2l) + a_y h_c l_r/(t_f l)]     (8)
        F_z,RL = m [g l_f/(2l) + a_x h_c/(2l) - a_y h_c l_f/(t_r l)]     (9)
        F_z,RR = m [g l_f/(2l) + a_x h_c/(2l) + a_y h_c l_f/(t_r l)]     (10)
    """
    c = load_coefficients(vehicle)
    mass = np.asarray(mass, dtype=float)
    ax = np.asarray(ax, dtype=float)
    ay = np.asarray(ay, dtype=float)
    shape = np.broadcast_shapes(mass.shape, ax.shape, ay.shape)
    if out is None:
        out = np.empty(shape + (4,))
    long_f = c["static_f"] - ax * c["long"]
    long_r = c["static_r"] + ax * c["long"]
    out[..., 0] = mass * (long_f - ay * c["lat_f"])
    out[..., 1] = mass * (long_f + ay * c["lat_f"])
    out[..., 2] = mass * (long_r - ay * c["lat_r"])
    out[..., 3] = mass * (long_r + ay * c["lat_r"])
    return out


def load_coefficients(p: VehicleParams) -> dict[str, float]:
    """Eqs. 7-10 per unit mass: ``F_z = m (static -+ a_x long -+ a_y lat)``; static shares times g
    [m/s^2], transfer coefficients [-] (front/rear axle: ``_f``/``_r``)."""
    l = p.lf_m + p.lr_m
    return {
        "static_f": G * p.lr_m / (2.0 * l),
        "static_r": G * p.lf_m / (2.0 * l),
        "long": p.hc_m / (2.0 * l),
        "lat_f": p.hc_m * p.lr_m / (p.tf_m * l),
        "lat_r": p.hc_m * p.lf_m / (p.tr_m * l),
    }


class WheelKinematics:
    """Per-tick eqs. 2-10 for one vehicle, on Python floats, into preallocated lists.

    After :meth:`update`, ``v_wx`` (eqs. 3-6), ``slip`` (eq. 2) and ``low_speed`` (guard active)
    hold one value per wheel; :meth:`loads` fills ``fz`` (eqs. 7-10). Nothing is allocated per call.
    """

    __slots__ = (
        "r_eff",
        "inv_ratio",
        "half_tf",
        "half_tr",
        "lf",
        "v_min",
        "hc",
        "_c",
        "_cm",
        "_inv_t",
        "v_wx",
        "slip",
        "low_speed",
        "fz",
    )

    def __init__(self, vehicle: VehicleParams, v_min: float = SLIP_V_MIN_MPS) -> None:
        self.r_eff = vehicle.r_eff_m
        self.inv_ratio = 1.0 / vehicle.steering_ratio
        self.half_tf = 0.5 * vehicle.tf_m
        self.half_tr = 0.5 * vehicle.tr_m
        self.lf = vehicle.lf_m
        self.v_min = v_min
        c = load_coefficients(vehicle)
        self.hc = vehicle.hc_m
        self._c = (c["static_f"], c["static_r"])
        self._cm = (
            1.0 / (2.0 * vehicle.wheelbase_m),
            c["lat_f"] / vehicle.hc_m,
            c["lat_r"] / vehicle.hc_m,
        )
        self._inv_t = (1.0 / vehicle.tf_m, 1.0 / vehicle.tr_m)
        self.v_wx = [0.0, 0.0, 0.0, 0.0]
        self.slip = [0.0, 0.0, 0.0, 0.0]
        self.low_speed = [True, True, True, True]
        self.fz = [0.0, 0.0, 0.0, 0.0]

    def update(
        self,
        vx: float,
        yaw_rate: float,
        swa: float,
        omega: list[float],
        vy: float = 0.0,
        ax: float = 0.0,
        age: list[float] | None = None,
    ) -> None:
        """Eqs. 3-6 then eq. 2 for the four wheels (``omega`` [rad/s], FL, FR, RL, RR).

        ``age``: per wheel, how long ago its ``omega`` was sampled [s]; the wheel is then compared
        with the vehicle speed of that instant, ``vx - ax * age`` (``ax`` [m/s^2]). Without it a
        wheel speed held for 10 ms while the car brakes at 1 g reads up to 0.1 m/s too fast: 0.5 %
        of slip at 20 m/s, 2 % at 5 m/s, which in the tire's linear range is 20-70 % of the
        force."""
        delta = swa * self.inv_ratio
        c = math.cos(delta)
        lat = (vy + yaw_rate * self.lf) * math.sin(delta)
        dfr = yaw_rate * self.half_tf
        drr = yaw_rate * self.half_tr
        v = self.v_wx
        v[0] = (vx - dfr) * c + lat
        v[1] = (vx + dfr) * c + lat
        v[2] = vx - drr
        v[3] = vx + drr
        if age is not None:
            v[0] -= ax * age[0]
            v[1] -= ax * age[1]
            v[2] -= ax * age[2]
            v[3] -= ax * age[3]
        r = self.r_eff
        vmin = self.v_min
        slip = self.slip
        low = self.low_speed
        for i in range(4):
            rw = r * omega[i]
            vw = v[i]
            den = rw if rw > vw else vw
            if den >= vmin:
                slip[i] = (rw - vw) / den
                low[i] = False
            else:
                slip[i] = 0.0
                low[i] = True

    def loads_from_moments(
        self,
        mass: float,
        mx: float,
        my: float,
        share: list[float] | None = None,
    ) -> list[float]:
        """Eqs. 7-10 with the load-transfer moments ``mx`` = m h_c a_x and ``my`` = m h_c a_y [N m]
        given (:mod:`.load_transfer`: the moments the struts carry so far) into ``fz`` [N]; returns
        ``fz``.

        ``share``: measured static load share per corner (:attr:`.mass.MassEstimator.corner_share`)
        in place of the nominal ``l_r/(2l)``, ``l_f/(2l)``; it also splits the lateral transfer
        between the axles."""
        fz = self.fz
        lg = self._cm[0]
        if share is None:
            sf, sr = self._c[0], self._c[1]
            lat_f, lat_r = self._cm[1], self._cm[2]
            lf_ = mass * sf - mx * lg
            lr_ = mass * sr + mx * lg
            yf = my * lat_f
            yr = my * lat_r
            fz[0] = lf_ - yf
            fz[1] = lf_ + yf
            fz[2] = lr_ - yr
            fz[3] = lr_ + yr
            return fz
        mg = mass * G
        dx = mx * lg
        front = share[0] + share[1]
        yf = my * front * self._inv_t[0]
        yr = my * (1.0 - front) * self._inv_t[1]
        fz[0] = mg * share[0] - dx - yf
        fz[1] = mg * share[1] - dx + yf
        fz[2] = mg * share[2] + dx - yr
        fz[3] = mg * share[3] + dx + yr
        return fz

    def loads(self, mass: float, ax: float, ay: float) -> list[float]:
        """Eqs. 7-10 (quasi-static transfer, nominal shares) into ``fz`` [N]; returns ``fz``."""
        mh = mass * self.hc
        return self.loads_from_moments(mass, mh * ax, mh * ay)
