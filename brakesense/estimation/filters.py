"""First-order filter gains: the one helper every estimator's low-pass takes its gain from.

``x += a (u - x)`` run every ``step_s`` with time constant ``tau_s``. Two discretizations are in
use, each kept where it was tuned (changing one moves that estimator's figures): forward Euler
(:func:`ema_gain`) for the estimators' signal filters, and the exact step response for Algorithm 1's
mass filter, whose ``m_k = alpha m_{k-1} + (1 - alpha) m_raw`` takes the paper's alpha from a time
constant (:func:`exp_decay`).
"""

from __future__ import annotations

import math


def ema_gain(step_s: float, tau_s: float) -> float:
    """Forward-Euler gain ``step_s / tau_s``, at most 1; 1.0, i.e. no filter, for ``tau_s <= 0`` (or
    NaN)."""
    return 1.0 if not tau_s > 0 else min(1.0, step_s / tau_s)


def exp_decay(step_s: float, tau_s: float) -> float:
    """The exact discretization's ``alpha = exp(-step_s / tau_s)`` (gain ``1 - alpha``)."""
    return math.exp(-step_s / tau_s)
