"""Small filter helpers shared by the estimators."""

from __future__ import annotations


def ema_gain(step_s: float, tau_s: float) -> float:
    """Gain ``a`` of the first-order low-pass ``x += a (u - x)`` run every ``step_s`` with time constant
    ``tau_s`` (forward Euler, at most 1); 1.0, i.e. no filter, for ``tau_s <= 0`` (or NaN)."""
    return 1.0 if not tau_s > 0 else min(1.0, step_s / tau_s)
