"""The live loop: receive -> :class:`~.core.ServiceCore` -> send, plus recorder, systemd and diagnostics.

One thread does everything on the frame path: ``bus.recv`` (kernel-side filters for the input IDs), the
core (decode, catch-up ticks, estimator, output encoding) and ``bus.send``. Once a second it pings the
systemd watchdog, updates ``STATUS=`` and hands a diagnostics record to the recorder. The recorder is the
only other thread and does all formatting and disk I/O. When the bus is silent for longer than
``silence_timeout_ms``, data time follows the wall clock from the last frame (``Advance``, recorded, so a
replay of the recording still gives the same output frames). Both need frames stamped with the wall clock
(SocketCAN, udp_multicast, a virtual bus without preserved stamps); frames carrying their own data time are
detected on the first frame and then drive the ticks alone.
"""

from __future__ import annotations

import logging
import sys
import threading
import time

from brakesense.service.core import ServiceCore
from brakesense.service.frames import Frame, frame_from_message, frame_to_message
from brakesense.service.systemd import Notifier, enable_realtime

log = logging.getLogger("brakesense.serve")


def can_filters(core: ServiceCore) -> list[dict]:
    return [{"can_id": cid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext}
            for cid, ext in core.input_ids]


class LiveService:
    """Run a :class:`ServiceCore` on a python-can bus until ``stop`` is set (or SIGTERM via the CLI).

    ``bus``: an open python-can bus (default: opened from the configuration's interface/channel with
    kernel filters). ``wall_clock_stamps``: the received frames carry wall-clock timestamps (SocketCAN,
    udp_multicast, virtual without preserved stamps); enables the lateness accounting. ``on_output``:
    optional callback per sent frame (tests, demo).
    """

    def __init__(self, cfg, *, bus=None, estimator=None, ann=None, recorder=None, notifier: Notifier | None = None,
                 realtime: bool = False, rt_priority: int = 50, wall_clock_stamps: bool = True,
                 recv_timeout_s: float = 0.01, on_output=None, apply_filters: bool = True) -> None:
        self.cfg = cfg
        self.recorder = recorder
        clock = (lambda: int(time.time() * 1e6)) if wall_clock_stamps else None
        self.core = ServiceCore(cfg, estimator=estimator, ann=ann, recorder=recorder, clock_us=clock)
        self.own_bus = bus is None
        if bus is None:
            from brakesense.sim.traffic import open_bus

            bus = open_bus(cfg.interface, cfg.channel, can_filters=can_filters(self.core))
        elif apply_filters:
            bus.set_filters(can_filters(self.core))
        self.bus = bus
        self.notifier = notifier or Notifier()
        self.realtime = realtime
        self.rt_priority = rt_priority
        self.recv_timeout_s = recv_timeout_s
        self.on_output = on_output
        self.wall_clock_stamps = wall_clock_stamps
        self.stop_event = threading.Event()
        self.tx_errors = 0
        self.sent = 0
        self.received = 0

    def stop(self) -> None:
        self.stop_event.set()

    def _check_time_base(self, f: Frame) -> None:
        """Frames stamped with something other than the wall clock (a log replayed with its own time stamps
        onto a virtual bus): lateness accounting and silence handling would be meaningless, so turn them off."""
        offset = time.time() - f.t_us * 1e-6
        if abs(offset) > 5.0:
            log.info("frame time stamps are %.0f s off the wall clock: data time is the frames' own; lateness "
                     "accounting and bus-silence handling are off", offset)
            self.wall_clock_stamps = False
            self.core.clock_us = None

    def _send(self, frames: list[Frame]) -> None:
        bus = self.bus
        rec = self.recorder
        cb = self.on_output
        for f in frames:
            try:
                bus.send(frame_to_message(f))
                self.sent += 1
            except Exception as exc:  # noqa: BLE001 - can.CanError / OSError (ENOBUFS): count, never stop
                self.tx_errors += 1
                if self.tx_errors in (1, 10, 100, 1000) or self.tx_errors % 10000 == 0:
                    log.warning("send failed (%d so far): %s", self.tx_errors, exc)
            if rec is not None:
                rec.put(("tx", f))
            if cb is not None:
                cb(f)
        frames.clear()

    def status_text(self) -> str:
        st = self.core.stats
        e = self.core.last_estimate
        errs = sum(self.core.agg.errors.values())
        est = ""
        if e is not None:
            est = f" mode={e.state.name} mass={e.mass_kg:.0f}kg"
        return (f"{self.core.state.name.lower()} rx={self.received} tx={self.sent} ticks={st.ticks} "
                f"late={st.late_ticks} frame_errors={errs}{est}")

    def run(self, max_s: float | None = None) -> int:
        """The loop; returns the process exit status (0 clean stop, 1 bus failure)."""
        import can

        core = self.core
        bus = self.bus
        stop = self.stop_event
        notifier = self.notifier
        out: list[Frame] = []
        silence_us = int(self.cfg.silence_timeout_ms * 1000)
        ping = notifier.ping_interval_s
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)  # bound how long the recorder thread can hold the GIL
        if self.realtime:
            for problem in enable_realtime(self.rt_priority):
                log.error("--realtime: %s; continuing with normal scheduling", problem)
        for d in self.cfg.degradations:
            log.warning("degraded: %s", d)
        log.info("receiving %d input IDs (%s); estimate frames every %d ms", len(core.input_ids),
                 ", ".join(f"{cid:#x}" for cid, _ in core.input_ids), self.cfg.output.cycle_ms)
        notifier.ready(f"receiving on {self.cfg.interface}:{self.cfg.channel}")
        t_start = time.monotonic()
        next_house = t_start + 1.0
        next_ping = t_start + (ping if ping else 1e18)
        last_rx_wall = None
        last_rx_t = 0
        rc = 0
        recv = bus.recv
        timeout = self.recv_timeout_s
        try:
            while not stop.is_set():
                try:
                    msg = recv(timeout)
                except (can.CanError, OSError) as exc:
                    log.error("CAN receive failed: %s", exc)
                    rc = 1
                    break
                if msg is not None:
                    f = frame_from_message(msg)
                    self.received += 1
                    if last_rx_wall is None and self.wall_clock_stamps:
                        self._check_time_base(f)
                    core.on_frame(f, out)
                    last_rx_wall = time.monotonic()
                    last_rx_t = f.t_us
                elif last_rx_wall is not None and self.wall_clock_stamps:
                    idle_us = int((time.monotonic() - last_rx_wall) * 1e6)
                    if idle_us > silence_us:
                        core.advance(last_rx_t + idle_us, out)
                if out:
                    self._send(out)
                now = time.monotonic()
                if now >= next_ping:
                    notifier.watchdog()
                    next_ping = now + ping
                if now >= next_house:
                    next_house = now + 1.0
                    notifier.status(self.status_text())
                    if self.recorder is not None:
                        d = core.diagnostics()
                        d.update(tx_errors=self.tx_errors, received=self.received, sent=self.sent,
                                 recorder_dropped=self.recorder.dropped, recorder_queue=len(self.recorder.q))
                        self.recorder.put(("diag", core.next_tick * core.tick_us if core.next_tick else 0, d))
                    if max_s is not None and now - t_start >= max_s:
                        break
        finally:
            last = core.stopping_frame()
            if last is not None and rc == 0:
                out.append(last)
                self._send(out)
            notifier.stopping(self.status_text())
            sys.setswitchinterval(old_switch)
            if self.own_bus:
                bus.shutdown()
        log.info("stopped: %s", self.status_text())
        return rc
