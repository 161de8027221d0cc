"""brakesense benchmark suite: every figure next to a baseline measured in the same run, written to
RESULTS.md.

    .venv/bin/python benchmarks/run.py [--quick]
        [--only decode,estimator,replay,recording,live,startup,fleet]

Figures (issue 7): decode (service codec vs cantools), estimation step (p50/p99 per tick, allocation
per tick), replay (data seconds per wall second, candump and MCAP, of a log at the DBC cycle times
and of a full-traffic log, each vs python-can LogReader + cantools on the same file), recording
(MCAP throughput), live loop on a python-can virtual bus (tick lateness, frames lost, CPU, RSS;
with/without a competing CPU load and SCHED_FIFO), start-up (``brakesense serve`` to READY), fleet
(the same logs on 1 and 2 Ray workers). Not part of the test suite. The machines are noisy and
shared: only the ratios against the same-run baselines are meaningful.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import io
import json
import math
import os
import platform
import pstats
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

SCENARIO = "fig13_mu_transition_1800kg"
LINES: list[str] = []  # markdown of RESULTS.md
MISSED: list[str] = []


def out(line: str = "") -> None:
    print(line, flush=True)
    LINES.append(line)


def profile_text(fn, top: int = 14) -> str:
    pr = cProfile.Profile()
    pr.enable()
    fn()
    pr.disable()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).strip_dirs().sort_stats("tottime").print_stats(top)
    text = s.getvalue()
    i = text.find("ncalls")
    return text[i:].rstrip() if i >= 0 else text.rstrip()


def missed(title: str, why: str, prof: str | None) -> None:
    MISSED.append(
        f"### {title}\n\n{why}\n"
        + (f"\ncProfile, top entries by own time:\n\n```\n{prof}\n```\n" if prof else "")
    )


def machine() -> dict:
    model = "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "nproc": os.cpu_count(),
        "cpu": model,
        "python": platform.python_version(),
        "load": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "kernel": platform.release(),
    }


# --- data
# -----------------------------------------------------------------------------------------------
class Data:
    def __init__(self) -> None:
        from brakesense.service.codec import load_dbc
        from brakesense.service.config import load_config
        from brakesense.sim.engine import simulate
        from brakesense.sim.scenario import load_scenario

        t0 = time.perf_counter()
        self.cfg = load_config()
        self.db = load_dbc(self.cfg.dbc_path)
        self.results = simulate(load_scenario(SCENARIO))
        self.result = self.results[0]
        self.run_s = float(self.result.t_s[-1])
        print(
            f"(simulated {SCENARIO}: {len(self.results)} run(s), {self.run_s:.1f} s, "
            f"{time.perf_counter() - t0:.1f} s wall)",
            flush=True,
        )
        self._frames = {}

    def frames(self, copies: int = 1, cycles_ms: dict | None = None, keep: bool = True):
        """Sensor frames of ``copies`` time-shifted copies of the run, back to back (no gap:
        continuous data). ``keep=False``: not cached (replay's long logs, which would otherwise stay
        in the live loop's RSS)."""
        from brakesense.sim.traffic import sensor_frames

        key = (copies, tuple(sorted((cycles_ms or {}).items())))
        if key in self._frames:
            return self._frames[key]
        fr = []
        for k in range(copies):
            fr += sensor_frames(
                self.result, self.cfg, cycles_ms=cycles_ms, t0_s=k * (self.run_s + 0.001)
            )
        if keep:
            self._frames[key] = fr
        return fr

    def input_messages(self) -> list[str]:
        return sorted({spec.message for spec in self.cfg.inputs.values()})


# --- 1. decode
# ------------------------------------------------------------------------------------------
def bench_decode(d: Data, quick: bool) -> None:
    from brakesense.service.codec import FrameDecoder

    frames = d.frames(1)
    data = [(f.can_id, f.data) for f in frames]
    reps = 2 if quick else 5
    dec = FrameDecoder(d.db)  # every message of the DBC, every signal: the same work cantools does
    db = d.db
    # equality check on every frame
    bad = 0
    for cid, payload in data:
        r = dec.decode(cid, payload)
        ref = db.decode_message(cid, payload, decode_choices=False)
        if r is None or dict(zip(r[0].signal_names, r[1])) != ref:
            bad += 1

    def svc():
        decode = dec.decode
        for cid, payload in data:
            decode(cid, payload)

    def ref():
        decode = db.decode_message
        for cid, payload in data:
            decode(cid, payload)

    def best(fn):
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return len(data) / min(ts)

    ref()
    svc()
    fs, fr = best(svc), best(ref)
    ratio = fs / fr
    out("## 1. Decode")
    out()
    out(
        f"{len(data)} sensor frames of one simulated {SCENARIO} run ({d.run_s:.0f} s, 6 messages "
        f"at their DBC cycle times), all signals of each message, best of {reps}."
    )
    out()
    out("| decoder | frames/s |")
    out("|---|---:|")
    out(f"| service codec `FrameDecoder.decode` | {fs:,.0f} |")
    out(f"| baseline: cantools `Database.decode_message` | {fr:,.0f} |")
    out(f"| **ratio** | **{ratio:.1f}x** (target >= 3x: {'met' if ratio >= 3 else 'NOT met'}) |")
    out()
    out(
        f"Values equal to cantools (`decode_choices=False`) on {len(data) - bad}/{len(data)} "
        "frames."
    )
    out()
    if ratio < 3:
        missed("Decode below 3x cantools", f"ratio {ratio:.1f}x", profile_text(svc))


# --- 2. estimation step
# ---------------------------------------------------------------------------------
def _friction_model() -> tuple[Path, tempfile.TemporaryDirectory | None]:
    """The shipped friction ANN, or, in a checkout without it, a random-weight one of the same
    shape (tests/test_friction.py's) in a temporary directory the caller cleans up."""
    from brakesense.estimation import DEFAULT_MODEL_PATH

    if DEFAULT_MODEL_PATH.is_file():
        return DEFAULT_MODEL_PATH, None
    sys.path.insert(0, str(ROOT / "tests"))
    from test_friction import make_friction_onnx, random_weights

    tmp = tempfile.TemporaryDirectory()
    return Path(make_friction_onnx(Path(tmp.name) / "friction_random.onnx", random_weights(0))), tmp


def _alloc_per_tick(est, samples: list, ticks: int) -> tuple[np.ndarray, float, int]:
    """(transient bytes per tick, net live blocks per tick, ticks counted for the net figure).

    Allocation per tick: tracemalloc peak above the level before the step (transient bytes), and
    the net change of live blocks over the run (sys.getallocatedblocks), on a separate pass
    (tracemalloc is slow)."""
    est.reset()
    n_alloc = min(ticks, 5000)
    for s in samples[:500]:
        est.step(s)
    gc.collect()
    blocks0 = sys.getallocatedblocks()
    for s in samples[500 : 500 + n_alloc]:
        est.step(s)
    gc.collect()
    blocks_net = (sys.getallocatedblocks() - blocks0) / n_alloc
    tracemalloc.start()
    transient = []
    for s in samples[500 + n_alloc : 500 + 2 * n_alloc] or samples[:n_alloc]:
        cur0, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        est.step(s)
        _, peak = tracemalloc.get_traced_memory()
        transient.append(peak - cur0)
    tracemalloc.stop()
    return np.array(transient), blocks_net, n_alloc


def _report_step_table(ticks: int, pe, pb, ann: np.ndarray) -> None:
    out("## 2. Estimation step")
    out()
    out(
        "`Estimator.step` (4 wheels, shipped ONNX friction ANN, every 20 ms window during "
        f"braking) on {ticks} synthetic 1 kHz ticks (benchmarks/bench_estimator.py's drive), best "
        f"of runs by p99, {100 * ann.mean():.1f} % of ticks run the ANN."
    )
    out()
    out("| | p50 us | p99 us | max us |")
    out("|---|---:|---:|---:|")
    out(f"| `Estimator.step` | {pe[0]:.2f} | {pe[1]:.2f} | {pe[2]:.1f} |")
    out(f"| baseline: attribute read + multiply | {pb[0]:.2f} | {pb[1]:.2f} | {pb[2]:.1f} |")
    out(f"| ratio | {pe[0] / pb[0]:.0f}x | {pe[1] / pb[1]:.0f}x | |")
    out()
    out(f"p99 target <= 50 us: **{'met' if pe[1] <= 50 else 'NOT met'}** ({pe[1]:.1f} us).")
    out()


def _ann_split(te_us: np.ndarray, ann: np.ndarray) -> str:
    """The step times of ticks with and without the ANN apart: the ANN ticks make the tail."""
    wa, na = te_us[ann], te_us[~ann]
    return (
        f"Split: ticks without ANN p50 {np.percentile(na, 50):.1f} / p99 "
        f"{np.percentile(na, 99):.1f} us; "
        f"ticks with ANN ({ann.sum()}) p50 {np.percentile(wa, 50):.1f} / p99 "
        f"{np.percentile(wa, 99):.1f} us; "
        f"ticks above 50 us: {np.mean(te_us > 50) * 100:.2f} % ({np.sum((te_us > 50) & ann)} of "
        "them ANN ticks)."
    )


def bench_estimator(d: Data, quick: bool) -> None:
    import bench_estimator as be

    from brakesense.estimation import Estimator
    from brakesense.vehicle import VehicleParams

    ticks = 20000 if quick else 60000
    p = VehicleParams()
    model, tmp = _friction_model()
    est = Estimator(p, model_path=model)
    samples = be.synthetic_samples(ticks, p, np.random.default_rng(0))
    gc.collect()
    gc.freeze()

    pe, pb, t_ns, ann, _modes = be.time_steps(est, samples, 2 if quick else 3)
    te_us = t_ns / 1e3
    tr, blocks_net, n_alloc = _alloc_per_tick(est, samples, ticks)
    gc.unfreeze()
    _report_step_table(ticks, pe, pb, ann)
    _compiled_vs_python(ticks, quick)
    _ann_runtimes(model, 2000 if quick else 10000)
    split = _ann_split(te_us, ann)
    out(split)
    out()
    out(
        f"Allocation per tick (tracemalloc, {len(tr)} ticks): transient peak mean {tr.mean():.0f} "
        f"B, p99 {np.percentile(tr, 99):.0f} B, max {tr.max()} B; net live blocks "
        f"{blocks_net:+.3f} per tick over {n_alloc} ticks (sys.getallocatedblocks, ~0 = no leak)."
    )
    out()
    if pe[1] > 50:
        missed(
            "Estimation step p99 above 50 us",
            f"p99 {pe[1]:.1f} us. {split} On a loaded 2-CPU machine "
            f"the tail also holds preemptions (max {pe[2]:.0f} us vs the trivial baseline's max "
            f"{pb[2]:.0f} us).",
            profile_text(lambda: [est.step(s) for s in samples[:5000]]),
        )
    if tmp is not None:
        tmp.cleanup()


def _ann_runtimes(model: Path, calls: int) -> None:
    """One friction-network call (the four wheels) in the compiled core against onnxruntime on the
    same model, interleaved call by call."""
    from brakesense.estimation.friction import FrictionANN

    native, ort = FrictionANN(model), FrictionANN(model, runtime="onnxruntime")
    clock = time.perf_counter_ns
    t: tuple[list[int], list[int]] = ([], [])
    for _ in range(calls):
        for ann, times in zip((native, ort), t):
            t0 = clock()
            ann.run()
            times.append(clock() - t0)
    nat, on = (np.percentile(np.array(v[calls // 10 :]) / 1e3, [50, 99]) for v in t)
    out(
        f"Friction networks, one call for the four wheels ({calls} calls each, interleaved): "
        f"runtime `{native.runtime}` (the compiled core, `friction_net`) p50 {nat[0]:.1f} / p99 "
        f"{nat[1]:.1f} us; onnxruntime p50 {on[0]:.1f} / p99 {on[1]:.1f} us; ratio onnxruntime / "
        f"native at p50 {on[0] / nat[0]:.2f}x."
    )
    out()


_CORE_TIMING = """
import gc, sys, json
import numpy as np
sys.path.insert(0, {bench!r})
import bench_estimator as be
from brakesense._core_build import core_kind
from brakesense.estimation import Estimator
from brakesense.vehicle import VehicleParams
p = VehicleParams()
est = Estimator(p)
samples = be.synthetic_samples({ticks}, p, np.random.default_rng(0))
gc.collect(); gc.freeze()
pe, _pb, t_ns, ann, _ = be.time_steps(est, samples, {repeat})
t = t_ns / 1e3
no_ann = t[~ann]
print(json.dumps({{"kind": core_kind(), "p50": pe[0], "p99": pe[1], "mean": float(t.mean()),
                  "p99_no_ann": float(np.percentile(no_ann, 99)),
                  "mean_no_ann": float(no_ann.mean())}}))
"""


def _compiled_vs_python(ticks: int, quick: bool) -> None:
    """The same ticks through the compiled core and through its Python source
    (BRAKESENSE_PURE_PYTHON=1), each in a fresh process, alternately (the machine's load then weighs
    on both alike)."""
    runs: dict[str, list[dict]] = {"compiled": [], "python": []}
    code = _CORE_TIMING.format(bench=str(HERE), ticks=ticks, repeat=2 if quick else 3)
    for _ in range(1 if quick else 2):
        for pure in (False, True):
            env = {k: v for k, v in os.environ.items() if k != "BRAKESENSE_PURE_PYTHON"}
            if pure:
                env["BRAKESENSE_PURE_PYTHON"] = "1"
            r = subprocess.run(
                [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900
            )
            if r.returncode != 0:
                out(f"(compiled vs Python: the run failed: {r.stderr.strip()[-300:]})")
                return
            d = json.loads(r.stdout.strip().splitlines()[-1])
            runs[d["kind"] if d["kind"] in runs else ("python" if pure else "compiled")].append(d)
    if not runs["compiled"] or not runs["python"] or runs["compiled"][0]["kind"] != "compiled":
        out(
            "Compiled core: **not built on this machine** (no C compiler at install, or "
            "BRAKESENSE_PURE_PYTHON set): only the Python figures above."
        )
        out()
        return
    best = {k: min(v, key=lambda d: d["p99"]) for k, v in runs.items()}
    out(
        "Compiled core (mypyc, from the same typed sources; `brakesense --version` says which "
        "runs) against its Python source run alone (`BRAKESENSE_PURE_PYTHON=1`), same ticks, "
        "fresh processes, alternately, best by p99:"
    )
    out()
    out("| core | p50 us | p99 us | mean us | ticks without ANN: p99 us | mean us |")
    out("|---|---:|---:|---:|---:|---:|")
    for k in ("compiled", "python"):
        d = best[k]
        out(
            f"| {k} | {d['p50']:.2f} | {d['p99']:.2f} | {d['mean']:.2f} | {d['p99_no_ann']:.2f} | "
            f"{d['mean_no_ann']:.2f} |"
        )
    c, py = best["compiled"], best["python"]
    out(
        f"| ratio python / compiled | {py['p50'] / c['p50']:.2f}x | {py['p99'] / c['p99']:.2f}x | "
        f"{py['mean'] / c['mean']:.2f}x | {py['p99_no_ann'] / c['p99_no_ann']:.2f}x | "
        f"{py['mean_no_ann'] / c['mean_no_ann']:.2f}x |"
    )
    out()
    targets = [
        ("ticks without ANN p99 <= 5 us", c["p99_no_ann"] <= 5),
        ("all ticks p99 <= 20 us", c["p99"] <= 20),
        ("mean <= 4 us", c["mean"] <= 4),
    ]
    out(
        "Issue 17 targets (compiled): "
        + "; ".join(f"{t}: **{'met' if ok else 'NOT met'}**" for t, ok in targets)
        + "."
    )
    out()
    if not all(ok for _t, ok in targets):
        missed(
            "Compiled estimation step above the issue-17 targets",
            f"compiled p99 {c['p99']:.1f} us (without ANN {c['p99_no_ann']:.1f} us), mean "
            f"{c['mean']:.1f} us: mypyc compiles the typed sources to native classes and C "
            "doubles, but the per-wheel state is lists of boxed floats (every store allocates), "
            "the Estimate's nine per-wheel numpy arrays are written through memoryviews, and on a "
            "shared 2-CPU machine the p99 holds preemptions",
            None,
        )


# --- 3. replay
# ------------------------------------------------------------------------------------------
def _write_logs(frames: list, tmp: Path, name: str) -> tuple[Path, Path]:
    """The frames as a candump -L log and as an MCAP (as ``brakesense simulate`` writes them)."""
    from brakesense.io.logs import write_frames

    log = tmp / f"{name}.log"
    write_frames(log, frames)
    mcap = tmp / f"{name}.mcap"
    write_frames(mcap, frames, metadata={"source": "benchmarks/run.py"})
    return log, mcap


def _baseline_candump(db, log: Path) -> int:
    """python-can's reader + cantools decode of every frame (no estimation)."""
    import can

    n = 0
    for msg in can.LogReader(str(log)):
        db.decode_message(msg.arbitration_id, msg.data)
        n += 1
    return n


def _baseline_mcap(db, mcap: Path) -> int:
    """mcap's reader + json.loads + cantools decode of every frame (python-can has no MCAP
    reader)."""
    from mcap.reader import make_reader

    n = 0
    with open(mcap, "rb") as fh:
        for _schema, _ch, m in make_reader(fh).iter_messages(topics=["/can/rx"]):
            j = json.loads(m.data)
            db.decode_message(j["id"], bytes.fromhex(j["data"]))
            n += 1
    return n


def _timed(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    r = fn()
    return time.perf_counter() - t0, r


class _StepTimer:
    """Delegates to the real estimator and sums the wall time of its steps: the part of a replay
    that is the 1 kHz estimator itself, which nothing outside it can make faster."""

    def __init__(self, est) -> None:
        self.__dict__["_est"] = est
        self.__dict__["ns"] = 0

    def step(self, s, t_s=None):
        t0 = time.perf_counter_ns()
        e = self._est.step(s, t_s)
        self.__dict__["ns"] += time.perf_counter_ns() - t0
        return e

    def __getattr__(self, name):
        return getattr(self._est, name)

    def __setattr__(self, name, value):
        setattr(self._est, name, value)


def _estimator_seconds(path: Path, tmp: Path) -> tuple[float, int]:
    """(seconds inside ``Estimator.step``, ticks) of one replay_file run of ``path``
    (mcap=False)."""
    import brakesense.service.core as core
    from brakesense.replay.job import ReplayOptions, replay_file

    real = core.build_estimator
    timers: list[_StepTimer] = []

    def timed_estimator(*args, **kwargs):
        timers.append(_StepTimer(real(*args, **kwargs)))
        return timers[-1]

    # replay_file builds its core, and so its estimator, itself
    core.build_estimator = timed_estimator
    try:
        s = replay_file(
            str(path), ReplayOptions(out_dir=str(tmp / "steptimer"), mcap=False, csv=False)
        )
    finally:
        core.build_estimator = real
    return timers[0].ns * 1e-9, s.diagnostics["ticks"]


def _replay_case(d: Data, tmp: Path, name: str, frames: list) -> dict:
    """Baselines and replays of one log, as a candump log and as an MCAP."""
    from brakesense.replay.job import ReplayOptions, replay_file

    log, mcap = _write_logs(frames, tmp, name)
    data_s = (frames[-1].t_us - frames[0].t_us) * 1e-6
    rows = []
    for fmt, path, base in (("candump", log, _baseline_candump), ("MCAP", mcap, _baseline_mcap)):
        tb, nb = _timed(lambda: base(d.db, path))
        t1, s1 = _timed(
            lambda: replay_file(
                str(path), ReplayOptions(out_dir=str(tmp / f"o1{name}{fmt}"), mcap=False, csv=False)
            )
        )
        t2, s2 = _timed(
            lambda: replay_file(
                str(path), ReplayOptions(out_dir=str(tmp / f"o2{name}{fmt}"), mcap=True, csv=False)
            )
        )
        rows.append(
            {
                "fmt": fmt,
                "path": path,
                "base": data_s / tb,
                "r1": data_s / t1,
                "r2": data_s / t2,
                "q1": tb / t1,
                "q2": tb / t2,
                "n": s1.frames_in,
                "nb": nb,
                "size": path.stat().st_size,
            }
        )
    est_s, ticks = _estimator_seconds(log, tmp)
    return {
        "name": name,
        "frames": frames,
        "data_s": data_s,
        "fps": len(frames) / data_s,
        "rows": rows,
        "est_s": est_s,
        "ticks": ticks,
        "floor": data_s / est_s,
    }


def _mcap_cost_us(case: dict) -> float:
    """What writing the output MCAP adds to the candump replay of a log, in us per estimator
    tick."""
    r = next(r for r in case["rows"] if r["fmt"] == "candump")
    return (case["data_s"] / r["r2"] - case["data_s"] / r["r1"]) / case["ticks"] * 1e6


def _replay_cases(d: Data, quick: bool, tmp: Path) -> tuple[int, list[dict]]:
    """(copies of the run in log (a), [case (a) at the DBC cycle times, case (b) full traffic])."""
    copies = max(1, round((120 if quick else 600) / d.run_s))
    # full traffic has 11x the frames per second of data: a shorter log
    full_s = 30 if quick else 120
    # every sensor frame every 1 ms: section 5's live traffic
    cyc = {m: 1 for m in d.input_messages()}
    full = d.frames(max(1, math.ceil(full_s / d.run_s)), cyc, keep=False)
    full = [f for f in full if f.t_us - full[0].t_us <= full_s * 1e6]
    cases = [
        _replay_case(d, tmp, "cycle", d.frames(copies, keep=False)),
        _replay_case(d, tmp, "full", full),
    ]
    return copies, cases


def _report_replay_table(copies: int, dbc: dict, fl: dict, cases: list[dict]) -> None:
    out("## 3. Replay")
    out()
    out(
        f"Two logs: (a) {copies} back-to-back copies of {SCENARIO} with the sensor messages at "
        f"their DBC cycle times (10 ms, suspension 20 ms): {dbc['data_s']:.0f} s of data, "
        f"{len(dbc['frames'])} frames ({dbc['fps']:.0f} frames/s of data); (b) full traffic, every "
        f"sensor message every 1 ms as in section 5's live loop: {fl['data_s']:.0f} s of data, "
        f"{len(fl['frames'])} frames ({fl['fps']:.0f} frames/s). Each as a candump -L log and as "
        "an MCAP. Wall time includes opening, estimation of every 1 ms tick, output frames and "
        "the summary (`replay_file`). Data seconds per wall second (x real time), every baseline "
        "measured in this run on the same file:"
    )
    out()
    out(
        "| log | input | size MB | baseline: read + cantools decode | replay_file mcap=False | "
        "replay_file mcap=True | ratio mcap=False / baseline | ratio mcap=True / baseline |"
    )
    out("|---|---|---:|---:|---:|---:|---:|---:|")
    for c in cases:
        label = f"({'a' if c is dbc else 'b'}) {c['fps']:.0f} frames/s"
        for r in c["rows"]:
            out(
                f"| {label} | {r['fmt']} | {r['size'] / 1e6:.1f} | {r['base']:.0f}x | "
                f"{r['r1']:.0f}x | {r['r2']:.1f}x | {r['q1']:.2f} | {r['q2']:.2f} |"
            )
    out()


def _report_replay_baselines(dbc: dict, cases: list[dict]) -> None:
    out(
        "Baselines: candump: python-can `can.LogReader` + cantools `decode_message` of every "
        "frame; MCAP: `mcap.reader.make_reader().iter_messages` + `json.loads` + cantools "
        "`decode_message` (python-can has no MCAP reader). No estimation in the baselines."
    )
    out(
        "Frames read, replay / baseline: "
        + "; ".join(
            f"({'a' if c is dbc else 'b'}) {r['fmt']} {r['n']} / {r['nb']}"
            for c in cases
            for r in c["rows"]
        )
        + "."
    )
    out()
    out(
        "The estimator alone (`Estimator.step`, timed inside a candump replay of the same log): "
        + "; ".join(
            f"({'a' if c is dbc else 'b'}) {c['est_s']:.2f} s for {c['ticks']} ticks "
            f"({c['est_s'] / c['ticks'] * 1e6:.1f} us per tick), i.e. at most "
            f"**{c['floor']:.0f}x** real time for any replay of this log"
            for c in cases
        )
        + "."
    )
    out()


def _report_replay_targets(dbc: dict, cases: list[dict]) -> None:
    """One target line per case; stores each case's worst ratio as ``case["worst"]``, which
    decides whether it is profiled."""
    for c in cases:
        tag = "(a) DBC cycle times" if c is dbc else "(b) full traffic"
        worst = min(min(r["q1"], r["q2"]) for r in c["rows"])
        best1 = max(r["q1"] for r in c["rows"])
        c["worst"] = worst
        out(
            f"Target (full replay no slower than the baseline), {tag}: "
            f"**{'met' if worst >= 1 else 'NOT met'}** "
            f"(worst ratio {worst:.2f}; without MCAP output "
            f"{min(r['q1'] for r in c['rows']):.2f}-{best1:.2f}); "
            f"stretch 2x: {'met' if worst >= 2 else 'not met'}."
        )
    out()


def _report_replay_why(d: Data, dbc: dict, fl: dict, cases: list[dict]) -> None:
    ticks_per_s = 1000 // d.cfg.tick_ms
    base_a = min(r["base"] for r in dbc["rows"])
    out(
        f"Why: per second of data, the baseline decodes {dbc['fps']:.0f} frames in (a) and "
        f"{fl['fps']:.0f} in (b), while replay decodes the same frames *and* runs {ticks_per_s} "
        "estimator ticks whatever the frame rate (1 ms grid of data time, section 2). At DBC "
        f"cycle times the baseline has little to do (at least {base_a:.0f}x real time) and the "
        f"estimator alone (compiled where `brakesense --version` says so) caps replay at "
        f"{dbc['floor']:.0f}x, and the service's per-tick Python (the tick loop, output frames "
        "every 10 ms) comes on top: the 1 kHz tick is the floor there. At full traffic "
        f"the baseline's work grows {fl['fps'] / dbc['fps']:.0f}-fold and the estimator's does not "
        f"(cap {fl['floor']:.0f}x): there the frame path (read, decode, apply) decides, and replay "
        "without MCAP output runs at "
        f"{min(r['q1'] for r in fl['rows']):.2f}-{max(r['q1'] for r in fl['rows']):.2f}x the "
        "baseline. With mcap=True, replay also writes every frame and, every tick, the input and "
        "estimate records into the MCAP (protobuf, section 4; encoding and MCAP writing in "
        "Python): "
        + "; ".join(
            f"({'a' if c is dbc else 'b'}) {_mcap_cost_us(c):.0f} us more per tick of data"
            for c in cases
        )
        + f", against {dbc['est_s'] / dbc['ticks'] * 1e6:.0f} us for the estimator step."
    )
    out()


def _replay_missed(dbc: dict, cases: list[dict], tmp: Path) -> None:
    from brakesense.replay.job import ReplayOptions, replay_file

    for c in cases:
        if c["worst"] >= 1:
            continue
        tag = "DBC cycle times" if c is dbc else "full traffic"
        # profile a prefix of at most 30 s of data of the candump log: enough to show where the time
        # goes
        prefix = [f for f in c["frames"] if f.t_us - c["frames"][0].t_us <= 30e6]
        plog, _ = _write_logs(prefix, tmp, f"prof-{c['name']}")
        for mc in (False, True):
            q = min(r["q2" if mc else "q1"] for r in c["rows"])
            missed(
                f"Replay ({tag}, mcap={mc}) slower than the baseline",
                f"worst ratio {q:.2f} (replay {'with' if mc else 'without'} MCAP output vs read + "
                "decode only); profile of the candump replay of the first "
                f"{min(30.0, c['data_s']):.0f} s of the log",
                profile_text(
                    lambda: replay_file(
                        str(plog), ReplayOptions(out_dir=str(tmp / "prof"), mcap=mc, csv=False)
                    )
                ),
            )


def bench_replay(d: Data, quick: bool, tmp: Path) -> None:
    copies, cases = _replay_cases(d, quick, tmp)
    dbc, fl = cases
    _report_replay_table(copies, dbc, fl, cases)
    _report_replay_baselines(dbc, cases)
    _report_replay_targets(dbc, cases)
    _report_replay_why(d, dbc, fl, cases)
    _replay_missed(dbc, cases, tmp)


# --- 4. recording
# ---------------------------------------------------------------------------------------
class _Collect:
    dropped = 0
    state = 1

    def __init__(self) -> None:
        self.recs = []
        self.put = self.recs.append


@dataclass
class _Records:
    """What the service core records for a stretch of full traffic: the input of every writer."""

    frames: list
    data_s: float
    recs: list
    kinds: dict[str, int]
    tick_recs: list  # the per-tick `in` and `est` records

    @property
    def n(self) -> int:
        return len(self.recs)

    @property
    def need(self) -> float:
        """Records per second of data: what a writer must sustain to keep up with real time."""
        return len(self.recs) / self.data_s


@dataclass
class _RecordingTimes:
    """Wall seconds of each way of encoding/writing the same records, and the checks on them."""

    same: bool  # record_text's documents == json.dumps (NaN/inf as null) for every record
    json_only: float
    text_only: float
    mcap_file: float  # McapFile, JSON text
    mcap_file_pb: float  # McapFile, protobuf
    tick_pb: float
    size_pb: int
    before: float  # json.dumps of a dict + mcap's Writer
    writer_only: float
    mcap_lib_only: float
    identical: bool  # McapFile's file == the one json.dumps + mcap's Writer writes
    tick_text: float
    tick_json: float
    size: int
    threaded: float  # McapRecorder, put all then stop/drain
    dropped: int


def _recording_records(d: Data, seconds: float) -> _Records:
    from brakesense.service.core import ServiceCore

    cyc = {m: 1 for m in d.input_messages()}  # full traffic: every sensor frame every 1 ms
    frames = [f for f in d.frames(max(1, math.ceil(seconds / d.run_s)), cyc)]
    frames = [f for f in frames if f.t_us - frames[0].t_us <= seconds * 1e6]
    data_s = (frames[-1].t_us - frames[0].t_us) * 1e-6
    col = _Collect()
    core = ServiceCore(d.cfg, recorder=col)
    o = []
    for f in frames:
        k = len(o)
        core.on_frame(f, o)
        for x in o[k:]:
            col.put(("tx", x))
    recs = col.recs
    kinds = {}
    for r in recs:
        kinds[r[0]] = kinds.get(r[0], 0) + 1
    tick_recs = [r for r in recs if r[0] in ("in", "est")]
    return _Records(frames, data_s, recs, kinds, tick_recs)


def _write_pb(tmp: Path, recs: list) -> None:
    """The default since #17: frames, inputs and estimates as protobuf (records_pb)."""
    from brakesense.io.recorder import McapFile

    fh = McapFile(tmp / "rec_pb.mcap", 64 * 1024, {"bench": "1"}, encoding="protobuf")
    for r in recs:
        fh.put(r)
    fh.close()


def _write_json(tmp: Path, recs: list) -> None:
    """JSON text ([record] encoding = "json")."""
    from brakesense.io.recorder import McapFile, record_text

    fh = McapFile(tmp / "rec_sync.mcap", 64 * 1024, {"bench": "1"})
    for r in recs:
        fh.write_text(*record_text(r))
    fh.close()


def _mcap_lib_file(path: Path):
    """A recording file as McapFile opened it before brakesense's ChunkedWriter: mcap's own
    Writer."""
    from mcap.writer import CompressionType, Writer

    from brakesense.io.recorder import CHANNELS

    fh = path.open("wb")
    w = Writer(fh, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
    w.start(profile="", library="brakesense")
    ch = {}
    for kind, (topic, schema) in CHANNELS.items():
        sid = w.register_schema(
            name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
        )
        ch[kind] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
    w.add_metadata("brakesense", {"bench": "1"})
    return fh, w, ch


def _write_before(tmp: Path, recs: list) -> None:
    """As replay wrote before: json.dumps of a dict per record into mcap's Writer."""
    from brakesense.io.recorder import _to_json, dumps_null

    fh, w, ch = _mcap_lib_file(tmp / "rec_before.mcap")
    for seq, r in enumerate(recs, 1):
        kind, t, payload = _to_json(r)
        ns = max(0, t) * 1000
        w.add_message(
            ch[kind],
            log_time=ns,
            publish_time=ns,
            data=dumps_null(payload).encode(),
            sequence=seq,
        )
    w.finish()
    fh.close()


def _encode_text_only(recs: list) -> None:
    from brakesense.io.recorder import record_text

    for r in recs:
        record_text(r)[2].encode()


def _encode_json_only(recs: list) -> None:
    from brakesense.io.recorder import _to_json

    dumps = json.dumps
    for r in recs:
        dumps(_to_json(r)[2]).encode()


def _write_texts_chunked(tmp: Path, texts: list) -> None:
    """brakesense's MCAP writer alone: add_message of the already-encoded texts."""
    from brakesense.io.recorder import McapFile

    fh = McapFile(tmp / "rec_writer_only.mcap", 64 * 1024, {"bench": "1"})
    add, ch = fh.writer.add_message, fh.channels
    for k, t, x in texts:
        add(ch[k], log_time=t * 1000, publish_time=t * 1000, data=x, sequence=0)
    fh.close()


def _write_texts_mcap_lib(tmp: Path, texts: list) -> None:
    """The same with mcap's Writer."""
    fh, w, ch = _mcap_lib_file(tmp / "rec_mcap_only.mcap")
    for k, t, x in texts:
        w.add_message(ch[k], log_time=t * 1000, publish_time=t * 1000, data=x, sequence=0)
    w.finish()
    fh.close()


def _time_threaded_recorder(d: Data, tmp: Path, recs: list) -> tuple[float, int]:
    """(seconds, records dropped) of the threaded recorder: put everything (queue large enough),
    then stop() drains and finishes the file."""
    from dataclasses import replace

    from brakesense.io.recorder import McapRecorder

    rcfg = replace(d.cfg.record, queue_size=max(len(recs) + 10, 1000))
    rec = McapRecorder(tmp / "rec_thr", rcfg)
    t0 = time.perf_counter()
    rec.start()
    for r in recs:
        rec.put(r)
    rec.stop(timeout=300)
    tt = time.perf_counter() - t0
    return tt, rec.dropped


def _time_recording(d: Data, tmp: Path, rs: _Records) -> _RecordingTimes:
    from brakesense.io.recorder import _to_json, dumps_null, record_bytes, record_text

    recs, tick_recs = rs.recs, rs.tick_recs
    texts = [(k, t, x.encode()) for k, t, x in map(record_text, recs)]
    same = all(record_text(r)[2] == dumps_null(_to_json(r)[2]) for r in recs)
    tj, _ = _timed(lambda: _encode_json_only(recs))
    tx, _ = _timed(lambda: _encode_text_only(recs))
    tf, _ = _timed(lambda: _write_json(tmp, recs))
    tp, _ = _timed(lambda: _write_pb(tmp, recs))
    t_tick_pb, _ = _timed(lambda: [record_bytes(r) for r in tick_recs])
    size_pb = (tmp / "rec_pb.mcap").stat().st_size
    td, _ = _timed(lambda: _write_before(tmp, recs))
    tw, _ = _timed(lambda: _write_texts_chunked(tmp, texts))
    tm, _ = _timed(lambda: _write_texts_mcap_lib(tmp, texts))
    identical = (tmp / "rec_sync.mcap").read_bytes() == (tmp / "rec_before.mcap").read_bytes()
    t_tick_text, _ = _timed(lambda: [record_text(r) for r in tick_recs])
    t_tick_json, _ = _timed(lambda: [dumps_null(_to_json(r)[2]) for r in tick_recs])
    size = (tmp / "rec_sync.mcap").stat().st_size
    tt, dropped = _time_threaded_recorder(d, tmp, recs)
    return _RecordingTimes(
        same=same,
        json_only=tj,
        text_only=tx,
        mcap_file=tf,
        mcap_file_pb=tp,
        tick_pb=t_tick_pb,
        size_pb=size_pb,
        before=td,
        writer_only=tw,
        mcap_lib_only=tm,
        identical=identical,
        tick_text=t_tick_text,
        tick_json=t_tick_json,
        size=size,
        threaded=tt,
        dropped=dropped,
    )


def _report_recording_writers(rs: _Records, t: _RecordingTimes) -> None:
    data_s, n, need = rs.data_s, rs.n, rs.need
    tf, tt, td, tx, tj, tw, tm = (
        t.mcap_file,
        t.threaded,
        t.before,
        t.text_only,
        t.json_only,
        t.writer_only,
        t.mcap_lib_only,
    )
    out("## 4. Recording")
    out()
    out(
        f"The records the service core produces for {data_s:.0f} s of full traffic (6 input "
        f"messages every 1 ms, ~{len(rs.frames) / data_s:.0f} frames/s): {n} records "
        f"({', '.join(f'{k} {v}' for k, v in rs.kinds.items())}), i.e. {need:,.0f} records per "
        "second of data. Frames and the per-tick `in`/`est` records are written as JSON text from "
        "templates (`recorder.record_text`; the other records through json.dumps of a dict, as "
        "all were before) by `mcap_writer.ChunkedWriter` (mcap's `Writer` with a one-pack "
        "`add_message`)."
    )
    out()
    out(f"| writer | records/s | x real time (records/s needed: {need:,.0f}) |")
    out("|---|---:|---:|")
    out(
        "| `McapFile`: `record_text` + `ChunkedWriter` (synchronous, as replay writes; zstd "
        f"chunks) | {n / tf:,.0f} | {n / tf / need:.1f}x |"
    )
    out(
        f"| `McapRecorder` (background thread, put all then stop/drain; dropped {t.dropped}) | "
        f"{n / tt:,.0f} | {n / tt / need:.1f}x |"
    )
    out(
        f"| before: json.dumps of a dict per record + mcap's `Writer` | {n / td:,.0f} | "
        f"{n / td / need:.1f}x |"
    )
    out(f"| encoding only: `record_text` (no MCAP) | {n / tx:,.0f} | {n / tx / need:.1f}x |")
    out(
        f"| baseline: `json.dumps` of the same payloads only (no MCAP) | {n / tj:,.0f} | "
        f"{n / tj / need:.1f}x |"
    )
    out(
        f"| writing only: `ChunkedWriter.add_message` of the encoded texts | {n / tw:,.0f} | "
        f"{n / tw / need:.1f}x |"
    )
    out(
        f"| writing only: mcap's `Writer.add_message` of the encoded texts | {n / tm:,.0f} | "
        f"{n / tm / need:.1f}x |"
    )
    out(f"| ratio `McapFile` / json-only baseline | {tj / tf:.2f} | |")
    out(f"| ratio `McapFile` / before | {td / tf:.2f} | |")
    out()


def _report_recording_text(rs: _Records, t: _RecordingTimes) -> None:
    data_s, size, n_tick = rs.data_s, t.size, len(rs.tick_recs)
    out(
        "The file `McapFile` wrote is byte for byte the one the previous way (json.dumps + mcap's "
        f"`Writer`) wrote: {'yes' if t.identical else 'NO'}."
    )
    out()
    out(
        f"Per-tick records alone ({n_tick} `in` + `est`): "
        f"{t.tick_text / n_tick * 2e6:.1f} us per tick as text vs "
        f"{t.tick_json / n_tick * 2e6:.1f} us through json.dumps "
        f"({t.tick_json / t.tick_text:.1f}x); most of what is left is float formatting (every "
        "value in its shortest round-trip form, as json.dumps writes it). Documents identical to "
        f"json.dumps with NaN/inf as null: {'yes' if t.same else 'NO'} ({rs.n} records compared)."
    )
    out()
    out(
        f"File: {size / 1e6:.2f} MB for {data_s:.0f} s = **{size / data_s / 1e3:.0f} kB per second "
        f"of data** ({size / data_s * 3600 / 1e9:.2f} GB per hour); write throughput "
        f"{size / t.mcap_file / 1e6:.2f} MB/s of file."
    )
    out()


def _report_recording_protobuf(rs: _Records, t: _RecordingTimes) -> None:
    data_s, n, need, n_tick = rs.data_s, rs.n, rs.need, len(rs.tick_recs)
    size, size_pb, tf, tp = t.size, t.size_pb, t.mcap_file, t.mcap_file_pb
    out(
        'Compact records (`[record] encoding = "protobuf"`, the default; `records_pb`: one '
        "`struct.pack` per record of a fixed protobuf layout), the same records, same run:"
    )
    out()
    out("| | JSON text | protobuf | protobuf / JSON |")
    out("|---|---:|---:|---:|")
    out(
        f"| file size [kB per second of data] | {size / data_s / 1e3:.0f} | "
        f"{size_pb / data_s / 1e3:.0f} | "
        f"{size_pb / size:.2f} |"
    )
    out(
        f"| `McapFile` write, records/s (x real time) | {n / tf:,.0f} ({n / tf / need:.1f}x) | "
        f"{n / tp:,.0f} ({n / tp / need:.1f}x) | {tf / tp:.2f}x faster |"
    )
    out(
        "| per-tick `in` + `est` encoding [us per tick] | "
        f"{t.tick_text / n_tick * 2e6:.1f} | {t.tick_pb / n_tick * 2e6:.1f} | "
        f"{t.tick_text / t.tick_pb:.1f}x faster |"
    )
    out()


def _recording_missed(tmp: Path, rs: _Records, t: _RecordingTimes) -> None:
    if not t.same or not t.identical:
        missed(
            "Recording differs from json.dumps + mcap's Writer",
            f"texts identical: {t.same}, files identical: {t.identical}",
            None,
        )
    n, need, tf = rs.n, rs.need, t.mcap_file
    if n / tf < need:
        missed(
            "Recording slower than real time at full traffic",
            f"{n / tf:,.0f} records/s < {need:,.0f}",
            profile_text(lambda: _write_json(tmp, rs.recs)),
        )


# [record] settings of each file-size variant: (label, indexes, zstd level, estimates recorded)
_SIZE_VARIANTS = (
    ("default (chunk and message indexes, zstd 3, estimates)", True, None, True),
    ("`indexes = false`", False, None, True),
    ("`indexes = false`, `compression_level = 9`", False, 9, True),
    ("`estimates = false`", True, None, False),
    ("compact: `indexes = false`, `estimates = false`, `compression_level = 9`", False, 9, False),
)


def _write_variant(path: Path, recs: list, indexes: bool, level, estimates: bool) -> float:
    """The recorder's file with these settings, a chunk closed every 100 ms of data as the
    daemon's ``flush_ms`` does; returns the CPU seconds it took."""
    from brakesense.io.recorder import McapFile, record_bytes

    fh = McapFile(
        path, 64 * 1024, {"bench": "1"}, encoding="protobuf", indexes=indexes, level=level
    )
    next_flush = None
    t0 = time.process_time()
    for r in recs:
        if r[0] == "est" and not estimates:
            continue
        kind, t_us, data = record_bytes(r)
        if next_flush is None or t_us >= next_flush:
            if next_flush is not None:
                fh.flush()
            next_flush = t_us + 100_000
        fh.write(kind, t_us, data)
    fh.close()
    return time.process_time() - t0


def _report_recording_size(tmp: Path, rs: _Records) -> None:
    """File size by [record] settings, the same records (target <= 120 kB per second of data)."""
    out(
        "File size by `[record]` settings (protobuf, 64 KiB chunks closed every 100 ms of data as "
        "`flush_ms` does; CPU: encoding and writing, this process):"
    )
    out()
    out("| settings | kB per second of data | CPU ms per second of data |")
    out("|---|---:|---:|")
    sizes = []
    for i, (label, indexes, level, estimates) in enumerate(_SIZE_VARIANTS):
        path = tmp / f"size_{i}.mcap"
        cpu = _write_variant(path, rs.recs, indexes, level, estimates)
        kbps = path.stat().st_size / rs.data_s / 1e3
        sizes.append(kbps)
        out(f"| {label} | {kbps:.0f} | {cpu / rs.data_s * 1e3:.0f} |")
    out()
    if sizes[-1] > 120:
        missed("Compact recording over 120 kB per second of data", f"{sizes[-1]:.0f} kB/s", None)


class _TupleRecorder:
    """A protobuf ``SyncRecorder`` without ``tick_records``: the core hands it tuples, which it
    encodes as it writes them (the recorder before records were encoded at the tick)."""

    dropped = 0
    state = 1

    def __init__(self, path: Path) -> None:
        from brakesense.io.recorder import SyncRecorder

        self._rec = SyncRecorder(path)
        self.put = self._rec.file.put

    def close(self) -> None:
        self._rec.close()


def _core_seconds(cfg, frames: list, recorder) -> float:
    from brakesense.service.core import ServiceCore

    core = ServiceCore(cfg, recorder=recorder)
    o: list = []
    on_frame = core.on_frame
    t0 = time.perf_counter()
    for f in frames:
        on_frame(f, o)
    if recorder is not None:
        recorder.close()
    return time.perf_counter() - t0


def _time_tick_records(d: Data, tmp: Path, rs: _Records, repeats: int) -> tuple[float, float]:
    """(us per tick of data) what recording the per-tick ``in`` and ``est`` records costs the
    service core, made, encoded and written into the MCAP: a core with a protobuf recorder that
    records nothing else (no frames) minus the core without one, best of ``repeats`` alternating
    runs; encoded at the tick (``records_pb.TickRecords``) and as tuples encoded by the writer."""
    from dataclasses import replace

    from brakesense.io.recorder import SyncRecorder

    cfg = replace(d.cfg, record=replace(d.cfg.record, raw=False))
    ticks = rs.data_s * 1000
    best = {"none": math.inf, "tick": math.inf, "tuple": math.inf}
    for _ in range(repeats):
        best["none"] = min(best["none"], _core_seconds(cfg, rs.frames, None))
        best["tick"] = min(
            best["tick"], _core_seconds(cfg, rs.frames, SyncRecorder(tmp / "t.mcap"))
        )
        best["tuple"] = min(
            best["tuple"], _core_seconds(cfg, rs.frames, _TupleRecorder(tmp / "u.mcap"))
        )
    return tuple((best[k] - best["none"]) / ticks * 1e6 for k in ("tick", "tuple"))


def _tick_calls_in_isolation(d: Data, tmp: Path, rs: _Records) -> dict[str, float]:
    """ns per call of each step of the per-tick records, each call repeated in a loop on one
    tick's sample and estimate (a core that ran 1 s of the frames): what they cost hot in the
    caches, against the core's figure above."""
    import timeit

    from brakesense.io import records_pb as pb
    from brakesense.io.recorder import McapFile
    from brakesense.service.core import ServiceCore, estimate_record, input_record

    core = ServiceCore(d.cfg)
    o: list = []
    for f in rs.frames[:6000]:
        core.on_frame(f, o)
    s, e, t = core.sample, core.est.estimate, 1_000_000
    enc = pb.TickRecords(core.est)
    fh = McapFile(tmp / "iso.mcap", 64 * 1024, {"bench": "1"}, encoding="protobuf")
    msg = enc.estimate(t, e)
    calls = {
        "estimate at the tick (`TickRecords.estimate`)": lambda: enc.estimate(t, e),
        "estimate as before (`estimate_record` + `encode_estimate`)": lambda: pb.encode_estimate(
            estimate_record(t, e)
        ),
        "input sample at the tick (`TickRecords.inputs`)": lambda: enc.inputs(t, s, 0),
        "input sample as before (`input_record` + `encode_inputs`)": lambda: pb.encode_inputs(
            input_record(t, s, 0)
        ),
        "one encoded message written (`McapFile.put`)": lambda: fh.put(msg),
    }
    n = 20_000
    res = {k: min(timeit.repeat(f, number=n, repeat=5)) / n * 1e9 for k, f in calls.items()}
    fh.close()
    return res


def _report_tick_calls(calls: dict[str, float]) -> None:
    out("The same steps in isolation (each call in a loop on one tick's values, best of 5):")
    out()
    out("| call | ns |")
    out("|---|---:|")
    for k, v in calls.items():
        out(f"| {k} | {v:.0f} |")
    out()


def _report_tick_records(per_tick: tuple[float, float]) -> None:
    at_tick, tuples = per_tick
    out(
        "Per-tick records as the service records them (`ServiceCore` over the same frames with a "
        "protobuf `SyncRecorder` recording only `in` and `est`, minus the core without a recorder, "
        "best of 3 alternating runs): made, encoded and written into the MCAP"
    )
    out()
    out("| per-tick `in` + `est` | us per tick of data |")
    out("|---|---:|")
    out(
        "| encoded at the tick (`records_pb.TickRecords`: the estimate's arrays in its message's "
        f"bytes) | {at_tick:.1f} |"
    )
    out(
        "| before: tuples (`input_record`, `estimate_record`) encoded by the writer | "
        f"{tuples:.1f} |"
    )
    out(f"| ratio before / at the tick | {tuples / at_tick:.2f}x |")
    out()
    ok = at_tick <= 5.0
    out(
        f"Issue 17 target (per-tick records <= 5 us per tick of data): "
        f"{'**met**' if ok else '**NOT met**'} ({at_tick:.1f} us)."
    )
    out()
    if not ok:
        missed(
            "Per-tick records above 5 us per tick",
            f"{at_tick:.1f} us per tick made, encoded and written (before: {tuples:.1f})",
            None,
        )


def bench_recording(d: Data, quick: bool, tmp: Path) -> None:
    seconds = 20 if quick else 60
    rs = _recording_records(d, seconds)
    t = _time_recording(d, tmp, rs)
    _report_recording_writers(rs, t)
    _report_recording_text(rs, t)
    _report_recording_protobuf(rs, t)
    _report_tick_records(_time_tick_records(d, tmp, rs, 3))
    _report_tick_calls(_tick_calls_in_isolation(d, tmp, rs))
    _report_recording_size(tmp, rs)
    _recording_missed(tmp, rs, t)


# --- 5. live loop
# ---------------------------------------------------------------------------------------
class _TimedEstimator:
    """Delegates to the real estimator; records wall-clock lateness of every tick (wall - tick data
    time)."""

    def __init__(self, est, n: int) -> None:
        self.__dict__["_est"] = est
        self.__dict__["lat_us"] = np.zeros(n, np.int64)
        self.__dict__["k"] = 0

    def step(self, s, t_s=None):
        k = self.k
        if t_s is not None and k < len(self.lat_us):
            self.lat_us[k] = int(time.time() * 1e6) - int(round(t_s * 1e6))
            self.__dict__["k"] = k + 1
        return self._est.step(s, t_s)

    def __getattr__(self, name):
        return getattr(self._est, name)

    def __setattr__(self, name, value):
        setattr(self._est, name, value)


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _fifo_ok() -> str | None:
    """None if SCHED_FIFO can be set (tested in a child process), else the reason."""
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    return None if r.returncode == 0 else (r.stderr.strip().splitlines() or ["?"])[-1]


def _service_thread(svc, fifo: bool, info: dict) -> None:
    """Runs the service until stopped; puts its thread's CPU % (and, with ``fifo``, what
    enable_realtime reported) into ``info``: RUSAGE_THREAD must be read on the service's own
    thread."""
    from brakesense.io.systemd import enable_realtime

    if fifo:
        info["fifo_problems"] = enable_realtime(50)
    r0 = resource.getrusage(resource.RUSAGE_THREAD)
    w0 = time.perf_counter()
    svc.run()
    w1 = time.perf_counter()
    r1 = resource.getrusage(resource.RUSAGE_THREAD)
    info["cpu_pct"] = 100 * ((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)) / (w1 - w0)


def live_run(d: Data, seconds: float, *, load: bool, fifo: bool, idx: int) -> dict:
    import can

    from brakesense.io.bus import play_frames
    from brakesense.live.loop import LiveService
    from brakesense.service.core import build_estimator

    cyc = {m: 1 for m in d.input_messages()}
    allf = d.frames(max(1, math.ceil(seconds / d.run_s)), cyc)
    frames = [f for f in allf if f.t_us - allf[0].t_us < seconds * 1e6]
    channel = f"bench-live-{idx}"
    cfg = d.cfg.with_(interface="virtual", channel=channel)
    svc_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    tx_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    est = _TimedEstimator(build_estimator(cfg), int(seconds * 1000) + 5000)
    svc = LiveService(cfg, bus=svc_bus, estimator=est, wall_clock_stamps=True)
    info = {}
    busy = None
    if load:
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    rp0 = resource.getrusage(resource.RUSAGE_SELF)
    th = threading.Thread(target=_service_thread, args=(svc, fifo, info), daemon=True)
    th.start()
    time.sleep(0.3)
    w0 = time.perf_counter()
    sent = play_frames(frames, bus=tx_bus, realtime=True)
    wall = time.perf_counter() - w0
    t0 = time.monotonic()
    while svc.received < sent and time.monotonic() - t0 < 3:
        time.sleep(0.01)
    time.sleep(0.05)
    svc.stop()
    th.join(10)
    rp1 = resource.getrusage(resource.RUSAGE_SELF)
    if busy is not None:
        busy.terminate()
        busy.wait()
    rss = _rss_mb()
    for b in (svc_bus, tx_bus):
        b.shutdown()
    lat = est.lat_us[: est.k] / 1e3  # ms
    lat = lat[500:] if len(lat) > 1500 else lat  # skip the first 0.5 s (start-up)
    st = svc.core.stats
    return {
        "load": load,
        "fifo": fifo,
        "sent": sent,
        "received": svc.received,
        "lost": sent - svc.received,
        "ticks": len(lat),
        "p50": float(np.percentile(lat, 50)),
        "p90": float(np.percentile(lat, 90)),
        "p99": float(np.percentile(lat, 99)),
        "max": float(lat.max()),
        "late1ms_per_1e5": float(np.mean(lat > 1.0) * 1e5),
        "late_ticks": st.late_ticks,
        "late_ms": d.cfg.late_ms,
        "lag_max_ms": st.lag_max_us / 1e3,
        "cpu_pct": info.get("cpu_pct", float("nan")),
        "fifo_problems": info.get("fifo_problems"),
        "proc_cpu_pct": 100
        * ((rp1.ru_utime - rp0.ru_utime) + (rp1.ru_stime - rp0.ru_stime))
        / wall,
        "rss_mb": rss,
        "wall": wall,
        "data_s": (frames[-1].t_us - frames[0].t_us) * 1e-6,
        "fps": sent / wall,
    }


def bench_live(d: Data, quick: bool) -> None:
    seconds = 10 if quick else 60
    why = _fifo_ok()
    combos = [(False, False), (True, False)] + (
        [(False, True), (True, True)] if why is None else []
    )
    rows = [live_run(d, seconds, load=ld, fifo=ff, idx=i) for i, (ld, ff) in enumerate(combos)]
    out("## 5. Live loop")
    out()
    out(
        f"`LiveService` on a python-can `virtual` bus, {seconds} s of full synthetic traffic (6 "
        "input messages every 1 ms) sent in real time by `play_frames` from another thread of the "
        "same process (stamped with the wall clock at send). Tick lateness = wall clock when the "
        "tick's `Estimator.step` starts minus the tick's data time (a tick runs when the first "
        "frame after it arrives, so ~1 ms is inherent at 1 ms frame spacing). Competing load: one "
        "busy-looping Python subprocess. CPU %: the service thread's getrusage(RUSAGE_THREAD) "
        "over its wall time; process CPU includes the sender thread. The sender shares the "
        "service's GIL (the virtual bus is in-process), so its own scheduling adds to the "
        "lateness tail."
    )
    out()
    out(
        "| load | SCHED_FIFO | frames sent | received | lost | sent frames/s | lateness p50 ms | "
        "p90 ms | p99 ms | max ms | "
        "ticks late > 1 ms per 1e5 | core late_ticks (> late_ms) | service CPU % | process CPU % | "
        "RSS MB |"
    )
    out("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        out(
            f"| {'busy subprocess' if r['load'] else 'none'} | {'yes' if r['fifo'] else 'no'} | "
            f"{r['sent']} | {r['received']} | {r['lost']} | {r['fps']:.0f} | {r['p50']:.3f} | "
            f"{r['p90']:.3f} | {r['p99']:.3f} | {r['max']:.1f} | {r['late1ms_per_1e5']:.0f} | "
            f"{r['late_ticks']} (late_ms={r['late_ms']}) | {r['cpu_pct']:.0f} | "
            f"{r['proc_cpu_pct']:.0f} | {r['rss_mb']:.0f} |"
        )
    out()
    if why is not None:
        out(f"SCHED_FIFO rows skipped: not permitted here ({why}).")
    elif any(r["fifo_problems"] for r in rows):
        out(f"SCHED_FIFO problems: {[r['fifo_problems'] for r in rows if r['fifo_problems']]}")
    base = rows[0]
    if len(rows) > 1:
        out(
            f"Ratio loaded / unloaded (no FIFO): p99 lateness {rows[1]['p99'] / base['p99']:.2f}x, "
            f"service CPU {rows[1]['cpu_pct'] / base['cpu_pct']:.2f}x."
        )
    lost = sum(r["lost"] for r in rows)
    out(
        f"Frames lost target 0: **{'met' if lost == 0 else 'NOT met'}** ({lost} lost over all "
        "runs)."
    )
    out()
    if lost:
        missed("Live loop lost frames", f"{lost} frames lost", None)


# --- 6. start-up
# ----------------------------------------------------------------------------------------
def _peak_rss_mb(pid: int) -> float | None:
    """A running process's peak resident set so far (Linux ``VmHWM``) [MB]; None elsewhere."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def startup_once(tmp: Path, k: int) -> tuple[float | None, bool, int, str, float | None]:
    sock_path = str(tmp / f"notify{k}.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(sock_path)
    s.settimeout(20)
    env = dict(os.environ, NOTIFY_SOCKET=sock_path, PYTHONUNBUFFERED="1")
    exe = str(Path(sys.executable).parent / "brakesense")
    cmd = [exe, "serve", "--interface", "virtual", "--channel", f"x{k}", "--duration", "1"]
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t_ready = None
    try:
        while True:
            msg = s.recv(4096).decode()
            if "READY=1" in msg:
                t_ready = time.perf_counter() - t0
                break
    except TimeoutError:
        pass
    rss = None
    if t_ready is not None:
        time.sleep(0.3)  # receiving, estimating: what it holds while it runs
        rss = _peak_rss_mb(p.pid)
    log, _ = p.communicate(timeout=30)
    s.close()
    os.unlink(sock_path)
    return t_ready, ("receiving" in log), p.returncode, log, rss


def bench_startup(quick: bool, tmp: Path) -> None:
    n = 3 if quick else 7
    ready = []
    rss = []
    ok = True
    last = ""
    for k in range(n):
        t, seen, rc, log, mb = startup_once(tmp, k)
        last = log
        if t is None or rc != 0:
            ok = False
        else:
            ready.append(t)
        if mb is not None:
            rss.append(mb)
    base = []
    imp = []
    for _ in range(n):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        base.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-c", "import can, cantools, numpy, onnxruntime, mcap"], check=True
        )
        imp.append(time.perf_counter() - t0)
    out("## 6. Start-up")
    out()
    out(
        "`brakesense serve --interface virtual --channel x --duration 1`, process start to "
        "`READY=1` on a "
        '`NOTIFY_SOCKET` datagram socket the benchmark binds (sent right after the "receiving" log '
        f"line), median of {n}:"
    )
    out()
    out("| | median s | min s |")
    out("|---|---:|---:|")
    if ready:
        out(f"| `brakesense serve` to READY | {statistics.median(ready):.2f} | {min(ready):.2f} |")
    out(f"| baseline: `python -c pass` | {statistics.median(base):.3f} | {min(base):.3f} |")
    out(
        "| baseline: `python -c 'import can, cantools, numpy, onnxruntime, mcap'` | "
        f"{statistics.median(imp):.2f} | "
        f"{min(imp):.2f} |"
    )
    if ready:
        out(
            "| ratio serve / imports baseline | "
            f"{statistics.median(ready) / statistics.median(imp):.2f}x | |"
        )
    out()
    out(
        "(`serve` imports python-can without its MF4 support, asammdf, which the baseline's "
        "`import can` loads where the `mdf` extra is installed.)"
    )
    out()
    if rss:
        worst = max(rss)
        out(
            f"`serve` peak RSS 0.3 s after READY (VmHWM): median {statistics.median(rss):.0f} MB, "
            f"max {worst:.0f} MB (target <= 120 MB: {'met' if worst <= 120 else '**NOT met**'})."
        )
        out()
    _report_start_up_heap()
    if not ok:
        out(
            "Some runs did not reach READY or exited non-zero; last "
            f"output:\n\n```\n{last[-1500:]}\n```"
        )
        out()


_HEAP_PROBE = """
import gc, json, time
from brakesense.service.config import load_config
from brakesense.service.core import ServiceCore
import can
core = ServiceCore(load_config())

def full():
    t0 = time.perf_counter()
    gc.collect()
    return time.perf_counter() - t0

gc.collect()
best = min(full() for _ in range(5))
gc.freeze()
frozen = min(full() for _ in range(5))
h = {"objects": gc.get_freeze_count(), "full_ms": best * 1e3, "frozen_ms": frozen * 1e3}
print(json.dumps(h))
"""


def _report_start_up_heap() -> None:
    """What a full collection of the start-up heap costs, and with it frozen (the live loop freezes
    it, `_freeze_start_up_heap`): a fresh process builds the service core as `serve` does."""
    r = subprocess.run(
        [sys.executable, "-c", _HEAP_PROBE], capture_output=True, text=True, check=True, cwd=ROOT
    )
    h = json.loads(r.stdout.strip().splitlines()[-1])
    out(
        f"The start-up heap (a fresh process that built the service core, as `serve` does): "
        f"{h['objects']:,} objects; a full garbage collection of it {h['full_ms']:.1f} ms (best of "
        "5): the loop stalls that long whenever the collector's oldest generation comes due; "
        f"frozen (`gc.freeze()`, as the live loop does when it starts) {h['frozen_ms']:.3f} ms."
    )
    out()


# --- main
# -----------------------------------------------------------------------------------------------
# --- 7. fleet
# -------------------------------------------------------------------------------------------
def bench_fleet(d: Data, quick: bool, tmp: Path) -> None:
    """The same logs on 1 and 2 Ray workers (a fresh local instance each), against replay_file in
    one process."""
    from brakesense.fleet.batch import FleetOptions, run_fleet
    from brakesense.replay.job import ReplayOptions, replay_file

    n = 6 if quick else 20
    logs = tmp / "fleet-logs"
    logs.mkdir()
    files = []
    for k in range(n):  # distinct content (time-shifted): a copy would be found done by its hash
        files.append(_fleet_log(d, logs, k))
    data_s = n * d.run_s
    t_serial, _ = _timed(lambda: [replay_file(str(f), ReplayOptions(out_dir=None)) for f in files])
    runs = {}
    for w in (1, 2):
        t, r = _timed(
            lambda: run_fleet(
                files, FleetOptions(out_dir=tmp / f"fleet-out-{w}", workers=w, progress=False)
            )
        )
        assert r.replayed == n and not r.failed, (r.replayed, r.failed)
        runs[w] = {
            "wall": t,
            "start": r.ray_start_s,
            "tasks": t - r.ray_start_s,
            "events": len(r.events),
        }
    speedup = runs[1]["tasks"] / runs[2]["tasks"]
    per_core_h = lambda wall, cores: data_s / 3600 / (wall / 3600 * cores)  # noqa: E731
    out("## 7. Fleet (Ray)")
    out()
    out(
        f"{n} candump logs, each one {SCENARIO} run ({d.run_s:.1f} s of data, DBC cycle times), "
        f"time-shifted so their contents differ; {data_s / 3600:.3f} h of data. `run_fleet` (what "
        "`brakesense fleet` runs) on a fresh local Ray instance with 1 and with 2 workers, "
        "against `replay_file` on the same files one after the other in this process (no "
        "outputs). Ray's start is timed apart (`ray.init` of a new local instance); the tasks' "
        "time is the rest (submission, replays, results, parts, the two Parquet tables)."
    )
    out()
    out("| run | wall s | Ray start s | tasks s | data h per core-hour (tasks) |")
    out("|---|---:|---:|---:|---:|")
    out(
        f"| replay_file, one process | {t_serial:.1f} | - | {t_serial:.1f} | "
        f"{per_core_h(t_serial, 1):.0f} |"
    )
    for w, r in runs.items():
        out(
            f"| fleet, {w} worker{'s' if w > 1 else ''} | {r['wall']:.1f} | {r['start']:.1f} | "
            f"{r['tasks']:.1f} | {per_core_h(r['tasks'], w):.0f} |"
        )
    out()
    out(
        f"Speed-up 2 workers / 1 worker (tasks): **{speedup:.2f}x** (target >= 1.8x: "
        f"**{'met' if speedup >= 1.8 else 'NOT met'}**); {runs[2]['events']} braking events in the "
        "table. Per core, a fleet worker does "
        f"{per_core_h(runs[1]['tasks'], 1) / per_core_h(t_serial, 1):.2f} of what replay_file does "
        "in one process (the difference: Ray's task overhead, hashing each file, the tables)."
    )
    out()
    if speedup < 1.8:
        missed(
            "Fleet speed-up on 2 workers below 1.8x",
            f"{speedup:.2f}x on {os.cpu_count()} CPUs: the driver, "
            "Ray's raylet and GCS share the two cores with the workers",
            None,
        )


def _fleet_log(d: Data, logs: Path, k: int) -> Path:
    from brakesense.io.logs import write_frames
    from brakesense.sim.traffic import sensor_frames

    path = logs / f"car{k:02d}.log"
    write_frames(path, sensor_frames(d.result, d.cfg, t0_s=1000.0 * k))
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short version: shorter logs and runs")
    ap.add_argument("--only", default="decode,estimator,replay,recording,live,startup,fleet")
    ap.add_argument("--out", type=Path, default=HERE / "RESULTS.md")
    args = ap.parse_args()
    only = set(args.only.split(","))
    m = machine()
    cmd = " ".join([".venv/bin/python", "benchmarks/run.py", *sys.argv[1:]])
    t_start = time.perf_counter()
    out("# brakesense benchmarks")
    out()
    out(f"Command: `{cmd}`  ")
    out(f"Date: {time.strftime('%Y-%m-%d %H:%M:%S %Z')}  ")
    out(
        f"Machine: {m['nproc']} CPUs ({m['cpu']}), Linux {m['kernel']}, Python {m['python']}, "
        f"load average at start {m['load']}  "
    )
    out(
        "The machine is shared (other sessions, possibly a QEMU VM): absolute numbers are noisy, "
        "the ratios against baselines measured in the same run are what count."
    )
    out()
    d = Data()
    with tempfile.TemporaryDirectory(prefix="bsbench-") as td:
        tmp = Path(td)
        steps = [
            ("decode", lambda: bench_decode(d, args.quick)),
            ("estimator", lambda: bench_estimator(d, args.quick)),
            ("replay", lambda: bench_replay(d, args.quick, tmp)),
            ("recording", lambda: bench_recording(d, args.quick, tmp)),
            ("live", lambda: bench_live(d, args.quick)),
            ("startup", lambda: bench_startup(args.quick, tmp)),
            ("fleet", lambda: bench_fleet(d, args.quick, tmp)),
        ]
        for name, fn in steps:
            if name not in only:
                continue
            t0 = time.perf_counter()
            try:
                fn()
            except Exception as exc:  # one failing figure must not lose the others
                import traceback

                out(f"## {name}: FAILED\n\n```\n{traceback.format_exc()[-2000:]}\n```\n")
                print(exc, file=sys.stderr)
            print(f"({name}: {time.perf_counter() - t0:.1f} s)", flush=True)
    out("## Targets missed")
    out()
    if MISSED:
        for block in MISSED:
            out(block)
    else:
        out("None.")
    out()
    out(
        f"Load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; total wall time "
        f"{time.perf_counter() - t_start:.0f} s."
    )
    args.out.write_text("\n".join(LINES) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
