"""``brakesense serve``: the live CAN estimation service.

    brakesense serve [--config FILE] [-i socketcan] [-c can0] [-b BITRATE] [--fd] [--data-bitrate N]
                     [--bus-kwargs KEY=VALUE ...] [--record DIR] [--realtime] [--listen-only]
                     [--wait] [--foxglove [HOST:]PORT]

Exits 0 on SIGTERM/SIGINT (clean stop: last status frame, recording finished) and 2 on a
configuration error or a missing CAN interface (one line on stderr, no traceback). With ``--wait``,
or when run by systemd (``NOTIFY_SOCKET`` set), a missing interface is waited for with exponential
backoff instead (``STATUS=`` says so). Once running, bus faults (interface lost, bus-off, send
buffer full) and recording faults (disk full) never end the service: it reports them and resumes
(``docs/failure-modes.md``).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from dataclasses import replace
from pathlib import Path

from brakesense.errors import ConfigError
from brakesense.io.bus import add_bus_arguments, choose_bus, cli_bus_kwargs
from brakesense.io.foxglove_live import FoxgloveLive, parse_address
from brakesense.io.recorder import McapRecorder, dbc_attachments
from brakesense.live.loop import LiveService
from brakesense.service.config import load_config

log = logging.getLogger("brakesense.serve")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        default="c_class_can",
        help="service configuration TOML, or a shipped name (default: c_class_can)",
    )
    add_bus_arguments(p)
    p.add_argument("--record", type=Path, metavar="DIR", help="record MCAP files into DIR")
    p.add_argument(
        "--realtime", action="store_true", help="run the loop with SCHED_FIFO (needs CAP_SYS_NICE)"
    )
    p.add_argument(
        "--rt-priority", type=int, default=50, help="SCHED_FIFO priority with --realtime (1-99)"
    )
    p.add_argument(
        "--friction-model", type=Path, help="friction ONNX model (overrides the configuration)"
    )
    p.add_argument("--listen-only", action="store_true", help="estimate and record, never transmit")
    p.add_argument(
        "--wait",
        action="store_true",
        help="wait for a missing CAN interface (exponential backoff) instead of failing; the "
        "default under systemd (NOTIFY_SOCKET set)",
    )
    p.add_argument(
        "--foxglove",
        metavar="[HOST:]PORT",
        help="stream estimates, inputs and health live over the Foxglove WebSocket protocol (e.g. "
        "8765 for this machine, 0.0.0.0:8765 for every interface; needs the foxglove extra)",
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds (tests)")


def build_service(args, *, bus=None, ann=None, wall_clock_stamps: bool = True):
    """Configuration, estimator, recorder and bus from the command line (errors: ConfigError)."""
    cfg = load_config(args.config)
    changes = {}
    choice = choose_bus(
        args.interface,
        args.channel,
        cfg.interface if cfg.interface_named else None,
        cfg.channel if cfg.channel_named else None,
        {**dict(cfg.bus_kwargs), **cli_bus_kwargs(args)},
    )
    changes.update(interface=choice.interface, channel=choice.channel, bus_kwargs=choice.kwargs)
    log.debug("CAN bus %s:%s (from the %s)", choice.interface, choice.channel, choice.source)
    if args.friction_model:
        changes["friction_model"] = args.friction_model
    if getattr(args, "listen_only", False):
        changes["output"] = replace(cfg.output, enabled=False)
    if changes:
        cfg = cfg.with_(**changes)
    if not 1 <= args.rt_priority <= 99:
        raise ConfigError(f"--rt-priority {args.rt_priority}: use 1..99")
    record_dir = args.record or cfg.record.dir
    recorder = None
    if record_dir is not None:
        recorder = McapRecorder(
            record_dir,
            cfg.record,
            metadata={
                "config": cfg.source,
                "vehicle": cfg.vehicle.name,
                "dbc": str(cfg.dbc_path),
                "interface": f"{cfg.interface}:{cfg.channel}",
                "tick_ms": cfg.tick_ms,
                "cycle_ms": cfg.output.cycle_ms,
            },
            attachments=dbc_attachments(cfg),
        )
    wait = bool(getattr(args, "wait", False) or os.environ.get("NOTIFY_SOCKET"))
    fx = None
    if getattr(args, "foxglove", None):
        host, port = parse_address(args.foxglove)
        fx = FoxgloveLive(host, port, every_ms=cfg.output.cycle_ms, tick_us=cfg.tick_ms * 1000)
    svc = LiveService(
        cfg,
        bus=bus,
        ann=ann,
        recorder=recorder,
        realtime=args.realtime,
        rt_priority=args.rt_priority,
        wall_clock_stamps=wall_clock_stamps,
        wait_for_bus=wait,
        listen_only=bool(getattr(args, "listen_only", False)) or None,
        foxglove=fx,
    )
    return svc


def import_python_can_without_mdf() -> bool:
    """Import python-can with its MF4 support off for the rest of this process; True if this call
    did. python-can imports asammdf for MF4 where it is installed (extra ``mdf``), and asammdf
    imports pandas and sympy: ~0.9 s of start-up and ~130 MB of a daemon that never reads or writes
    MF4 (``benchmarks/run.py --only startup``: READY 0.45 s, 85 MB peak; READY 1.38 s before).
    python-can then keeps MF4 off (brakesense's MF4 reader and writer say so, naming the fix);
    asammdf itself stays importable. Nothing to do where python-can (or asammdf) is already
    imported."""
    if "can" in sys.modules or "asammdf" in sys.modules:
        return False
    sys.modules["asammdf"] = None  # type: ignore[assignment]  # import raises ImportError
    try:
        import can  # noqa: F401
    finally:
        sys.modules.pop("asammdf", None)
    return True


def run(args: argparse.Namespace) -> int:
    # before anything imports python-can (cantools does, for the DBC)
    import_python_can_without_mdf()
    svc = build_service(args)
    if svc.recorder is not None:
        svc.recorder.start()

    def _stop(signum, _frame):
        log.info("signal %d: stopping", signum)
        svc.stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return svc.run(max_s=args.duration)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if svc.foxglove is not None:
            svc.foxglove.stop()
        if svc.recorder is not None:
            svc.recorder.stop()
            for p in svc.recorder.files:
                log.info("recording: %s", p)
