"""Performance indices of the evaluation (paper Sec. 8.2) and the braking-phase definition.

* :func:`correlation`: the paper's eq. 29, the Pearson correlation coefficient written with raw
  sums::

      C = (n Sxy - Sx Sy) / sqrt([n Sxx - Sx^2] [n Syy - Sy^2])

  ``x`` = true value (simulator), ``y`` = estimate. Computed in float64 on mean-centred data
  (algebraically identical to eq. 29; the raw-sum form loses digits for forces of ~1e3 N over ~1e4
  samples).
* :func:`nrmse`: root-mean-square error normalised by the range of the true signal,
  ``sqrt(mean((y - x)^2)) / (max(x) - min(x))``.
* :func:`braking_phase`: the samples the brake-force indices are computed over: brake applied (the
  driver's *commanded*, noise-free master-cylinder pressure above 1 bar, the brake-switch threshold
  of the sample mapping; :func:`commanded_pressure` rebuilds it from the scenario) while the car is
  moving (true speed above 1 km/h, eq. 15's lower speed bound). Standstill with the pedal held is
  excluded (both forces are 0 there and would inflate the correlation). Every sample in the phase
  counts with whatever the estimator output, whatever its state (waiting for the trigger at
  trigger_ratio V0, prior friction, ...).
* :func:`convergence_time`: first time after which an estimate stays within a relative band of the
  truth.
"""

from __future__ import annotations

import math

import numpy as np

from brakesense.units import BAR, KPH

BRAKE_ON_PA = 1.0 * BAR
MOVING_MPS = 1.0 * KPH


def correlation_eq29(x, y) -> float:
    """Eq. 29 literally, with raw sums (kept for the tests; prefer :func:`correlation`)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    n = x.size
    num = n * np.sum(x * y) - np.sum(x) * np.sum(y)
    den = math.sqrt(
        max((n * np.sum(x * x) - np.sum(x) ** 2) * (n * np.sum(y * y) - np.sum(y) ** 2), 0.0)
    )
    return float(num / den) if den > 0 else math.nan


def correlation(x, y) -> float:
    """Eq. 29 correlation coefficient of truth ``x`` and estimate ``y`` (1-D, same length); NaN if
    either is constant or any value is not finite."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f"correlation: shapes differ {x.shape} vs {y.shape}")
    if x.size < 2 or not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        return math.nan
    dx = x - x.mean()
    dy = y - y.mean()
    den = math.sqrt(float(np.dot(dx, dx)) * float(np.dot(dy, dy)))
    return float(np.dot(dx, dy) / den) if den > 0 else math.nan


def nrmse(x, y) -> float:
    """RMSE of estimate ``y`` against truth ``x``, divided by the range of ``x``; NaN for a constant
    truth."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.size == 0:
        return math.nan
    rng = float(x.max() - x.min())
    if not rng > 0:
        return math.nan
    return float(math.sqrt(float(np.mean((y - x) ** 2))) / rng)


def mae(x, y) -> float:
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    return float(np.mean(np.abs(y - x))) if x.size else math.nan


def braking_phase(p_master_Pa, vx_true_mps) -> np.ndarray:
    """Boolean mask of the braking phase (module doc)."""
    return (np.asarray(p_master_Pa) > BRAKE_ON_PA) & (np.asarray(vx_true_mps) > MOVING_MPS)


def commanded_pressure(spec, t_s) -> np.ndarray:
    """The driver's master-cylinder pressure command [Pa] of a
    :class:`~brakesense.sim.scenario.RunSpec` at times ``t_s`` (the simulator's ``p_cmd``: each
    brake segment ramps linearly from 0 over ``ramp_s``)."""
    t = np.asarray(t_s, dtype=float)
    p = np.zeros_like(t)
    segs = list(spec.driver)
    for j, seg in enumerate(segs):
        if seg.action != "brake":
            continue
        t_end = segs[j + 1].t_s if j + 1 < len(segs) else np.inf
        inside = (t >= seg.t_s - 1e-9) & (t < t_end - 1e-9)
        frac = np.clip((t - seg.t_s) / seg.ramp_s, 0.0, 1.0) if seg.ramp_s > 0 else np.ones_like(t)
        p = np.where(inside, seg.pressure_Pa * frac, p)
    return p


def convergence_time(
    t_s, estimate, truth: float, rel_tol: float = 0.01, t0: float | None = None
) -> float:
    """Seconds from ``t0`` (default ``t_s[0]``) until ``estimate`` enters the band ``|e - truth| <=
    rel_tol * truth`` for good (stays inside to the end of the series). 0 if it is inside
    throughout, NaN if it ends outside."""
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(estimate, dtype=float)
    t0 = float(t[0]) if t0 is None else float(t0)
    sel = t >= t0
    t, e = t[sel], e[sel]
    inside = np.abs(e - truth) <= rel_tol * abs(truth)
    if inside.size == 0 or not inside[-1]:
        return math.nan
    outside = np.flatnonzero(~inside)
    if outside.size == 0:
        return 0.0
    return float(t[outside[-1] + 1] - t0)
