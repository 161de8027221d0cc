"""brakesense benchmark suite: every figure next to a baseline measured in the same run, written to RESULTS.md.

    .venv/bin/python benchmarks/run.py [--quick] [--only decode,estimator,replay,recording,live,startup]

Figures (issue 7): decode (service codec vs cantools), estimation step (p50/p99 per tick, allocation per tick),
replay (data seconds per wall second, candump and MCAP, vs python-can LogReader + cantools), recording (MCAP
throughput), live loop on a python-can virtual bus (tick lateness, frames lost, CPU, RSS; with/without a
competing CPU load and SCHED_FIFO), start-up (``brakesense serve`` to READY). Not part of the test suite.
The machines are noisy and shared: only the ratios against the same-run baselines are meaningful.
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
    MISSED.append(f"### {title}\n\n{why}\n" + (f"\ncProfile, top entries by own time:\n\n```\n{prof}\n```\n" if prof else ""))


def machine() -> dict:
    model = "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"nproc": os.cpu_count(), "cpu": model, "python": platform.python_version(),
            "load": " ".join(f"{x:.2f}" for x in os.getloadavg()), "kernel": platform.release()}


# --- data -----------------------------------------------------------------------------------------------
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
        print(f"(simulated {SCENARIO}: {len(self.results)} run(s), {self.run_s:.1f} s, "
              f"{time.perf_counter() - t0:.1f} s wall)", flush=True)
        self._frames = {}

    def frames(self, copies: int = 1, cycles_ms: dict | None = None):
        """Sensor frames of ``copies`` time-shifted copies of the run, back to back (no gap: continuous data)."""
        from brakesense.sim.traffic import sensor_frames

        key = (copies, tuple(sorted((cycles_ms or {}).items())))
        if key not in self._frames:
            fr = []
            for k in range(copies):
                fr += sensor_frames(self.result, self.cfg, cycles_ms=cycles_ms, t0_s=k * (self.run_s + 0.001))
            self._frames[key] = fr
        return self._frames[key]

    def input_messages(self) -> list[str]:
        return sorted({spec.message for spec in self.cfg.inputs.values()})


# --- 1. decode ------------------------------------------------------------------------------------------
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
    out(f"{len(data)} sensor frames of one simulated {SCENARIO} run ({d.run_s:.0f} s, 6 messages at their DBC "
        f"cycle times), all signals of each message, best of {reps}.")
    out()
    out("| decoder | frames/s |")
    out("|---|---:|")
    out(f"| service codec `FrameDecoder.decode` | {fs:,.0f} |")
    out(f"| baseline: cantools `Database.decode_message` | {fr:,.0f} |")
    out(f"| **ratio** | **{ratio:.1f}x** (target >= 3x: {'met' if ratio >= 3 else 'NOT met'}) |")
    out()
    out(f"Values equal to cantools (`decode_choices=False`) on {len(data) - bad}/{len(data)} frames.")
    out()
    if ratio < 3:
        missed("Decode below 3x cantools", f"ratio {ratio:.1f}x", profile_text(svc))


# --- 2. estimation step ---------------------------------------------------------------------------------
def bench_estimator(d: Data, quick: bool) -> None:
    import bench_estimator as be

    from brakesense.estimation import DEFAULT_MODEL_PATH, Estimator
    from brakesense.vehicle import VehicleParams

    ticks = 20000 if quick else 60000
    p = VehicleParams()
    model = DEFAULT_MODEL_PATH if DEFAULT_MODEL_PATH.is_file() else None
    tmp = None
    if model is None:
        sys.path.insert(0, str(ROOT / "tests"))
        from test_friction import make_friction_onnx, random_weights

        tmp = tempfile.TemporaryDirectory()
        model = Path(make_friction_onnx(Path(tmp.name) / "friction_random.onnx", random_weights(0)))
    est = Estimator(p, model_path=model)
    samples = be.synthetic_samples(ticks, p, np.random.default_rng(0))
    gc.collect()
    gc.freeze()

    pe, pb, t_ns, ann, _modes = be.time_steps(est, samples, 2 if quick else 3)
    te_us = t_ns / 1e3
    # allocation per tick: tracemalloc peak above the level before the step (transient bytes), and the
    # net change of live blocks over the run (sys.getallocatedblocks), on a separate pass (tracemalloc is slow)
    est.reset()
    n_alloc = min(ticks, 5000)
    for s in samples[:500]:
        est.step(s)
    gc.collect()
    blocks0 = sys.getallocatedblocks()
    for s in samples[500:500 + n_alloc]:
        est.step(s)
    gc.collect()
    blocks_net = (sys.getallocatedblocks() - blocks0) / n_alloc
    tracemalloc.start()
    transient = []
    for s in samples[500 + n_alloc:500 + 2 * n_alloc] or samples[:n_alloc]:
        cur0, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        est.step(s)
        _, peak = tracemalloc.get_traced_memory()
        transient.append(peak - cur0)
    tracemalloc.stop()
    gc.unfreeze()
    tr = np.array(transient)
    out("## 2. Estimation step")
    out()
    out(f"`Estimator.step` (4 wheels, shipped ONNX friction ANN, every 20 ms window during braking) on "
        f"{ticks} synthetic 1 kHz ticks (benchmarks/bench_estimator.py's drive), best of runs by p99, "
        f"{100 * ann.mean():.1f} % of ticks run the ANN.")
    out()
    out("| | p50 us | p99 us | max us |")
    out("|---|---:|---:|---:|")
    out(f"| `Estimator.step` | {pe[0]:.2f} | {pe[1]:.2f} | {pe[2]:.1f} |")
    out(f"| baseline: attribute read + multiply | {pb[0]:.2f} | {pb[1]:.2f} | {pb[2]:.1f} |")
    out(f"| ratio | {pe[0] / pb[0]:.0f}x | {pe[1] / pb[1]:.0f}x | |")
    out()
    out(f"p99 target <= 50 us: **{'met' if pe[1] <= 50 else 'NOT met'}** ({pe[1]:.1f} us).")
    out()
    wa, na = te_us[ann], te_us[~ann]
    split = (f"Split: ticks without ANN p50 {np.percentile(na, 50):.1f} / p99 {np.percentile(na, 99):.1f} us; "
             f"ticks with ANN ({ann.sum()}) p50 {np.percentile(wa, 50):.1f} / p99 {np.percentile(wa, 99):.1f} us; "
             f"ticks above 50 us: {np.mean(te_us > 50) * 100:.2f} % ({np.sum((te_us > 50) & ann)} of them ANN ticks).")
    out(split)
    out()
    out(f"Allocation per tick (tracemalloc, {len(tr)} ticks): transient peak mean {tr.mean():.0f} B, p99 "
        f"{np.percentile(tr, 99):.0f} B, max {tr.max()} B; net live blocks "
        f"{blocks_net:+.3f} per tick over {n_alloc} ticks (sys.getallocatedblocks, ~0 = no leak).")
    out()
    if pe[1] > 50:
        missed("Estimation step p99 above 50 us", f"p99 {pe[1]:.1f} us. {split} On a loaded 2-CPU machine "
               f"the tail also holds preemptions (max {pe[2]:.0f} us vs the trivial baseline's max "
               f"{pb[2]:.0f} us).",
               profile_text(lambda: [est.step(s) for s in samples[:5000]]))
    if tmp is not None:
        tmp.cleanup()


# --- 3. replay ------------------------------------------------------------------------------------------
def bench_replay(d: Data, quick: bool, tmp: Path) -> list:
    import can

    from brakesense.replay.job import ReplayOptions, replay_file
    from brakesense.service.frames import candump_line
    from brakesense.service.recorder import write_frames

    copies = max(1, round((120 if quick else 600) / d.run_s))
    frames = d.frames(copies)
    data_s = (frames[-1].t_us - frames[0].t_us) * 1e-6
    log = tmp / "replay.log"
    with log.open("w") as fh:
        for f in frames:
            fh.write(candump_line(f, "can0") + "\n")
    mcap = tmp / "replay.mcap"
    write_frames(mcap, frames, metadata={"source": "benchmarks/run.py"})
    db = d.db

    def base_candump():
        n = 0
        for msg in can.LogReader(str(log)):
            db.decode_message(msg.arbitration_id, msg.data)
            n += 1
        return n

    def base_mcap():
        from mcap.reader import make_reader

        n = 0
        with open(mcap, "rb") as fh:
            for _schema, _ch, m in make_reader(fh).iter_messages(topics=["/can/rx"]):
                j = json.loads(m.data)
                db.decode_message(j["id"], bytes.fromhex(j["data"]))
                n += 1
        return n

    def timed(fn):
        t0 = time.perf_counter()
        r = fn()
        return time.perf_counter() - t0, r

    rows = []
    res = {}
    for name, path, base in (("candump", log, base_candump), ("MCAP", mcap, base_mcap)):
        tb, nb = timed(base)
        t1, s1 = timed(lambda: replay_file(str(path), ReplayOptions(out_dir=str(tmp / f"o1{name}"), mcap=False,
                                                                    csv=False)))
        t2, s2 = timed(lambda: replay_file(str(path), ReplayOptions(out_dir=str(tmp / f"o2{name}"), mcap=True,
                                                                    csv=False)))
        res[name] = (tb, t1, t2, s1, s2)
        rows.append((name, data_s / tb, data_s / t1, data_s / t2, tb / t1, tb / t2, s1.frames_in, nb, s2))
    out("## 3. Replay")
    out()
    out(f"{copies} back-to-back copies of {SCENARIO}: {data_s:.0f} s of data, {len(frames)} frames "
        f"({len(frames) / data_s:.0f} frames/s of data), as a candump -L log ({log.stat().st_size / 1e6:.1f} MB) "
        f"and an MCAP ({mcap.stat().st_size / 1e6:.1f} MB). Wall time includes opening, estimation of every 1 ms "
        f"tick, output frames and the summary (`replay_file`). Data seconds per wall second (x real time):")
    out()
    out("| input | baseline: read + cantools decode | replay_file mcap=False | replay_file mcap=True | "
        "ratio mcap=False / baseline | ratio mcap=True / baseline |")
    out("|---|---:|---:|---:|---:|---:|")
    for name, rb, r1, r2, q1, q2, n1, nb, _ in rows:
        out(f"| {name} | {rb:.0f}x | {r1:.0f}x | {r2:.0f}x | {q1:.2f} | {q2:.2f} |")
    out()
    out("Baselines: candump: python-can `can.LogReader` + cantools `decode_message` of every frame; MCAP: "
        "`mcap.reader.make_reader().iter_messages` + `json.loads` + cantools `decode_message` (python-can has no "
        "MCAP reader). No estimation in the baselines.")
    out(f"Frames read: replay {rows[0][6]} / baseline {rows[0][7]} (candump), {rows[1][6]} / {rows[1][7]} (MCAP).")
    out()
    worst = min(min(r[4], r[5]) for r in rows)
    out(f"Target (full replay no slower than the baseline): **{'met' if worst >= 1 else 'NOT met'}** "
        f"(worst ratio {worst:.2f}); stretch 2x: {'met' if worst >= 2 else 'not met'}.")
    out()
    ticks_per_s = 1000 // d.cfg.tick_ms
    out(f"Why the ratio is far below 1: per second of data the baseline decodes {len(frames) / data_s:.0f} frames, "
        f"while replay decodes the same frames *and* runs {ticks_per_s} estimator ticks (1 ms grid, "
        f"see section 2 for the per-tick cost) plus output encoding; with mcap=True it also JSON-encodes "
        f"every input, estimate and frame record.")
    out()
    if worst < 1:
        name = min(rows, key=lambda r: min(r[4], r[5]))[0]
        path = log if name == "candump" else mcap
        for mc in (False, True):
            missed(f"Replay ({name}, mcap={mc}) slower than the baseline",
                   f"ratio {min(rows, key=lambda r: min(r[4], r[5]))[4 if not mc else 5]:.2f} "
                   f"(replay {'without' if not mc else 'with'} MCAP output vs read + decode only)",
                   profile_text(lambda: replay_file(str(path), ReplayOptions(out_dir=str(tmp / "prof"), mcap=mc,
                                                                             csv=False))))
    return frames


# --- 4. recording ---------------------------------------------------------------------------------------
class _Collect:
    dropped = 0
    state = 1

    def __init__(self) -> None:
        self.recs = []
        self.put = self.recs.append


def bench_recording(d: Data, quick: bool, tmp: Path) -> None:
    from brakesense.service.core import ServiceCore
    from brakesense.service.recorder import McapRecorder, _File, _to_json

    seconds = 20 if quick else 60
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

    def sync_file():
        fh = _File(tmp / "rec_sync.mcap", 64 * 1024, {"bench": "1"})
        for r in recs:
            fh.write(*_to_json(r))
        fh.close()

    def json_only():
        dumps = json.dumps
        for r in recs:
            dumps(_to_json(r)[2]).encode()

    t0 = time.perf_counter()
    json_only()
    tj = time.perf_counter() - t0
    t0 = time.perf_counter()
    sync_file()
    tf = time.perf_counter() - t0
    size = (tmp / "rec_sync.mcap").stat().st_size
    # the threaded recorder: put everything (queue large enough), then stop() drains and finishes the file
    from dataclasses import replace

    rcfg = replace(d.cfg.record, queue_size=max(len(recs) + 10, 1000))
    rec = McapRecorder(tmp / "rec_thr", rcfg)
    t0 = time.perf_counter()
    rec.start()
    for r in recs:
        rec.put(r)
    rec.stop(timeout=300)
    tt = time.perf_counter() - t0
    need = len(recs) / data_s
    out("## 4. Recording")
    out()
    out(f"The records the service core produces for {data_s:.0f} s of full traffic (6 input messages every 1 ms, "
        f"~{len(frames) / data_s:.0f} frames/s): {len(recs)} records ({', '.join(f'{k} {v}' for k, v in kinds.items())}), "
        f"i.e. {need:,.0f} records per second of data.")
    out()
    out("| writer | records/s | x real time (records/s needed: " f"{need:,.0f}) |")
    out("|---|---:|---:|")
    out(f"| `_File` (synchronous, as replay writes; JSON + zstd/lz4 MCAP chunks) | {len(recs) / tf:,.0f} | "
        f"{len(recs) / tf / need:.1f}x |")
    out(f"| `McapRecorder` (background thread, put all then stop/drain; dropped {rec.dropped}) | "
        f"{len(recs) / tt:,.0f} | {len(recs) / tt / need:.1f}x |")
    out(f"| baseline: `json.dumps` of the same payloads only (no MCAP) | {len(recs) / tj:,.0f} | "
        f"{len(recs) / tj / need:.1f}x |")
    out(f"| ratio `_File` / json-only | {tj / tf:.2f} | |")
    out()
    out(f"File: {size / 1e6:.2f} MB for {data_s:.0f} s = **{size / data_s / 1e3:.0f} kB per second of data** "
        f"({size / data_s * 3600 / 1e9:.2f} GB per hour); write throughput {size / tf / 1e6:.2f} MB/s of file.")
    out()
    if len(recs) / tf < need:
        missed("Recording slower than real time at full traffic", f"{len(recs) / tf:,.0f} records/s < {need:,.0f}",
               profile_text(sync_file))


# --- 5. live loop ---------------------------------------------------------------------------------------
class _TimedEstimator:
    """Delegates to the real estimator; records wall-clock lateness of every tick (wall - tick data time)."""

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


def live_run(d: Data, seconds: float, *, load: bool, fifo: bool, idx: int) -> dict:
    import can

    from brakesense.service.core import build_estimator
    from brakesense.service.live import LiveService
    from brakesense.service.systemd import enable_realtime
    from brakesense.sim.traffic import play_on_bus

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

    def svc_thread():
        if fifo:
            info["fifo_problems"] = enable_realtime(50)
        r0 = resource.getrusage(resource.RUSAGE_THREAD)
        w0 = time.perf_counter()
        svc.run()
        w1 = time.perf_counter()
        r1 = resource.getrusage(resource.RUSAGE_THREAD)
        info["cpu_pct"] = 100 * ((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)) / (w1 - w0)

    busy = None
    if load:
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    rp0 = resource.getrusage(resource.RUSAGE_SELF)
    th = threading.Thread(target=svc_thread, daemon=True)
    th.start()
    time.sleep(0.3)
    w0 = time.perf_counter()
    sent = play_on_bus(None, bus=tx_bus, frames=frames, realtime=True)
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
    lat = est.lat_us[:est.k] / 1e3  # ms
    lat = lat[500:] if len(lat) > 1500 else lat  # skip the first 0.5 s (start-up)
    st = svc.core.stats
    return {"load": load, "fifo": fifo, "sent": sent, "received": svc.received, "lost": sent - svc.received,
            "ticks": len(lat), "p50": float(np.percentile(lat, 50)), "p90": float(np.percentile(lat, 90)), "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max()), "late1ms_per_1e5": float(np.mean(lat > 1.0) * 1e5),
            "late_ticks": st.late_ticks, "late_ms": d.cfg.late_ms, "lag_max_ms": st.lag_max_us / 1e3,
            "cpu_pct": info.get("cpu_pct", float("nan")), "fifo_problems": info.get("fifo_problems"),
            "proc_cpu_pct": 100 * ((rp1.ru_utime - rp0.ru_utime) + (rp1.ru_stime - rp0.ru_stime)) / wall,
            "rss_mb": rss, "wall": wall, "data_s": (frames[-1].t_us - frames[0].t_us) * 1e-6,
            "fps": sent / wall}


def bench_live(d: Data, quick: bool) -> None:
    seconds = 10 if quick else 60
    why = _fifo_ok()
    combos = [(False, False), (True, False)] + ([(False, True), (True, True)] if why is None else [])
    rows = [live_run(d, seconds, load=ld, fifo=ff, idx=i) for i, (ld, ff) in enumerate(combos)]
    out("## 5. Live loop")
    out()
    out(f"`LiveService` on a python-can `virtual` bus, {seconds} s of full synthetic traffic (6 input messages "
        f"every 1 ms) sent in real time by `play_on_bus` from another thread of the same process (stamped with "
        f"the wall clock at send). Tick lateness = wall clock when the tick's `Estimator.step` starts minus the "
        f"tick's data time (a tick runs when the first frame after it arrives, so ~1 ms is inherent at 1 ms frame "
        f"spacing). Competing load: one busy-looping Python subprocess. CPU %: the service thread's "
        f"getrusage(RUSAGE_THREAD) over its wall time; process CPU includes the sender thread. The sender shares the service's GIL (the virtual bus is in-process), so its own scheduling adds to the lateness tail.")
    out()
    out("| load | SCHED_FIFO | frames sent | received | lost | sent frames/s | lateness p50 ms | p90 ms | p99 ms | max ms | "
        "ticks late > 1 ms per 1e5 | core late_ticks (> late_ms) | service CPU % | process CPU % | RSS MB |")
    out("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        out(f"| {'busy subprocess' if r['load'] else 'none'} | {'yes' if r['fifo'] else 'no'} | {r['sent']} | "
            f"{r['received']} | {r['lost']} | {r['fps']:.0f} | {r['p50']:.3f} | {r['p90']:.3f} | {r['p99']:.3f} | {r['max']:.1f} | "
            f"{r['late1ms_per_1e5']:.0f} | {r['late_ticks']} (late_ms={r['late_ms']}) | {r['cpu_pct']:.0f} | "
            f"{r['proc_cpu_pct']:.0f} | {r['rss_mb']:.0f} |")
    out()
    if why is not None:
        out(f"SCHED_FIFO rows skipped: not permitted here ({why}).")
    elif any(r["fifo_problems"] for r in rows):
        out(f"SCHED_FIFO problems: {[r['fifo_problems'] for r in rows if r['fifo_problems']]}")
    base = rows[0]
    if len(rows) > 1:
        out(f"Ratio loaded / unloaded (no FIFO): p99 lateness {rows[1]['p99'] / base['p99']:.2f}x, "
            f"service CPU {rows[1]['cpu_pct'] / base['cpu_pct']:.2f}x.")
    lost = sum(r["lost"] for r in rows)
    out(f"Frames lost target 0: **{'met' if lost == 0 else 'NOT met'}** ({lost} lost over all runs).")
    out()
    if lost:
        missed("Live loop lost frames", f"{lost} frames lost", None)


# --- 6. start-up ----------------------------------------------------------------------------------------
def startup_once(tmp: Path, k: int) -> tuple[float, float | None]:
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
    except socket.timeout:
        pass
    log, _ = p.communicate(timeout=30)
    s.close()
    os.unlink(sock_path)
    return t_ready, ("receiving" in log), p.returncode, log


def bench_startup(quick: bool, tmp: Path) -> None:
    n = 3 if quick else 7
    ready = []
    ok = True
    last = ""
    for k in range(n):
        t, seen, rc, log = startup_once(tmp, k)
        last = log
        if t is None or rc != 0:
            ok = False
        else:
            ready.append(t)
    base = []
    imp = []
    for _ in range(n):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        base.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import can, cantools, numpy, onnxruntime, mcap"], check=True)
        imp.append(time.perf_counter() - t0)
    out("## 6. Start-up")
    out()
    out(f"`brakesense serve --interface virtual --channel x --duration 1`, process start to `READY=1` on a "
        f"`NOTIFY_SOCKET` datagram socket the benchmark binds (sent right after the \"receiving\" log line), "
        f"median of {n}:")
    out()
    out("| | median s | min s |")
    out("|---|---:|---:|")
    if ready:
        out(f"| `brakesense serve` to READY | {statistics.median(ready):.2f} | {min(ready):.2f} |")
    out(f"| baseline: `python -c pass` | {statistics.median(base):.3f} | {min(base):.3f} |")
    out(f"| baseline: `python -c 'import can, cantools, numpy, onnxruntime, mcap'` | {statistics.median(imp):.2f} | "
        f"{min(imp):.2f} |")
    if ready:
        out(f"| ratio serve / imports baseline | {statistics.median(ready) / statistics.median(imp):.2f}x | |")
    out()
    if not ok:
        out(f"Some runs did not reach READY or exited non-zero; last output:\n\n```\n{last[-1500:]}\n```")
        out()


# --- main -----------------------------------------------------------------------------------------------
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short version (~4 min)")
    ap.add_argument("--only", default="decode,estimator,replay,recording,live,startup")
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
    out(f"Machine: {m['nproc']} CPUs ({m['cpu']}), Linux {m['kernel']}, Python {m['python']}, "
        f"load average at start {m['load']}  ")
    out("The machine is shared (other sessions, possibly a QEMU VM): absolute numbers are noisy, the ratios "
        "against baselines measured in the same run are what count.")
    out()
    d = Data()
    with tempfile.TemporaryDirectory(prefix="bsbench-") as td:
        tmp = Path(td)
        steps = [("decode", lambda: bench_decode(d, args.quick)), ("estimator", lambda: bench_estimator(d, args.quick)),
                 ("replay", lambda: bench_replay(d, args.quick, tmp)),
                 ("recording", lambda: bench_recording(d, args.quick, tmp)),
                 ("live", lambda: bench_live(d, args.quick)), ("startup", lambda: bench_startup(args.quick, tmp))]
        for name, fn in steps:
            if name not in only:
                continue
            t0 = time.perf_counter()
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - one failing figure must not lose the others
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
    out(f"Load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; total wall time "
        f"{time.perf_counter() - t_start:.0f} s.")
    args.out.write_text("\n".join(LINES) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
