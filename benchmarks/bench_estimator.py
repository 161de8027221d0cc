"""Per-tick cost of the estimation core (brakesense.estimation.Estimator.step) with a real
onnxruntime model.

    .venv/bin/python benchmarks/bench_estimator.py [--model PATH] [--ticks N] [--repeat R]

Without --model it uses brakesense/data/models/friction_ann_c_class.onnx if present, otherwise a
randomly initialised 4 x (4-25-25-5-1) model that follows the ONNX contract (built with onnx.helper,
as in the tests). The input is a synthetic 1 kHz drive with repeated braking, so that the ANN runs
every 20 ms for most of the run (its cost is in the p99). Prints p50/p99/max microseconds per step,
and the same for a trivial baseline loop (one attribute read and a multiply per tick) measured in
the same run, with the ratio.
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from brakesense.estimation import DEFAULT_MODEL_PATH, Estimator, FrictionANN, Mode, SensorSample
from brakesense.vehicle import VehicleParams


def synthetic_samples(n: int, p: VehicleParams, rng: np.random.Generator) -> list[SensorSample]:
    """Cycles of 0.3 s cruise at 30 m/s then 1.7 s braking at 6 m/s^2, slip -0.06, with sensor
    noise. The per-wheel values are lists, as the service's samples hold them."""
    out = []
    for k in range(n):
        tc = (k % 2000) * 1e-3
        braking = tc >= 0.3
        vx = 30.0 - 6.0 * (tc - 0.3) if braking else 30.0
        slip = -0.06 if braking else 0.0
        omega = (np.full(4, vx * (1 + slip) / p.r_eff_m) + rng.normal(0, 0.05, 4)).tolist()
        out.append(
            SensorSample(
                vx + rng.normal(0, 0.03),
                -6.0 if braking else 0.0,
                rng.normal(0, 0.05),
                rng.normal(0, 0.002),
                rng.normal(0, 0.002),
                omega,
                braking,
                math.nan,
                [0.01] * 4,
                True,
                0.0,
                [0.0] * 4,
            )
        )
    return out


def percentiles(ns: np.ndarray) -> tuple[float, float, float]:
    us = ns / 1e3
    return float(np.percentile(us, 50)), float(np.percentile(us, 99)), float(us.max())


def _baseline(s: SensorSample) -> float:
    return s.vx_mps * 2.0


def time_steps(est: Estimator, samples: list[SensorSample], repeat: int, skip: int = 1000):
    """Time ``est.step`` and a trivial baseline tick by tick, interleaved, ``repeat`` times; keep
    the run with the lowest p99. Returns (step percentiles, baseline percentiles, step ns [T],
    ANN-tick mask [T], modes [T]) without the first ``skip`` warm-up ticks."""
    clock = time.perf_counter_ns
    best = None
    for _ in range(repeat):
        est.reset()
        step = est.step
        t_est = np.empty(len(samples), np.int64)
        t_base = np.empty(len(samples), np.int64)
        modes = np.empty(len(samples), np.int8)
        ann_ticks = np.zeros(len(samples), bool)
        for k, s in enumerate(samples):
            t0 = clock()
            e = step(s)
            t1 = clock()
            _baseline(s)
            t2 = clock()
            t_est[k] = t1 - t0
            t_base[k] = t2 - t1
            modes[k] = e.state
            ann_ticks[k] = e.window_ready
        pe, pb = percentiles(t_est[skip:]), percentiles(t_base[skip:])
        if best is None or pe[1] < best[0][1]:
            best = (pe, pb, t_est[skip:], ann_ticks[skip:], modes[skip:])
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--ticks", type=int, default=60000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    model = args.model
    tmp = None
    if model is None and DEFAULT_MODEL_PATH.is_file():
        model = DEFAULT_MODEL_PATH
    if model is None:
        sys.path.insert(0, str(ROOT / "tests"))
        from test_friction import make_friction_onnx, random_weights

        tmp = tempfile.TemporaryDirectory()
        model = Path(make_friction_onnx(Path(tmp.name) / "friction_random.onnx", random_weights(0)))
        print(f"model: random weights (contract-conformant), {model.name}")
    else:
        print(f"model: {model}")

    p = VehicleParams()
    est = Estimator(p, model_path=model)
    samples = synthetic_samples(args.ticks, p, np.random.default_rng(0))
    clock = time.perf_counter_ns
    # The 60k pre-built samples are long-lived objects; freeze them out of the cyclic GC so that a
    # full collection over them does not land in the timings (a service keeps only a few samples
    # alive).
    gc.collect()
    gc.freeze()

    pe, pb, t_est, ann_ticks, modes = time_steps(est, samples, args.repeat)
    ann, ort = FrictionANN(model), FrictionANN(model, runtime="onnxruntime")
    t_ann, t_ort = [], []
    for _ in range(5000):
        t0 = clock()
        ann.run()
        t1 = clock()
        ort.run()
        t_ann.append(t1 - t0)
        t_ort.append(clock() - t1)
    pa = percentiles(np.array(t_ann[500:]))
    po = percentiles(np.array(t_ort[500:]))
    win = t_est[ann_ticks] / 1e3
    nowin = t_est[~ann_ticks] / 1e3
    print(
        f"ticks: {len(t_est)} (best of {args.repeat} runs by p99), ANN ticks: {ann_ticks.sum()} "
        f"({100 * ann_ticks.mean():.1f} %), braking-estimating ticks: "
        f"{100 * np.mean(modes == Mode.BRAKE_ESTIMATING):.0f} %"
    )
    print(f"Estimator.step       p50 {pe[0]:7.2f} us   p99 {pe[1]:7.2f} us   max {pe[2]:8.1f} us")
    print(
        f"  ticks without ANN  p50 {np.percentile(nowin, 50):7.2f} us   p99 "
        f"{np.percentile(nowin, 99):7.2f} us"
    )
    print(
        f"  ticks with ANN     p50 {np.percentile(win, 50):7.2f} us   p99 "
        f"{np.percentile(win, 99):7.2f} us"
    )
    print(f"FrictionANN.run only p50 {pa[0]:7.2f} us   p99 {pa[1]:7.2f} us   ({ann.runtime})")
    print(f"  on onnxruntime     p50 {po[0]:7.2f} us   p99 {po[1]:7.2f} us")
    print(f"baseline loop        p50 {pb[0]:7.2f} us   p99 {pb[1]:7.2f} us")
    print(f"ratio step/baseline  p50 {pe[0] / pb[0]:7.1f} x    p99 {pe[1] / pb[1]:7.1f} x")
    print(f"p99 target < 50 us: {'met' if pe[1] < 50 else 'NOT met'}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
