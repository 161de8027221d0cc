"""Per-wheel brake force by the similarity method (paper Sec. 6, eq. 26, Algorithm 3 lines 6-10).

    p_i   = |sigma_i| * mu0 / mu_i,   clamped to [0, 1.02]                 (Alg. 3 lines 6-8)
    F_x,i = -sign(-sigma_i) (mu_i / mu0) FX0(F_z,i, p_i)   ( = -(mu_i/mu0) FX0 while braking)   (eq.
    26)

``FX0`` is the reference map at mu0 = 1 (:mod:`brakesense.estimation.tire_map`, eqs. 27-28),
``sigma_i`` the slip ratio of eq. 2 (negative when braking), ``mu_i`` the wheel's road friction,
``F_z,i`` its load [N].

Notes on the equations as printed:

* Eq. 26 prints ``FX0(F_z, (mu/mu0) sigma)``; Algorithm 3 line 6 uses ``sigma mu0 / mu``. The
  similarity method (Pacejka; the paper's ref. [27]) scales the force axis by mu/mu0 and the slip
  axis by the same factor so that the initial slip stiffness is preserved: ``F(sigma) = (mu/mu0)
  FX0(sigma mu0/mu)`` has slope ``dF/dsigma(0) = dFX0/dsigma(0)`` for every mu. With ``(mu/mu0)
  sigma`` the slope would scale with ``(mu/mu0)^2``. Implemented: ``sigma mu0 / mu``. For a
  Magic-Formula tire whose friction is scaled through ``LMUX`` (as :mod:`brakesense.tire` does) this
  is exact, not an approximation.
* Sign: forces are in the vehicle x direction, negative for braking, like ``Pac2002Tire.fx0`` for
  negative slip. The paper's ``-`` applies to braking slip; for a positive slip sample (wheel
  momentarily faster than the ground, e.g. noise near zero slip or an ABS release) the force is
  returned positive instead of forcing it negative, so that sensor noise does not bias the estimate.
  The map is the braking half of the curve; the PAC2002 drive/brake asymmetry (PEX4) is negligible.
* ``mu_i`` below ``mu_min`` (1e-3) is replaced by ``mu_min``; the force then tends to 0
  continuously.

Sensitivities (for the force balance, :mod:`.force_balance`; not in the paper). With ``FX0'`` the
map's slope in slip at ``p``::

    dF/d(ln mu) = (mu/mu0) (FX0(p) - p FX0'(p))   how much a relative friction error moves it
    dF/d sigma  = FX0'(p)                         how much a slip error moves it

In the linear range (``FX0 ~ C p``) the first is ~0: the similarity method keeps the slip stiffness,
so the force there does not depend on mu. At the peak (``FX0' = 0``) it is the force itself. A
clamped ``p`` has no slip sensitivity.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from brakesense.estimation.tire_map import TireMap

P_MAX: Final = 1.02  # Algorithm 3 line 7
MU_MIN: Final = 1e-3


def brake_forces(
    fz: np.ndarray,
    slip: np.ndarray,
    mu: np.ndarray,
    tire_map: TireMap,
    mu0: float = 1.0,
    p_max: float = P_MAX,
    mu_min: float = MU_MIN,
) -> np.ndarray:
    """Vectorised eq. 26: F_x [N] (negative braking) for broadcastable ``fz`` [N], ``slip`` [-],
    ``mu`` [-]."""
    slip = np.asarray(slip, dtype=float)
    mu = np.maximum(np.asarray(mu, dtype=float), mu_min)
    p = np.clip(np.abs(slip) * mu0 / mu, 0.0, p_max)
    return np.sign(slip) * (mu / mu0) * tire_map(fz, p)


class BrakeForceModel:
    """Per-tick eq. 26 on Python floats; :meth:`update` fills ``fx`` and ``clamped`` for four
    wheels."""

    __slots__ = (
        "tire_map",
        "mu0",
        "inv_mu0",
        "p_max",
        "mu_min",
        "fx",
        "clamped",
        "dmu",
        "dslip",
    )

    def __init__(
        self, tire_map: TireMap, mu0: float = 1.0, p_max: float = P_MAX, mu_min: float = MU_MIN
    ) -> None:
        if not (mu0 > 0 and p_max > 0 and mu_min > 0):
            raise ValueError(f"mu0, p_max and mu_min must be > 0, got {mu0}, {p_max}, {mu_min}")
        self.tire_map = tire_map
        self.mu0 = float(mu0)
        self.inv_mu0 = 1.0 / self.mu0
        self.p_max = float(p_max)
        self.mu_min = float(mu_min)
        self.fx = [0.0, 0.0, 0.0, 0.0]
        # p reached p_max (wheel near lock / mu too low)
        self.clamped = [
            False,
            False,
            False,
            False,
        ]
        self.dmu = [0.0, 0.0, 0.0, 0.0]  # |dF/d(ln mu)| [N] (module doc), from the last update()
        self.dslip = [0.0, 0.0, 0.0, 0.0]  # |dF/d sigma| [N]

    def force(self, fz: float, slip: float, mu: float) -> tuple[float, bool]:
        """(F_x [N], clamped) for one wheel."""
        if not mu > self.mu_min:
            mu = self.mu_min
        a = -slip if slip < 0.0 else slip
        p = a * self.mu0 / mu
        clamped = not p < self.p_max  # also a NaN slip, as in update()
        if clamped:
            p = self.p_max
        f = mu * self.inv_mu0 * self.tire_map.eval_scalar(fz, p)
        return (-f if slip < 0.0 else (f if slip > 0.0 else 0.0)), clamped

    def update(self, fz: list[float], slip: list[float], mu: list[float]) -> list[float]:
        """Four wheels into ``fx`` (and ``clamped``, ``dmu``, ``dslip``); returns ``fx``."""
        fx = self.fx
        cl = self.clamped
        dmu = self.dmu
        dsl = self.dslip
        tmap = self.tire_map  # a native call: never through a bound method on the 1 ms path
        mu0, inv_mu0, p_max, mu_min = self.mu0, self.inv_mu0, self.p_max, self.mu_min
        # force()'s arithmetic inlined (this runs every tick), plus the sensitivities
        for i in range(4):
            m = mu[i]
            if not m > mu_min:
                m = mu_min
            s = slip[i]
            p = (-s if s < 0.0 else s) * mu0 / m
            # also a NaN slip: clamped, the force then comes out 0 (sign test below)
            c = not p < p_max
            if c:
                p = p_max
            cl[i] = c
            v, d = tmap.eval_with_slope(fz[i], p)
            if c:
                d = 0.0  # the clamp holds p: a slip error does not move the force
            g = m * inv_mu0
            f = g * v
            fx[i] = -f if s < 0.0 else (f if s > 0.0 else 0.0)
            dm = g * (v - p * d)
            dmu[i] = dm if dm > 0.0 else -dm
            dsl[i] = d if d > 0.0 else -d
        return fx
