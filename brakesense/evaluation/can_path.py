"""The evaluation's CAN path: a simulated run as a car puts it on the bus, through the service's own
core.

:func:`estimates_via_can` encodes a run's sensor signals into the input frames of a service
configuration (default: the shipped ``c_class_can`` on ``dbc/brakesense.dbc``; every message at its
DBC cycle time, see
:mod:`brakesense.sim.traffic`), feeds them to a :class:`~brakesense.service.core.ServiceCore` (what
``serve`` and ``replay`` run) driving the evaluation's estimator, and collects, on every 1 ms tick
of data time, what the estimator was given and what it output. The arrays are those of
:func:`~brakesense.estimation.run_offline` on the run's time grid, so the same metrics apply to both
paths.

What the bus changes against the simulator's 1 kHz signals: each value arrives once per cycle (10
ms, the suspension 20 ms), quantised by the DBC, and is held until the next frame. The service
passes each held value's age on (``SensorSample.omega_age_s`` / ``vx_age_s``) and the estimator
compares a wheel speed with the vehicle speed of that wheel speed's own instant. What no estimator
can take back is the hold itself: a tire force that moves within one cycle (a wheel whose pressure
the ABS modulates) is seen only at the frame instants. :attr:`CanRun.held_fx` is the true force
sampled at the instants the wheel speeds held on each tick were taken: its correlation with the
truth is what an estimator that knew the force at every frame's instant and held it until the next
frame would score, a ceiling for one that, like brakesense's, does not predict between frames.

The service runs a fixed tick (``[service] tick_ms``, 1 ms): a run simulated at another time step
cannot go this way (:func:`can_path_applies`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from brakesense.estimation import Estimate, Estimator
from brakesense.estimation.pipeline import ESTIMATE_FIELDS
from brakesense.service.config import load_config
from brakesense.service.core import ServiceCore
from brakesense.sim.traffic import TX_DELAY_US, sensor_frames


@dataclass
class CanRun:
    """One run through the CAN path."""

    # run_offline's arrays; the ticks before the first frame hold Estimate()'s defaults
    est: dict[str, np.ndarray]
    held_fx: np.ndarray  # [T, 4] true force at the instant of the wheel speed held on each tick [N]
    held_index: np.ndarray  # [T, 4] the run's sample index of that instant (-1: no wheel speed yet)
    frames_in: int
    frames_out: int


def can_path_applies(result, config=None) -> bool:
    """Whether ``result``'s time step is the service's tick (the CAN path's estimator runs on that
    tick)."""
    cfg = config if config is not None else load_config()
    return abs(float(result.spec.dt_s) - cfg.tick_ms * 1e-3) < 1e-12


def estimates_via_can(
    result, estimator: Estimator, config=None, cycles_ms: dict[str, float] | None = None
) -> CanRun:
    """Run ``result`` (a :class:`~brakesense.sim.engine.RunResult`) through the CAN path with
    ``estimator`` (reset first); ``config``: a :class:`~brakesense.service.config.ServiceConfig`
    (default: the shipped one); ``cycles_ms``: message name -> cycle time [ms] instead of the DBC's
    (a car that sends faster or slower)."""
    cfg = config if config is not None else load_config()
    cfg = replace(cfg, record=replace(cfg.record, dir=None))  # nothing is written
    t = np.asarray(result.t_s, dtype=float)
    n = len(t)
    dt_us = float(result.spec.dt_s) * 1e6
    est = _empty_estimates(n)
    scalars = [(name, est[name]) for name in ESTIMATE_FIELDS if est[name].ndim == 1]
    wheels = [(name, est[name]) for name in ESTIMATE_FIELDS if est[name].ndim == 2]
    # sim sample index of the wheel speed held on each tick
    src = np.full((n, 4), -1, dtype=np.int64)

    def sink(t_us: int, s, e) -> None:
        k = int(round(t_us / dt_us))
        if not 0 <= k < n:
            return
        for name, arr in scalars:
            arr[k] = getattr(e, name)
        for name, arr in wheels:
            arr[k] = getattr(e, name)
        for i in range(4):
            if s.omega_radps[i] == s.omega_radps[i]:  # held and fresh (not NaN)
                src[k, i] = round((t_us - s.omega_age_s[i] * 1e6 - TX_DELAY_US) / dt_us)

    estimator.reset()
    core = ServiceCore(cfg, estimator=estimator, tick_sink=sink)
    frames = sensor_frames(result, cfg, cycles_ms=cycles_ms)
    out: list = []
    for f in frames:
        core.process(f, out)
    # the ticks after the last frame, to the run's end
    core.advance(int(round(float(t[-1]) * 1e6)), out)
    fx_true = np.asarray(result.truth["fx_N"], dtype=float)
    idx = np.clip(src, 0, n - 1)
    held = np.take_along_axis(fx_true, idx, axis=0)
    held[src < 0] = 0.0  # no wheel speed yet: nothing to estimate from
    return CanRun(est=est, held_fx=held, held_index=src, frames_in=len(frames), frames_out=len(out))


def _empty_estimates(n: int) -> dict[str, np.ndarray]:
    proto = Estimate()
    out: dict[str, np.ndarray] = {}
    for name in ESTIMATE_FIELDS:
        v = getattr(proto, name)
        if isinstance(v, np.ndarray):
            out[name] = np.tile(v, (n, 1))
        elif name == "state":
            out[name] = np.full(n, int(v), dtype=np.int8)
        else:
            out[name] = np.full(n, v, dtype=bool if isinstance(v, bool) else float)
    return out
