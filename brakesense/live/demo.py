"""``brakesense demo``: the whole product on one machine, no hardware.

    brakesense demo [--out DIR] [--scenario fig13_mu_transition_1800kg] [--config FILE] [--realtime]

Simulates a paper scenario on the configuration's car (``--config``; a shipped scenario's masses
scaled by that car's empty mass / 1642 kg), plays its sensor frames (the shipped DBC's) onto an
in-process python-can ``virtual`` bus, runs the live service on that bus (the same
:class:`~.live.LiveService` as ``serve``, recording MCAP), watches the estimate frames with the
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
    import can

    from brakesense.io.logs import write_frames
    from brakesense.io.recorder import McapRecorder, dbc_attachments
    from brakesense.live.loop import LiveService
    from brakesense.live.monitor import MonitorState
    from brakesense.service.config import load_config
    from brakesense.service.frames import frame_from_message
    from brakesense.sim.traffic import play_on_bus, sensor_frames

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    channel = f"brakesense-demo-{os.getpid()}-{id(out_dir):x}"
    cfg = load_config(config)
    cfg = cfg.with_(
        interface="virtual",
        channel=channel,
        **({"friction_model": friction_model} if friction_model is not None else {}),
    )
    if (
        ann is None
    ):  # a missing or wrong friction model is said now, not after a minute of simulation
        from brakesense.service.core import build_estimator

        build_estimator(cfg)
    if results is None:
        from brakesense.sim.engine import simulate
        from brakesense.sim.scenario import load_runs

        t0 = time.perf_counter()
        # the configuration's car drives the scenario (a shipped one scaled to its empty mass)
        vehicle_file = Path(cfg.vehicle.source) if cfg.vehicle.source else None
        log.info("simulating %s (the demo's traffic; progress below)", scenario)
        results = simulate(
            load_runs(scenario, vehicle_file), progress=True
        )  # a bar on a terminal, lines in a log
        log.info(
            "simulated %s: %.1f s of data in %.1f s",
            scenario,
            results[0].t_s[-1],
            time.perf_counter() - t0,
        )
    run = results[0]
    frames = sensor_frames(run, cfg)
    write_frames(out_dir / "traffic.log", frames)

    recorder = (
        McapRecorder(
            out_dir / "recording",
            cfg.record,
            metadata={
                "scenario": scenario,
                "config": cfg.source,
                "mode": "realtime" if realtime else "fast",
            },
            attachments=dbc_attachments(cfg),
        )
        if record
        else None
    )
    svc_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    mon_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    play_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    state = MonitorState(
        cfg, data_time=not realtime
    )  # faster than real time: rates per second of data
    title = "(demo, virtual bus)" if realtime else "(demo, virtual bus, faster than real time)"
    mon_bus.set_filters(
        [{"can_id": cid, "can_mask": 0x7FF, "extended": False} for cid in state.ids]
    )
    decoded = []
    sent = []
    errors: list[BaseException] = []
    svc = LiveService(
        cfg,
        bus=svc_bus,
        ann=ann,
        recorder=recorder,
        wall_clock_stamps=realtime,
        on_output=sent.append,
    )
    if recorder is not None:
        recorder.start()
    mon_stop = threading.Event()

    def monitor():
        while not mon_stop.is_set() or mon_bus.queue.qsize():
            msg = mon_bus.recv(0.02)
            if msg is not None:
                d = state.add(frame_from_message(msg))
                if d is not None:
                    decoded.append(d)

    def service():
        try:
            svc.run()
        except BaseException as exc:  # re-raised in the main thread
            errors.append(exc)

    def player():
        try:
            play_on_bus(run, bus=play_bus, frames=frames, realtime=realtime, speed=speed)
        except BaseException as exc:  #
            errors.append(exc)

    threads = [
        threading.Thread(target=monitor, name="demo-monitor", daemon=True),
        threading.Thread(target=service, name="demo-service", daemon=True),
    ]
    for t in threads:
        t.start()
    t_play = threading.Thread(target=player, name="demo-traffic", daemon=True)
    t_wall = time.monotonic()
    t_play.start()
    tty = sys.stdout.isatty()
    next_print = time.monotonic() + 1.0
    try:
        while t_play.is_alive() or svc_bus.queue.qsize():
            t_play.join(0.05)
            if errors:
                break
            if not quiet and time.monotonic() >= next_print:
                next_print = time.monotonic() + 1.0
                text = state.summary(title=title)
                sys.stdout.write(
                    ("\x1b[H\x1b[2J" if tty else "") + text + "\n" + ("" if tty else "\n")
                )
                sys.stdout.flush()
        time.sleep(0.05)  # the service finishes the frame it holds
    finally:
        svc.stop()
        threads[1].join(30)
        mon_stop.set()
        threads[0].join(30)
        if recorder is not None:
            recorder.stop()
        for b in (svc_bus, mon_bus, play_bus):
            b.shutdown()
    if errors:
        raise errors[0]
    wall = time.monotonic() - t_wall
    # the scenario's traffic has ended: the last frames say INVALID_INPUT / DEGRADED because the
    # inputs stopped
    from brakesense.service.health import BusState

    # no fault of the bus or of sending: what the last frames show (INVALID_INPUT, DEGRADED) is the
    # end of the input
    clean = svc.tx_errors == 0 and svc.core.bus_state == BusState.ERROR_ACTIVE
    summary = state.summary(
        title=title + (": input stopped (end of the scenario), not a fault" if clean else "")
    )
    res = DemoResult(
        out_dir,
        {},
        decoded,
        list(recorder.files) if recorder else [],
        len(frames),
        len(sent),
        summary,
        sent,
        frames,
    )
    with (out_dir / "estimates.jsonl").open("w") as fh:
        for d in decoded:
            fh.write(json.dumps(d.as_dict()) + "\n")
    res.metrics = score_frames(decoded, run)
    res.metrics.update(
        scenario=scenario,
        wall_s=round(wall, 2),
        data_s=round(float(run.t_s[-1]), 3),
        frames_in=len(frames),
        frames_out=len(sent),
        crc_errors=state.dec.crc_errors,
        counter_errors=state.dec.counter_errors,
        realtime=realtime,
        late_ticks=svc.core.stats.late_ticks,
        recorder_dropped=recorder.dropped if recorder else 0,
    )
    if realtime:  # lateness of the loop behind the bus (frame receive stamp -> its ticks done)
        st = svc.core.stats
        m = res.metrics
        m["lag_max_ms"] = round(st.lag_max_us / 1000.0, 3)
        m["lag_hist_ms"] = dict(
            zip(("<0.1", "<0.3", "<1", "<3", "<10", "<30", "<100", ">=100"), st.lag_hist)
        )
    if report:
        write_report(res, run)
    return res


# --- evaluation against the simulator's truth
# -------------------------------------------------------
def write_report(res: DemoResult, run) -> None:
    import matplotlib

    matplotlib.use("Agg")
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
    fig.savefig(res.out_dir / "report.png", dpi=90)
    plt.close(fig)
    (res.out_dir / "report.json").write_text(json.dumps(res.metrics, indent=2) + "\n")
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
    (res.out_dir / "report.md").write_text("\n".join(lines))
