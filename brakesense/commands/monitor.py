"""``brakesense monitor``: brakesense's estimate frames, decoded live (mass, mu, forces, validity,
health)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Callable

from brakesense.io.bus import add_bus_arguments, choose_bus, cli_bus_kwargs, open_bus
from brakesense.live.monitor import MonitorState, log
from brakesense.service.config import load_config
from brakesense.service.frames import frame_from_message


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        default="c_class_can",
        help="service configuration (output IDs), default c_class_can",
    )

    add_bus_arguments(p)
    p.add_argument("--json", action="store_true", help="stream decoded frames as JSON lines")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--interval", type=float, default=1.0, help="summary refresh period [s]")


def _stop_on_signals(stop: threading.Event) -> Callable[[], None]:
    """SIGTERM (how scripts, systemd and tests stop it) and SIGINT (Ctrl-C) end the monitor cleanly:
    exit 0 with the final summary. A SIGINT that was ignored when the monitor started (a background
    job of a non-interactive shell) stays ignored, as the shell intends. Returns the function that
    restores the previous handlers; a no-op off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    sigs = [signal.SIGTERM] + (
        [signal.SIGINT] if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN else []
    )
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in sigs}

    def restore() -> None:
        for s, h in old.items():
            # None: a handler installed from C
            signal.signal(s, h if h is not None else signal.SIG_DFL)

    return restore


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    choice = choose_bus(
        args.interface,
        args.channel,
        cfg.interface if cfg.interface_named else None,
        cfg.channel if cfg.channel_named else None,
        {**dict(cfg.bus_kwargs), **cli_bus_kwargs(args)},
    )
    interface, channel = choice.interface, choice.channel
    state = MonitorState(cfg)
    mask = 0x1FFFFFFF if cfg.output.extended_ids else 0x7FF
    filters = [
        {"can_id": cid, "can_mask": mask, "extended": cfg.output.extended_ids} for cid in state.ids
    ]
    bus = open_bus(interface, channel, can_filters=filters, **dict(choice.kwargs))
    stop = threading.Event()
    restore = _stop_on_signals(stop)
    # the line a script waits for before it starts traffic (serve's counterpart: "receiving ...")
    log.info("monitor ready: listening on %s:%s for %d IDs", interface, channel, len(state.ids))
    t0 = time.monotonic()
    next_print = t0 + args.interval
    tty = sys.stdout.isatty()
    try:
        while not stop.is_set() and (
            args.duration is None or time.monotonic() - t0 < args.duration
        ):
            msg = bus.recv(0.05)
            now = time.monotonic()
            if msg is not None:
                d = state.add(frame_from_message(msg), now)
                if d is not None and args.json:
                    sys.stdout.write(json.dumps(d.as_dict()) + "\n")
                    sys.stdout.flush()
            if not args.json and now >= next_print:
                next_print = now + args.interval
                text = state.summary(now, f"{interface}:{channel}")
                sys.stdout.write(
                    ("\x1b[H\x1b[2J" if tty else "") + text + "\n" + ("" if tty else "\n")
                )
                sys.stdout.flush()
    except KeyboardInterrupt:
        pass
    finally:
        restore()
        bus.shutdown()
    if not args.json:
        print(state.summary(time.monotonic(), f"{interface}:{channel}"))
    return 0
