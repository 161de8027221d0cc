"""``brakesense demo``: the whole product on one machine, no hardware.

    brakesense demo [--out DIR] [--scenario fig13_mu_transition_1800kg] [--config FILE] [--realtime]

Simulates a paper scenario on the configuration's car (``--config``; a shipped scenario's masses
scaled by that car's empty mass / 1642 kg), plays its sensor frames (the shipped DBC's) onto an
in-process python-can ``virtual`` bus, runs the live service on that bus (the same
:class:`~.loop.LiveService` as ``serve``, recording MCAP), watches the estimate frames with the
monitor, and writes into DIR (default ``./brakesense-demo``): ``recording/*.mcap`` (open in
Foxglove), ``report.png`` (estimates as decoded from the bus vs the simulator's ground truth),
``report.json`` and ``report.md`` (the metrics), ``traffic.log`` (the input frames, ``candump -L``)
and ``estimates.jsonl`` (every decoded estimate frame).

By default the traffic is sent as fast as the service takes it, stamped with data time, so a 33 s
scenario takes a few seconds; ``--realtime`` paces it by the wall clock (and then the loop's
lateness is measured).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from brakesense.evaluation.metrics import frame_series, score_frames
from brakesense.io.bus import play_frames
from brakesense.io.logs import write_frames
from brakesense.io.recorder import McapRecorder, dbc_attachments
from brakesense.live.loop import LiveService
from brakesense.live.monitor import MonitorState
from brakesense.service.config import load_config
from brakesense.service.core import build_estimator
from brakesense.service.frames import frame_from_message
from brakesense.service.health import BusState
from brakesense.sim.engine import simulate
from brakesense.sim.scenario import load_runs
from brakesense.sim.traffic import sensor_frames
from brakesense.units import WHEELS

log = logging.getLogger("brakesense.demo")
DEFAULT_SCENARIO = "fig13_mu_transition_1800kg"


@dataclass
class DemoResult:
    out_dir: Path
    metrics: dict
    decoded: list = field(default_factory=list)
    recordings: list = field(default_factory=list)
    frames_in: int = 0
    frames_out: int = 0
    summary: str = ""
    sent_frames: list = field(default_factory=list)
    input_frames: list = field(default_factory=list)


def run_demo(
    out_dir: Path,
    scenario: str = DEFAULT_SCENARIO,
    config: str = "c_class_can",
    *,
    realtime: bool = False,
    speed: float = 1.0,
    ann=None,
    friction_model: Path | None = None,
    quiet: bool = True,
    results=None,
    report: bool = True,
    record: bool = True,
) -> DemoResult:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = _demo_config(config, f"brakesense-demo-{os.getpid()}-{id(out_dir):x}", friction_model)
    # a missing or wrong friction model is said now, not after a minute of simulation
    if ann is None:
        build_estimator(cfg)
    run = (results if results is not None else _simulate(scenario, cfg))[0]
    frames = sensor_frames(run, cfg)
    write_frames(out_dir / "traffic.log", frames)
    recorder = _recorder(out_dir, cfg, scenario, realtime) if record else None
    live = _DemoRun(cfg, ann, recorder, realtime)
    wall = live.play(frames, speed, quiet)
    res = DemoResult(
        out_dir,
        {},
        live.decoded,
        list(recorder.files) if recorder else [],
        len(frames),
        len(live.sent),
        live.final_summary(),
        live.sent,
        frames,
    )
    with (out_dir / "estimates.jsonl").open("w") as fh:
        for d in live.decoded:
            fh.write(json.dumps(d.as_dict()) + "\n")
    res.metrics = score_frames(live.decoded, run)
    res.metrics.update(live.figures(scenario, wall, run, len(frames), recorder))
    if report:
        write_report(res, run)
    return res


def _demo_config(config: str, channel: str, friction_model: Path | None):
    extra = {"friction_model": friction_model} if friction_model is not None else {}
    return load_config(config).with_(interface="virtual", channel=channel, **extra)


def _simulate(scenario: str, cfg) -> list:
    """The scenario driven by the configuration's car (a shipped one scaled to its empty mass)."""
    t0 = time.perf_counter()
    vehicle_file = Path(cfg.vehicle.source) if cfg.vehicle.source else None
    log.info("simulating %s (the demo's traffic; progress below)", scenario)
    # a bar on a terminal, lines in a log
    results = simulate(load_runs(scenario, vehicle_file), progress=True)
    log.info(
        "simulated %s: %.1f s of data in %.1f s",
        scenario,
        results[0].t_s[-1],
        time.perf_counter() - t0,
    )
    return results


def _recorder(out_dir: Path, cfg, scenario: str, realtime: bool):
    meta = {"scenario": scenario, "config": cfg.source, "mode": "realtime" if realtime else "fast"}
    return McapRecorder(
        out_dir / "recording", cfg.record, metadata=meta, attachments=dbc_attachments(cfg)
    )


