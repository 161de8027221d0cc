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
  of the sample mapping: the truth's ``p_cmd_Pa``; :func:`run_braking_phase`) while the car is
  moving (true speed above 1 km/h, eq. 15's lower speed bound). Standstill with the pedal held is
  excluded (both forces are 0 there and would inflate the correlation). Every sample in the phase
  counts with whatever the estimator output, whatever its state (waiting for the trigger at
  trigger_ratio V0, prior friction, ...): an invalid (NaN) force counts as 0.
* :func:`force_score`, :func:`friction_score`: the one scorer of every report (``evaluate`` on the
  1 kHz signals and through the CAN frames, ``demo``, ``replay`` of a file with ground truth):
  brake-force correlation and NRMSE over the braking phase, the friction MAE where the estimate is
  valid within it, and the share of the phase it is valid. :func:`score_frames` applies them to
  decoded estimate frames.
* :func:`convergence_time`: first time after which an estimate stays within a relative band of the
  truth.
"""

from __future__ import annotations

import math

import numpy as np

from brakesense.units import BAR, KPH, WHEELS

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


def run_braking_phase(truth: dict, sensors: dict) -> np.ndarray:
    """The braking phase of a run (module doc) from its truth's commanded pressure; a recording made
    before the truth carried ``p_cmd_Pa`` falls back to its master-pressure channel (the same
    signal, with the sensor's noise where the run had noise)."""
    p = truth.get("p_cmd_Pa")
    if p is None:
        p = sensors["p_master_Pa"]
    return braking_phase(p, truth["vx_mps"])


def force_score(fx_true, fx_est, phase) -> tuple[float, float]:
    """(correlation, NRMSE) of one wheel's brake force over the braking phase (module doc; an
    invalid, NaN, output counts as 0); NaN without a braking sample."""
    ph = np.asarray(phase, dtype=bool)
    if not ph.any():
        return math.nan, math.nan
    x = np.asarray(fx_true, dtype=float)[ph]
    y = np.nan_to_num(np.asarray(fx_est, dtype=float)[ph])
    return correlation(x, y), nrmse(x, y)


def friction_score(mu_true, mu_est, mu_valid, phase) -> tuple[float, float]:
    """(MAE where the estimate is valid within the braking phase, the share of the phase it is
    valid) of one wheel's friction; NaN where there is nothing to score."""
    ph = np.asarray(phase, dtype=bool)
    mu_est = np.asarray(mu_est, dtype=float)
    valid = ph & np.asarray(mu_valid, dtype=bool) & np.isfinite(mu_est)
    err = mae(np.asarray(mu_true, dtype=float)[valid], mu_est[valid]) if valid.any() else math.nan
    return err, float(valid.sum() / ph.sum()) if ph.any() else math.nan


def frame_series(decoded, name: str, keys) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(data time [us], signal -> values) of the decoded frames of message ``name``; a signal a
    frame lacks is NaN."""
    rows = [d for d in decoded if d.name == name]
    t = np.array([d.t_us for d in rows], dtype=np.int64)
    return t, {k: np.array([d.values.get(k, math.nan) for d in rows], dtype=float) for k in keys}


def score_frames(decoded, run) -> dict:
    """The figures of estimates decoded from the bus
    (:class:`~brakesense.service.outputs.DecodedOutput` frames) against a run's truth (``t_s``,
    ``truth``, ``sensors``: a simulated run or the truth a ``simulate`` MCAP carries), the truth
    sampled at the frames' data times; what ``demo`` and ``replay`` report."""
    dt = float(run.t_s[1] - run.t_s[0])
    t_lo, t_hi = float(run.t_s[0]) - 0.5 * dt, float(run.t_s[-1]) + 0.5 * dt
    phase = run_braking_phase(run.truth, run.sensors)

    def series(name, keys):
        """The frames of ``name`` within the truth's span (a truncated truth scores what it
        covers) and the truth's sample at each."""
        t, v = frame_series(decoded, name, keys)
        keep = (t * 1e-6 >= t_lo) & (t * 1e-6 <= t_hi)
        k = np.clip(np.round(t[keep] * 1e-6 / dt).astype(int), 0, run.n - 1)
        return t[keep], k, {key: a[keep] for key, a in v.items()}

    out: dict = _coverage(decoded, t_lo, t_hi)
    out.update(_mass_of_frames(series("BS_Mass", ["Mass", "MassValid", "Mode"]), run))
    t, k, fx = series("BS_BrakeForce", [f"Fx_{w}" for w in WHEELS])
    names = [f"Mu_{w}" for w in WHEELS] + [f"MuValid_{w}" for w in WHEELS]
    t_mu, k_mu, mu = series("BS_Mu", names)
    wheels: dict = {}
    if len(t):
        out["brake_samples"] = int(phase[k].sum())
        for i, w in enumerate(WHEELS):
            corr, err = force_score(run.truth["fx_N"][k, i], fx[f"Fx_{w}"], phase[k])
            if math.isfinite(corr):
                wheels[w] = {"fx_corr": round(corr, 4), "fx_nrmse": round(err, 4)}
    for i, w in enumerate(WHEELS):
        valid = mu[f"MuValid_{w}"] > 0.5
        err, _ = friction_score(run.truth["mu"][k_mu, i], mu[f"Mu_{w}"], valid, phase[k_mu])
        if math.isfinite(err):
            wheels.setdefault(w, {})["mu_mae"] = round(err, 4)
    if len(t) or wheels:
        out["wheels"] = wheels
    return out


def _coverage(decoded, t_lo: float, t_hi: float) -> dict:
    t_all = np.array([d.t_us for d in decoded], dtype=np.int64) * 1e-6
    if not len(t_all):
        return {}
    span = float(t_all.max() - t_all.min())
    covered = max(float(min(t_all.max(), t_hi) - max(t_all.min(), t_lo)), 0.0)
    return {
        "estimates_s": round(span, 3),
        "truth_s": round(covered, 3),
        "truth_coverage": round(covered / span, 4) if span > 0 else 1.0,
    }


def _mass_of_frames(mass_series, run) -> dict:
    t, _k, v = mass_series
    if not len(t):
        return {}
    m_true = float(run.truth["mass_kg"][0])
    valid = v["MassValid"] > 0.5
    out: dict = {"mass_true_kg": m_true}
    if valid.any():
        out["mass_valid_after_s"] = round(float(t[int(np.argmax(valid))]) * 1e-6, 3)
        out["mass_kg"] = float(v["Mass"][valid][-1])
        out["mass_error_pct"] = round(100.0 * (out["mass_kg"] - m_true) / m_true, 3)
    modes = v["Mode"][np.isfinite(v["Mode"])]
    out["modes"] = {int(m): int(c) for m, c in zip(*np.unique(modes, return_counts=True))}
    return out
