"""The live loop: receive -> :class:`~brakesense.service.core.ServiceCore` -> send, plus recorder,
systemd and diagnostics.

One thread does everything on the frame path: ``bus.recv`` (kernel-side filters for the input and
output IDs on SocketCAN; other interfaces deliver everything, so error frames and foreign frames get
through), the core (decode, catch-up ticks, estimator, output encoding) and ``bus.send``. Once a
second it pings the systemd watchdog, updates ``STATUS=``, polls the kernel's drop counters and
hands a diagnostics record to the recorder. The recorder is the only other thread and does all
formatting and disk I/O. When the bus is silent for longer than ``silence_timeout_ms``, data time
follows the wall clock from the last frame (``Advance``, recorded, so a replay of the recording
still gives the same output frames). Both need frames stamped with the wall clock (SocketCAN,
udp_multicast, a virtual bus without preserved stamps); frames carrying their own data time are
detected on the first frame and then drive the ticks alone.

Faults never stop the loop (each is logged once per episode, shown in ``STATUS=``, the status frames
and the recording's ``/brakesense/events``; see ``docs/failure-modes.md``):

* interface missing at start: a one-line error (exit 2), or with ``wait_for_bus`` (``serve --wait``,
  or under systemd) retries with exponential backoff, reporting ``STATUS=`` and extending the start
  timeout;
* receive fails (interface down or removed): ``BusState = DOWN``, the frames still queued are read
  and processed, the bus is reopened with backoff, data time follows the wall clock meanwhile
  (inputs go stale, estimates invalid, the recording goes on; a service that was behind skips the
  ticks beyond 5 s keeping its state);
* send fails (transmit buffer full ``ENOBUFS``, bus-off, link down): counted (``BS_Diag.TxErrors``),
  ``ServiceState = FAULT`` while it lasts, every later frame is tried again (that is how it
  resumes);
* only the configured output IDs are ever sent (anything else is refused and logged);
  ``listen_only`` never calls ``send``; frames brakesense itself sent that come back (``is_rx``
  False, or a payload it just sent: udp_multicast loops datagrams back) are not taken for another
  node's;
* after a stall the catch-up would send several cycles of one frame back to back: at most
  ``MAX_BURST`` frames per ID go out per batch (the newest; the others are counted in
  ``tx_skipped``), and the alive counter stays +1 per transmission across the frames left out
  (:meth:`~brakesense.service.outputs.OutputEncoder.recount`).
"""

from __future__ import annotations

import errno
import gc
import logging
import sys
import threading
import time
from collections import deque

from brakesense._core_build import core_kind
from brakesense.errors import ConfigError
from brakesense.estimation.signal_checks import fault_names
from brakesense.io.bus import open_bus
from brakesense.io.systemd import Notifier, enable_realtime
from brakesense.service.config import STALE_GROUP_NAMES
from brakesense.service.core import ServiceCore
from brakesense.service.frames import Frame, frame_from_message, frame_to_message
from brakesense.service.health import BusState, Episode, KernelDrops
from brakesense.units import WHEELS

log = logging.getLogger("brakesense.serve")

MAX_BURST = 2  # frames of one ID sent per batch (a catch-up after a stall sends the newest only)
# frames read from a failed interface's queue before closing it (a kernel queue holds less)
DRAIN_MAX = 1_000_000
# an echo matches one of the last frames sent on its ID, each once: 2.56 s of sending at the 10 ms
# cycle, so a loop that reads its echoes late (behind a backlog) still knows them
ECHO_FRAMES = 256
_GONE = {errno.ENODEV, errno.ENXIO, errno.EBADF, errno.ENETDOWN}


def can_filters(core: ServiceCore) -> list[dict]:
    """Kernel filters: the input IDs and brakesense's own output IDs (to see other nodes sending on
    them)."""
    keys = list(dict.fromkeys([*core.input_ids, *sorted(core.enc.keys)]))
    return [
        {"can_id": cid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext}
        for cid, ext in keys
    ]