class _DemoRun:
    """The live service, the monitor and the traffic on one in-process virtual bus, each in its
    thread (as three nodes on a real bus)."""

    def __init__(self, cfg, ann, recorder, realtime: bool) -> None:
        import can

        def bus():
            return can.Bus(interface="virtual", channel=cfg.channel, preserve_timestamps=True)

        self.svc_bus, self.mon_bus, self.play_bus = bus(), bus(), bus()
        # faster than real time: rates per second of data
        self.state = MonitorState(cfg, data_time=not realtime)
        self.realtime = realtime
        self.title = (
            "(demo, virtual bus)" if realtime else "(demo, virtual bus, faster than real time)"
        )
        self.mon_bus.set_filters(
            [{"can_id": cid, "can_mask": 0x7FF, "extended": False} for cid in self.state.ids]
        )
        self.decoded: list = []
        self.sent: list = []
        self.errors: list[BaseException] = []
        self.recorder = recorder
        self.svc = LiveService(
            cfg,
            bus=self.svc_bus,
            ann=ann,
            recorder=recorder,
            wall_clock_stamps=realtime,
            on_output=self.sent.append,
        )
        self._mon_stop = threading.Event()

    def _monitor(self) -> None:
        while not self._mon_stop.is_set() or self.mon_bus.queue.qsize():
            msg = self.mon_bus.recv(0.02)
            if msg is not None:
                d = self.state.add(frame_from_message(msg))
                if d is not None:
                    self.decoded.append(d)

    def _guarded(self, fn, *args, **kw) -> None:
        try:
            fn(*args, **kw)
        except BaseException as exc:  # re-raised in the main thread
            self.errors.append(exc)

    def play(self, frames, speed: float, quiet: bool) -> float:
        """Send the frames and wait until the service has taken them; the wall time [s]."""
        if self.recorder is not None:
            self.recorder.start()
        threads = [
            threading.Thread(target=self._monitor, name="demo-monitor", daemon=True),
            threading.Thread(
                target=self._guarded, args=(self.svc.run,), name="demo-service", daemon=True
            ),
        ]
        for t in threads:
            t.start()
        kw = {"bus": self.play_bus, "realtime": self.realtime, "speed": speed}
        t_play = threading.Thread(
            target=self._guarded, args=(play_frames, frames), kwargs=kw, name="demo-traffic"
        )
        t_play.daemon = True
        t_wall = time.monotonic()
        t_play.start()
        try:
            self._wait(t_play, quiet)
            time.sleep(0.05)  # the service finishes the frame it holds
        finally:
            self._stop(threads)
        if self.errors:
            raise self.errors[0]
        return time.monotonic() - t_wall

    def _wait(self, t_play: threading.Thread, quiet: bool) -> None:
        tty = sys.stdout.isatty()
        next_print = time.monotonic() + 1.0
        while t_play.is_alive() or self.svc_bus.queue.qsize():
            t_play.join(0.05)
            if self.errors:
                return
            if not quiet and time.monotonic() >= next_print:
                next_print = time.monotonic() + 1.0
                text = self.state.summary(title=self.title)
                sys.stdout.write(
                    ("\x1b[H\x1b[2J" if tty else "") + text + "\n" + ("" if tty else "\n")
                )
                sys.stdout.flush()

    def _stop(self, threads: list[threading.Thread]) -> None:
        self.svc.stop()
        threads[1].join(30)
        self._mon_stop.set()
        threads[0].join(30)
        if self.recorder is not None:
            self.recorder.stop()
        for b in (self.svc_bus, self.mon_bus, self.play_bus):
            b.shutdown()

    def final_summary(self) -> str:
        """The monitor's last summary; the scenario's traffic has ended, so with no fault of the bus
        or of sending, what the last frames show (INVALID_INPUT, DEGRADED) is the end of the
        input."""
        clean = self.svc.tx_errors == 0 and self.svc.core.bus_state == BusState.ERROR_ACTIVE
        note = ": input stopped (end of the scenario), not a fault" if clean else ""
        return self.state.summary(title=self.title + note)

    def figures(self, scenario: str, wall: float, run, frames_in: int, recorder) -> dict:
        st = self.svc.core.stats
        m = {
            "scenario": scenario,
            "wall_s": round(wall, 2),
            "data_s": round(float(run.t_s[-1]), 3),
            "frames_in": frames_in,
            "frames_out": len(self.sent),
            "crc_errors": self.state.dec.crc_errors,
            "counter_errors": self.state.dec.counter_errors,
            "realtime": self.realtime,
            "late_ticks": st.late_ticks,
            "recorder_dropped": recorder.dropped if recorder else 0,
        }
        # lateness of the loop behind the bus (frame receive stamp -> its ticks done)
        if self.realtime:
            m["lag_max_ms"] = round(st.lag_max_us / 1000.0, 3)
            bins = ("<0.1", "<0.3", "<1", "<3", "<10", "<30", "<100", ">=100")
            m["lag_hist_ms"] = dict(zip(bins, st.lag_hist))
        return m


