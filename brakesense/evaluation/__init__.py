"""Evaluation of the integrated estimator against simulator truth (paper Sec. 8.2, Tables 2-3).

No torch here: evaluation runs the shipped ONNX model through the estimator, like the service does.
"""

from brakesense.evaluation.metrics import braking_phase, convergence_time, correlation, mae, nrmse
from brakesense.evaluation.sources import samples_from_sim, sensors_to_samples

__all__ = [
    "braking_phase",
    "convergence_time",
    "correlation",
    "mae",
    "nrmse",
    "samples_from_sim",
    "sensors_to_samples",
]