def _is_socketcan(bus) -> bool:
    return type(bus).__name__ == "SocketcanBus"


def _errno(exc: BaseException) -> int | None:
    e = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    cause = exc.__cause__
    if e is None and cause is not None:
        e = getattr(cause, "errno", None)
    return e if isinstance(e, int) else None


class LiveService:
    """Run a :class:`ServiceCore` on a python-can bus until ``stop`` is set (or SIGTERM via the
    CLI).

    ``bus``: an open python-can bus; ``bus_factory``: a callable returning a new bus (used to open
    it and to reopen it after it failed); neither: opened from the configuration's
    interface/channel. ``wait_for_bus``: do not fail when the interface is missing, wait for it in
    :meth:`run` (exponential backoff from ``backoff_s`` to ``backoff_max_s``).
    ``wall_clock_stamps``: the received frames carry wall-clock timestamps; enables the lateness
    accounting. ``on_output``: optional callback per sent frame (tests, demo). ``listen_only``:
    never transmit (default: when the configuration's ``[output] enabled`` is false).
    """

    def __init__(
        self,
        cfg,
        *,
        bus=None,
        bus_factory=None,
        estimator=None,
        ann=None,
        recorder=None,
        notifier: Notifier | None = None,
        realtime: bool = False,
        rt_priority: int = 50,
        wall_clock_stamps: bool = True,
        recv_timeout_s: float = 0.01,
        on_output=None,
        apply_filters: bool = True,
        wait_for_bus: bool = False,
        backoff_s: float = 0.25,
        backoff_max_s: float = 30.0,
        listen_only: bool | None = None,
        foxglove=None,
    ) -> None:
        self.cfg = cfg
        self.recorder = recorder
        clock = (lambda: int(time.time() * 1e6)) if wall_clock_stamps else None
        self.core = ServiceCore(
            cfg, estimator=estimator, ann=ann, recorder=recorder, clock_us=clock
        )
        self.foxglove = foxglove  # FoxgloveLive (serve --foxglove): the ticks and the health, live
        if foxglove is not None:
            foxglove.attach(self.core)
        self.listen_only = (not cfg.output.enabled) if listen_only is None else bool(listen_only)
        if self.listen_only:
            self.core.set_listen_only()
        self.allowed_tx = frozenset(self.core.enc.keys)
        self.apply_filters = apply_filters
        self.notifier = notifier or Notifier()
        self.realtime = realtime
        self.rt_priority = rt_priority
        self.recv_timeout_s = recv_timeout_s
        self.on_output = on_output
        self.wall_clock_stamps = wall_clock_stamps
        self.backoff0 = backoff_s
        self.backoff_max = backoff_max_s
        self.stop_event = threading.Event()
        self.tx_errors = 0
        self.tx_skipped = 0
        self.sent = 0
        self.received = 0
        self.rx_errors = 0
        self.own_echoes = 0
        self.refused = 0
        self.reopens = 0
        # frames still queued when the link failed, read and processed before closing
        self.backlog_drained = 0
        self._last_rx_wall: float | None = None  # monotonic time of the last frame taken
        self._last_rx_t = 0  # its data time [us]
        # the payloads of the last ECHO_FRAMES frames sent per ID: an echo is one of them coming
        # back, each once
        self._recent_tx: dict[tuple[int, bool], deque] = {
            k: deque(maxlen=ECHO_FRAMES) for k in self.allowed_tx
        }
        self._echoes = True  # the bus loops our frames back (set per bus in _attach)
        self._init_episodes()
        self.kernel_drops: KernelDrops | None = None
        self._init_bus(bus, bus_factory, wait_for_bus)

    def _init_episodes(self) -> None:
        """The fault episodes: each logged once when it starts and once when it ends, and recorded
        as an event."""
        sink = self._event
        where = f"{self.cfg.interface}:{self.cfg.channel}"
        self.tx_episode = Episode("tx_failed", f"sending on {where} fails", sink=sink)
        self.rx_episode = Episode(
            "rx_failed", f"receiving on {where} fails (interface lost?)", sink=sink
        )
        self.open_episode = Episode(
            "bus_missing", f"CAN interface {where} not available", sink=sink
        )
        self.drop_episode = Episode(
            "kernel_drops", f"the kernel dropped frames on {where}", sink=sink
        )
        self.refuse_episode = Episode(
            "tx_refused",
            "refusing to send a frame that is not a configured output",
            sink=sink,
            level=logging.ERROR,
        )

    def _init_bus(self, bus, bus_factory, wait_for_bus: bool) -> None:
        """Take the given bus, or open one now unless :meth:`run` is to wait for it."""
        self.own_bus = bus is None
        if bus is None and bus_factory is None:
            bus_factory = self._open_configured
        self.bus_factory = bus_factory
        self.bus = None
        if bus is not None:
            self._attach(bus)
        elif not wait_for_bus:
            # ConfigError (one line, exit 2) when the interface is missing
            self._attach(self.bus_factory())

    # --- bus handling
    # ---------------------------------------------------------------------------------
    def _open_configured(self):
        kw = dict(self.cfg.bus_kwargs)
        if self.cfg.interface == "socketcan" and self.apply_filters:
            kw["can_filters"] = can_filters(self.core)
        quiet = logging.getLogger("can")
        level = quiet.level
        # python-can logs its own copy of the error we report in one line
        quiet.setLevel(logging.CRITICAL)
        try:
            return open_bus(self.cfg.interface, self.cfg.channel, **kw)
        finally:
            quiet.setLevel(level)

    def _attach(self, bus) -> None:
        if self.apply_filters and not self.own_bus:
            # kernel filters on SocketCAN; elsewhere python-can filters in software and would drop
            # error frames and other nodes' frames on our IDs, so take everything (unknown IDs cost
            # one lookup)
            bus.set_filters(can_filters(self.core) if _is_socketcan(bus) else None)
        self.bus = bus
        self.kernel_drops = KernelDrops(bus, self.cfg.channel)
        # Only an interface that loops our frames back needs them remembered: SocketCAN and
        # python-can's virtual bus never hand a socket its own frames unless asked to
        # (receive_own_messages), so there every frame on our IDs is another node's, also one with
        # the bytes of a frame we sent
        own = bool(dict(self.cfg.bus_kwargs).get("receive_own_messages"))
        self._echoes = own or not (_is_socketcan(bus) or type(bus).__name__ == "VirtualBus")
        for d in self._recent_tx.values():
            d.clear()

    def _close_bus(self) -> None:
        bus, self.bus = self.bus, None
        if bus is not None and self.bus_factory is not None:
            try:
                bus.shutdown()
            except Exception as exc:  # a dead interface may fail to close too
                log.debug("closing the failed bus: %s", exc)

    def _wait_for_bus(self) -> bool:
        """Open the bus, retrying with exponential backoff; False when stopped while waiting."""
        delay = self.backoff0
        where = f"{self.cfg.interface}:{self.cfg.channel}"
        while not self.stop_event.is_set():
            try:
                self._attach(self.bus_factory())
                if self.open_episode.clear():
                    log.info("CAN interface %s is there now", where)
                return True
            except ConfigError as exc:
                self.open_episode.hit(str(exc))
                self.notifier.status(
                    f"waiting for CAN interface {where}: {exc}; next try in {delay:.1f} s"
                )
                self.notifier.notify(f"EXTEND_TIMEOUT_USEC={int((delay + 10.0) * 1e6)}")
                self.stop_event.wait(delay)
                delay = min(delay * 2.0, self.backoff_max)
        return False

    def stop(self) -> None:
        self.stop_event.set()

    def _event(self, d: dict) -> None:
        self.core._event(d)  # on data time; before the first frame, recorded with it

    def _check_time_base(self, f: Frame) -> None:
        """Frames stamped with something other than the wall clock (a log replayed with its own time
        stamps onto a virtual bus): lateness accounting and silence handling would be meaningless,
        so turn them off."""
        offset = time.time() - f.t_us * 1e-6
        if abs(offset) > 5.0:
            log.info(
                "frame time stamps are %.0f s off the wall clock: data time is the frames' own; "
                "lateness accounting and bus-silence handling are off",
                offset,
            )
            self.wall_clock_stamps = False
            self.core.use_data_time_only()

    # --- sending
    # --------------------------------------------------------------------------------------
    def _send(self, frames: list[Frame]) -> None:
        # never transmit (the core produces nothing then; this is the last guard)
        if self.listen_only:
            self.refused += len(frames)
            frames.clear()
            return
        bus = self.bus
        rec = self.recorder
        cb = self.on_output
        core = self.core
        allowed = self.allowed_tx
        if len(frames) > MAX_BURST * len(allowed):
            frames[:] = self._cap_burst(frames)
        for f in frames:
            key = (f.can_id, f.is_extended)
            if key not in allowed:
                self.refused += 1
                self.refuse_episode.hit(f"ID {f.can_id:#x}")
                continue
            if bus is None:
                self.tx_errors += 1
                # counted; the link's state is the receive side's (it reopens the interface)
                core.report_send_failed(self.tx_errors, blocked=False)
                self.tx_episode.hit("interface down")
                continue
            try:
                bus.send(frame_to_message(f))
            # can.CanError / OSError (ENOBUFS): count, report, go on
            except Exception as exc:
                self.tx_errors += 1
                core.report_send_failed(self.tx_errors, link_gone=_errno(exc) in _GONE)
                self.tx_episode.hit(str(exc) or type(exc).__name__)
                continue
            self.sent += 1
            if core.report_send_ok():
                self.tx_episode.clear()
            if self._echoes:
                self._recent_tx[key].append(f.data)
            if rec is not None:
                rec.put(("tx", f))
            if cb is not None:
                cb(f)
        frames.clear()

    def _cap_burst(self, frames: list[Frame]) -> list[Frame]:
        """Keep the newest MAX_BURST frames per ID (in their order); count the rest in
        ``tx_skipped``. The kept frames' alive counters are renumbered: a skipped cycle is a gap in
        time, not in the counter."""
        seen: dict[tuple[int, bool], int] = {}
        unsent: dict[tuple[int, bool], int] = {}
        keep = []
        for f in reversed(frames):
            key = (f.can_id, f.is_extended)
            n = seen.get(key, 0)
            if n < MAX_BURST:
                keep.append(f)
            else:
                self.tx_skipped += 1
                unsent[key] = unsent.get(key, 0) + 1
            seen[key] = n + 1
        keep.reverse()
        return self.core.enc.recount(keep, unsent) if unsent else keep

    # --- receiving
    # ------------------------------------------------------------------------------------
    def _own_echo(self, msg, f: Frame) -> bool:
        """A frame on one of our output IDs that we sent ourselves: the bytes of one of the last
        ``ECHO_FRAMES`` frames sent on that ID coming back (udp_multicast loops datagrams back),
        each sent frame matched once. The window counts transmissions, not seconds: a loop behind
        the bus reads its echoes late, behind the backlog. The same bytes again, or older ones, are
        another node repeating brakesense's frames: foreign, like any other frame on these IDs.
        ``is_rx`` is no evidence: python-can's SocketCAN sets it False for every frame created on
        this host (MSG_DONTROUTE), another process's included, and the bus is opened without
        ``receive_own_messages``, so the kernel never hands brakesense its own frames back there."""
        key = (f.can_id, f.is_extended)
        if key not in self.allowed_tx:
            return False
        if not self._echoes:
            return False
        recent = self._recent_tx[key]
        try:
            i = recent.index(f.data)
        except ValueError:
            return False
        # echoes come back in order: older ones still outstanding were lost on the way
        for _ in range(i + 1):
            recent.popleft()
        return True

    def _rx_failed(self, exc: BaseException, consecutive: int, out: list) -> float:
        """A receive error: report, mark the link down, maybe reopen; returns how long to back off.
        Before the bus is closed, the frames still queued for it are read and processed (a service
        that lags behind the bus has a backlog there, which closing would throw away)."""
        self.rx_errors += 1
        closing = self.bus_factory is not None and (consecutive >= 3 or _errno(exc) in _GONE)
        if closing:
            # the backlog is data from before the failure: processed with the link up
            self.core.report_link(down=False)
            self._drain(out)
        self.core.report_link(down=True)
        self.rx_episode.hit(str(exc) or type(exc).__name__)
        delay = min(self.backoff0 * (2.0 ** min(consecutive - 1, 16)), self.backoff_max)
        if closing:
            self._close_bus()
        return delay

    def _drain(self, out: list) -> None:
        bus = self.bus
        n = 0
        while bus is not None and n < DRAIN_MAX:
            try:
                msg = bus.recv(0.0)
            except Exception:  # the failed link may refuse to give anything
                break
            if msg is None:
                break
            self._take(msg, out)
            n += 1
        if n:
            self.backlog_drained += n
            log.info("read the %d frame(s) still queued before closing the failed interface", n)

    def _take(self, msg, out: list) -> None:
        """One received message into the core (unless it is our own echo)."""
        f = frame_from_message(msg)
        if self._own_echo(msg, f):
            self.own_echoes += 1
            return
        self.received += 1
        if self._last_rx_wall is None and self.wall_clock_stamps:
            self._check_time_base(f)
        self.core.on_frame(f, out)
        self._last_rx_wall = time.monotonic()
        self._last_rx_t = f.t_us

    # --- status
    # ---------------------------------------------------------------------------------------
    def faults(self) -> list[str]:
        core = self.core
        out = []
        bs = core.bus_state
        if bs != BusState.ERROR_ACTIVE:
            out.append(f"bus {bs.name}")
        if self.rx_episode.active:
            out.append(f"receive failing ({self.rx_episode.count}): {self.rx_episode.detail}")
        if self.tx_episode.active:
            out.append(f"send failing ({self.tx_episode.count}): {self.tx_episode.detail}")
        if self.drop_episode.active:
            out.append(f"the kernel drops frames ({core.kernel_drops} so far)")
        if core.tx_held:
            ids = ",".join(f"{k:#x}" for k in core.foreign_ids)
            out.append(f"transmission stopped: another node sends on {ids}")
        elif core.foreign.active:
            out.append("another node sends on brakesense's IDs")
        rec = self.recorder
        if rec is not None and rec.error is not None:
            out.append(f"recorder ERROR: {rec.error}")
        if core.stale_mask:
            out.append(
                "stale: "
                + ",".join(g for b, g in enumerate(STALE_GROUP_NAMES) if core.stale_mask >> b & 1)
            )
        est = core.est
        bad = getattr(est, "implausible_wheels", 0) | getattr(est, "implausible_deflections", 0)
        if bad:
            out.append("implausible: " + ",".join(w for i, w in enumerate(WHEELS) if bad >> i & 1))
        faults = getattr(est, "input_faults", 0)
        if faults:
            out.append("implausible inputs: " + ",".join(fault_names(faults)))
        return out

    def status_text(self) -> str:
        st = self.core.stats
        e = self.core.last_estimate
        errs = sum(self.core.agg.errors.values())
        est = ""
        if e is not None:
            est = f" mode={e.state.name} mass={e.mass_kg:.0f}kg"
        mode = " listen-only" if self.listen_only else ""
        faults = self.faults()
        return (
            f"{self.core.state.name.lower()}{mode} rx={self.received} tx={self.sent} "
            f"ticks={st.ticks} late={st.late_ticks} frame_errors={errs} "
            f"missed={self.core.missed_frames} kernel_drops={self.core.kernel_drops} "
            f"tx_errors={self.tx_errors}{est}" + (" | " + "; ".join(faults) if faults else "")
        )

    def _housekeeping(self) -> None:
        kd = self.kernel_drops
        if kd is not None and kd.available:
            new = kd.poll()
            if new:
                self.core.report_kernel_drops(new)
                self.drop_episode.hit(f"{new} frame(s) in the last second")
            else:
                self.drop_episode.clear()
        self.notifier.status(self.status_text())
        if self.recorder is not None:
            core = self.core
            d = core.diagnostics()
            d.update(
                tx_errors=self.tx_errors,
                tx_skipped=self.tx_skipped,
                rx_errors=self.rx_errors,
                received=self.received,
                sent=self.sent,
                own_echoes=self.own_echoes,
                refused=self.refused,
                reopens=self.reopens,
                backlog_drained=self.backlog_drained,
                recorder_dropped=self.recorder.dropped,
                recorder_lost=getattr(self.recorder, "lost", 0),
                recorder_queue=len(self.recorder.q),
                recorder_error=getattr(self.recorder, "error", None),
                faults=self.faults(),
            )
            # on data time: nothing before the first frame (no log time 0)
            if core.next_tick is not None:
                self.recorder.put(("diag", core.next_tick * core.tick_us, d))
        fx = self.foxglove
        if fx is not None and self.core.next_tick is not None:
            t = self.core.next_tick * self.core.tick_us
            fx.health(t, self.core.health(t))

    # --- the loop
    # -------------------------------------------------------------------------------------
    def run(self, max_s: float | None = None) -> int:
        """The loop; returns the process exit status (0: stopped). Bus faults do not end it."""
        if self.bus is None and not self._wait_for_bus():
            self.notifier.stopping("stopped while waiting for the CAN interface")
            return 0
        out: list[Frame] = []
        old_switch = self._tune_scheduling()
        froze = _freeze_start_up_heap()
        try:
            return self._serve(out, old_switch, max_s)
        finally:
            if froze:
                gc.unfreeze()

    def _serve(self, out: list[Frame], old_switch: float, max_s: float | None) -> int:
        """The loop proper (``run``'s, after the bus and the scheduling)."""
        core = self.core
        stop = self.stop_event
        notifier = self.notifier
        silence_us = int(self.cfg.silence_timeout_ms * 1000)
        ping = notifier.ping_interval_s
        self._announce()
        t_start = time.monotonic()
        next_house = t_start + 1.0
        next_ping = t_start + (ping if ping else 1e18)
        timeout = self.recv_timeout_s
        consecutive = 0
        reopen_at = 0.0
        try:
            while not stop.is_set():
                bus = self.bus
                msg = None
                if bus is None:  # lost: reopen with backoff, data time follows the clock meanwhile
                    consecutive, reopen_at = self._reopen(consecutive, reopen_at)
                else:
                    try:
                        msg = bus.recv(timeout)
                    # can.CanError, OSError, a driver's own errors
                    except Exception as exc:
                        consecutive += 1
                        delay = self._rx_failed(exc, consecutive, out)
                        if self.bus is None:
                            reopen_at = time.monotonic() + delay
                        else:
                            stop.wait(delay)
                if msg is not None:
                    if consecutive or core.link_down:
                        consecutive = 0
                        core.report_link(down=False)
                        self.rx_episode.clear()
                    self._take(msg, out)
                elif self._last_rx_wall is not None and self.wall_clock_stamps:
                    self._follow_wall_clock(self._last_rx_wall, silence_us, out)
                if out:
                    self._send(out)
                now = time.monotonic()
                if now >= next_ping:
                    notifier.watchdog()
                    next_ping = now + ping
                if now >= next_house:
                    next_house = now + 1.0
                    self._housekeeping()
                    if max_s is not None and now - t_start >= max_s:
                        break
        finally:
            self._finish(out, old_switch)
        log.info("stopped: %s", self.status_text())
        return 0

    def _tune_scheduling(self) -> float:
        """Shorten the switch interval (and ask for real-time scheduling with ``realtime``); returns
        the switch interval to restore."""
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)  # bound how long the recorder thread can hold the GIL
        if self.realtime:
            for problem in enable_realtime(self.rt_priority):
                log.error("--realtime: %s; continuing with normal scheduling", problem)
        return old_switch

    def _announce(self) -> None:
        """The start-up log lines, then ``READY=1``."""
        core = self.core
        for d in self.cfg.degradations:
            log.warning("degraded: %s", d)
        if self.listen_only:
            log.info("listen-only: brakesense will not transmit")
        log.info(
            "receiving %d input IDs (%s); estimate frames every %d ms; estimation core: %s; "
            "friction networks: %s",
            len(core.input_ids),
            ", ".join(f"{cid:#x}" for cid, _ in core.input_ids),
            self.cfg.output.cycle_ms,
            core_kind(),
            getattr(getattr(core.est, "ann", None), "runtime", "a model of the caller's"),
        )
        self.notifier.ready(f"receiving on {self.cfg.interface}:{self.cfg.channel}")

    def _reopen(self, consecutive: int, reopen_at: float) -> tuple[int, float]:
        """The bus is lost: try to reopen it once ``reopen_at`` (monotonic) has come, and wait a
        little while it is still lost; returns the consecutive failures and the next try's time."""
        now = time.monotonic()
        if now >= reopen_at:
            try:
                self._attach(self.bus_factory())
                self.reopens += 1
                log.info("CAN interface %s:%s reopened", self.cfg.interface, self.cfg.channel)
            # ConfigError from open_bus, a factory's own
            except Exception as exc:
                consecutive += 1
                reopen_at = now + min(self.backoff0 * 2.0 ** min(consecutive, 16), self.backoff_max)
                self.rx_episode.hit(str(exc))
        if self.bus is None:
            # at most 50 ms: data time, the watchdog pings and the housekeeping go on meanwhile
            self.stop_event.wait(min(0.05, max(0.0, reopen_at - time.monotonic())))
        return consecutive, reopen_at

    def _follow_wall_clock(self, last_rx_wall: float, silence_us: int, out: list[Frame]) -> None:
        """No frame this time: data time follows the wall clock from the last frame ``last_rx_wall``
        (monotonic) once the interface is closed or silent for longer than ``silence_us``."""
        idle_us = int((time.monotonic() - last_rx_wall) * 1e6)
        if self.bus is None:
            # the failed interface is closed: data time is the wall clock (the frames' own time
            # base), also when the service was behind the bus; its queue was read first (_drain)
            self.core.advance(max(self._last_rx_t + idle_us, int(time.time() * 1e6)), out)
        elif idle_us > silence_us:
            self.core.advance(self._last_rx_t + idle_us, out)

    def _finish(self, out: list[Frame], old_switch: float) -> None:
        """The loop's end, also after an error: the stopping frame, ``STOPPING=1``, the switch
        interval restored, and the bus closed if this service opened it."""
        last = self.core.stopping_frame()
        if last is not None and self.bus is not None:
            out.append(last)
            self._send(out)
        self.notifier.stopping(self.status_text())
        sys.setswitchinterval(old_switch)
        if self.own_bus and self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception as exc:  # closing is best effort: the process is ending anyway
                log.debug("bus shutdown: %s", exc)


def _freeze_start_up_heap() -> bool:
    """Move what start-up built (DBC, codec, networks, configuration: some 127,000 objects) out of
    the collector's generations, where a full collection of it stops the loop for tens of ms (the
    figure: README "Performance"); frozen, a full collection walks only what the loop made since.
    Not where something else in the process froze already (another service, the host: freezing
    does not nest); returns whether it froze, for the caller to thaw."""
    if gc.get_freeze_count():
        return False
    gc.collect()
    gc.freeze()
    return True