# --- the report
# -------------------------------------------------------
def write_report(res: DemoResult, run) -> None:
    import matplotlib

    matplotlib.use("Agg")  # before pyplot is imported (by _write_report_figure): no display needed

    _write_report_figure(res, run, res.out_dir / "report.png")
    (res.out_dir / "report.json").write_text(json.dumps(res.metrics, indent=2) + "\n")
    (res.out_dir / "report.md").write_text(_report_markdown(res))


def _write_report_figure(res: DemoResult, run, path: Path) -> None:
    """Drive, mass, friction and brake forces decoded from the bus, each against the run's truth."""
    import matplotlib.pyplot as plt

    decoded = res.decoded
    fig, axes = plt.subplots(4, 2, figsize=(13, 12), sharex=True)
    ts = run.t_s
    ax = axes[0, 0]
    ax.plot(ts, run.truth["vx_mps"] * 3.6, "k", lw=1, label="speed (truth) [km/h]")
    ax.plot(ts, run.sensors["p_master_Pa"] / 1e5, "r", lw=0.8, label="master pressure [bar]")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("drive")
    ax = axes[0, 1]
    t, v = frame_series(decoded, "BS_Mass", ["Mass", "MassValid"])
    ax.plot(ts, run.truth["mass_kg"], "k--", lw=1, label="truth")
    ax.plot(t * 1e-6, v["Mass"], "b", lw=1, label="BS_Mass.Mass")
    ax.set_ylabel("kg")
    ax.set_title("mass")
    ax.legend(fontsize=8)
    t, v = frame_series(decoded, "BS_Mu", [f"Mu_{w}" for w in WHEELS])
    for j, pair in enumerate((("FL", "FR"), ("RL", "RR"))):
        ax = axes[1, j]
        for w, c in zip(pair, ("tab:blue", "tab:orange")):
            i = WHEELS.index(w)
            ax.plot(ts, run.truth["mu"][:, i], "--", color=c, lw=1, label=f"truth {w}")
            ax.plot(t * 1e-6, v[f"Mu_{w}"], color=c, lw=1, label=f"estimate {w}")
        ax.set_ylim(0, 1.1)
        ax.set_title("road friction mu")
        ax.legend(fontsize=7, ncol=2)
    t, v = frame_series(decoded, "BS_BrakeForce", [f"Fx_{w}" for w in WHEELS])
    for i, w in enumerate(WHEELS):
        ax = axes[2 + i // 2, i % 2]
        ax.plot(ts, run.truth["fx_N"][:, i], "k", lw=0.6, label="truth")
        ax.plot(t * 1e-6, v[f"Fx_{w}"], "tab:red", lw=0.8, label="BS_BrakeForce")
        m = res.metrics.get("wheels", {}).get(w, {})
        extra = f" (corr {m['fx_corr']:.3f}, NRMSE {m['fx_nrmse']:.3f})" if "fx_corr" in m else ""
        ax.set_title(f"Fx {w} [N]{extra}", fontsize=9)
        ax.legend(fontsize=7, loc="lower left")
    for ax in axes[-1]:
        ax.set_xlabel("data time [s]")
    fig.suptitle(
        f"brakesense demo: {res.metrics.get('scenario', '')} - estimates decoded from the bus vs "
        "truth"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _report_markdown(res: DemoResult) -> str:
    """``report.md``: the run's frame counts, bus errors, mass and per-wheel scores."""
    lines = [
        f"# brakesense demo: {res.metrics.get('scenario', '')}",
        "",
        f"- {res.metrics['frames_in']} input frames in, {res.metrics['frames_out']} frames out "
        f"({res.metrics['data_s']} s of data in {res.metrics['wall_s']} s, "
        f"{'real time' if res.metrics['realtime'] else 'as fast as possible'})",
        f"- E2E errors seen by the monitor: CRC {res.metrics['crc_errors']}, counter "
        f"{res.metrics['counter_errors']}; late ticks {res.metrics['late_ticks']}; recorder drops "
        f"{res.metrics['recorder_dropped']}",
    ]
    if "mass_error_pct" in res.metrics:
        lines.append(
            f"- mass: {res.metrics['mass_kg']:.1f} kg vs {res.metrics['mass_true_kg']:.1f} kg "
            f"({res.metrics['mass_error_pct']:+.2f} %), valid after "
            f"{res.metrics['mass_valid_after_s']} s"
        )
    lines += [
        "",
        "| wheel | Fx correlation | Fx NRMSE | mu MAE (estimating) |",
        "|---|---|---|---|",
    ]
    for w in WHEELS:
        m = res.metrics.get("wheels", {}).get(w, {})
        lines.append(
            f"| {w} | {m.get('fx_corr', float('nan')):.3f} | {m.get('fx_nrmse', float('nan')):.3f} "
            f"| {m.get('mu_mae', float('nan')):.3f} |"
        )
    lines += [
        "",
        "Recordings: " + ", ".join(str(p.name) for p in res.recordings),
        "",
        "![report](report.png)",
        "",
    ]
    return "\n".join(lines)
