"""Bus and service health: CAN error frames -> bus state, fault episodes logged once, kernel drop
counters.

Bus state (:class:`BusMonitor`, driven by the core on data time, so a replay of a recording reports
what the live service reported). SocketCAN delivers controller problems as error frames
(``CAN_ERR_FLAG``; python-can ``is_error_frame``) whose CAN ID carries the error class bits of
``linux/can/error.h`` and whose payload the details: ``CAN_ERR_BUSOFF`` -> ``BUS_OFF``;
``CAN_ERR_CRTL`` with ``data[1]`` RX/TX_PASSIVE -> ``ERROR_PASSIVE``, RX/TX_WARNING ->
``ERROR_WARNING``, ACTIVE -> ``ERROR_ACTIVE``; ``CAN_ERR_CNT`` with the transmit/receive error
counters in ``data[6]``/``data[7]`` (>= 128 passive, >= 96 warning); ``CAN_ERR_RESTARTED`` ->
``ERROR_ACTIVE``. Controller receive overflows (``CAN_ERR_CRTL_RX_OVERFLOW``) count as dropped
frames. Not every driver reports the way back to error-active, so WARNING/PASSIVE also decay to
ACTIVE after ``quiet_s`` of data time without error frames while frames are received, and BUS_OFF
ends with the first data frame received after it (the controller is back on the bus). ``DOWN``
(interface gone or down: receive/send fail) comes from the live loop, not from frames.

Episodes (:class:`Episode`): a fault that comes and goes (send buffer full, interface lost, recorder
disk full, ...) is logged once when it starts and once when it ends, with the number of events in
between, never once per frame.

Kernel drops (:class:`KernelDrops`): frames the kernel dropped before brakesense read them: the
socket's receive-queue overflows (``SO_MEMINFO`` ``SK_MEMINFO_DROPS``) and the interface's receive
drop counters (``/sys/class/net/<if>/statistics``). Only SocketCAN has them; other interfaces report
``None``.
"""

from __future__ import annotations

import logging
import socket
import struct
import time
from enum import IntEnum
from pathlib import Path

log = logging.getLogger("brakesense.serve")


class BusState(IntEnum):
    ERROR_ACTIVE = 0
    ERROR_WARNING = 1
    ERROR_PASSIVE = 2
    BUS_OFF = 3
    DOWN = 4  # the interface is gone or down: nothing can be received or sent


# linux/can/error.h: error class (in the CAN ID of an error frame)
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
# data[1]: controller problems
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

ERROR_CLASSES = {
    CAN_ERR_TX_TIMEOUT: "tx_timeout",
    CAN_ERR_LOSTARB: "lost_arbitration",
    CAN_ERR_CRTL: "controller",
    CAN_ERR_PROT: "protocol",
    CAN_ERR_TRX: "transceiver",
    CAN_ERR_ACK: "no_ack",
    CAN_ERR_BUSOFF: "bus_off",
    CAN_ERR_BUSERROR: "bus_error",
    CAN_ERR_RESTARTED: "restarted",
    CAN_ERR_CNT: "counters",
}


class BusMonitor:
    """CAN controller state from error frames (see the module doc). Deterministic: data time
    only."""

    __slots__ = (
        "state",
        "since_us",
        "last_error_us",
        "quiet_us",
        "classes",
        "rx_overflows",
        "tx_overflows",
        "tec",
        "rec",
        "changes",
    )

    def __init__(self, quiet_s: float = 2.0) -> None:
        self.quiet_us = int(quiet_s * 1e6)
        self.state = BusState.ERROR_ACTIVE
        self.since_us = 0
        self.last_error_us = -(1 << 62)
        self.classes = {name: 0 for name in ERROR_CLASSES.values()}
        self.rx_overflows = 0  # controller receive overflows: frames lost on the bus side
        self.tx_overflows = 0
        self.tec: int | None = None
        self.rec: int | None = None
        self.changes = 0

    def _set(self, state: BusState, t_us: int) -> bool:
        if state == self.state:
            return False
        self.state = state
        self.since_us = t_us
        self.changes += 1
        return True

    def on_error_frame(self, t_us: int, can_id: int, data: bytes) -> bool:
        """One error frame; returns True when the bus state changed."""
        self.last_error_us = t_us
        for bit, name in ERROR_CLASSES.items():
            if can_id & bit:
                self.classes[name] += 1
        ctrl = data[1] if len(data) > 1 else 0
        if can_id & CAN_ERR_CRTL:
            if ctrl & CAN_ERR_CRTL_RX_OVERFLOW:
                self.rx_overflows += 1
            if ctrl & CAN_ERR_CRTL_TX_OVERFLOW:
                self.tx_overflows += 1
        if can_id & CAN_ERR_CNT and len(data) >= 8:
            self.tec, self.rec = data[6], data[7]
        new = None
        if can_id & CAN_ERR_BUSOFF:
            new = BusState.BUS_OFF
        elif can_id & CAN_ERR_RESTARTED:
            new = BusState.ERROR_ACTIVE
        elif can_id & CAN_ERR_CRTL and ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            new = BusState.ERROR_PASSIVE
        elif can_id & CAN_ERR_CRTL and ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
            new = BusState.ERROR_WARNING
        elif can_id & CAN_ERR_CRTL and ctrl & CAN_ERR_CRTL_ACTIVE:
            new = BusState.ERROR_ACTIVE
        elif can_id & CAN_ERR_CNT and self.tec is not None:
            worst = max(self.tec, self.rec or 0)
            new = (
                BusState.ERROR_PASSIVE
                if worst >= 128
                else BusState.ERROR_WARNING
                if worst >= 96
                else BusState.ERROR_ACTIVE
            )
        if new is None or (
            self.state == BusState.BUS_OFF
            and new in (BusState.ERROR_WARNING, BusState.ERROR_PASSIVE)
        ):
            return False  # warnings while bus-off do not end the bus-off
        return self._set(new, t_us)

    def on_frame(self, t_us: int) -> bool:
        """A data frame was received at ``t_us``; returns True when the bus state changed
        (recovery)."""
        st = self.state
        if st == BusState.ERROR_ACTIVE:
            return False
        if st == BusState.BUS_OFF:
            return self._set(BusState.ERROR_ACTIVE, t_us) if t_us > self.last_error_us else False
        if t_us - self.last_error_us > self.quiet_us:
            return self._set(BusState.ERROR_ACTIVE, t_us)
        return False

    def as_dict(self) -> dict:
        return {
            "state": self.state.name,
            "since_us": self.since_us,
            "classes": dict(self.classes),
            "rx_overflows": self.rx_overflows,
            "tx_overflows": self.tx_overflows,
            "tec": self.tec,
            "rec": self.rec,
            "changes": self.changes,
        }


class Episode:
    """A fault that comes and goes: logged once when it starts and once when it ends (see the module
    doc).

    ``hit()`` for every failure (cheap), ``clear()`` when things work again. ``sink(event_dict)``
    (optional) also gets the start and end, e.g. for the recording's event channel."""

    __slots__ = (
        "name",
        "what",
        "active",
        "count",
        "total",
        "episodes",
        "started",
        "detail",
        "sink",
        "level",
        "logger",
    )

    def __init__(
        self, name: str, what: str, sink=None, level: int = logging.WARNING, logger=None
    ) -> None:
        self.name = name
        self.what = what
        self.sink = sink
        self.level = level
        self.logger = logger or log
        self.active = False
        self.count = 0  # events in the current (or last) episode
        self.total = 0  # events since start
        self.episodes = 0
        self.started = 0.0
        self.detail = ""

    def hit(self, detail: str = "", n: int = 1) -> bool:
        """One more failure (``n`` events); returns True when this starts a new episode (logged)."""
        self.total += n
        if self.active:
            self.count += n
            return False
        self.active = True
        self.count = n
        self.episodes += 1
        self.started = time.monotonic()
        self.detail = detail
        self.logger.log(
            self.level,
            "%s%s (episode %d; logged once until it ends)",
            self.what,
            f": {detail}" if detail else "",
            self.episodes,
        )
        if self.sink is not None:
            self.sink(
                {"event": self.name, "state": "start", "detail": detail, "episode": self.episodes}
            )
        return True

    def clear(self) -> bool:
        """Things work again; returns True when this ended an episode (logged)."""
        if not self.active:
            return False
        self.active = False
        dur = time.monotonic() - self.started
        self.logger.info("%s: over after %d event(s) in %.1f s", self.what, self.count, dur)
        if self.sink is not None:
            self.sink(
                {
                    "event": self.name,
                    "state": "end",
                    "count": self.count,
                    "duration_s": round(dur, 3),
                    "episode": self.episodes,
                }
            )
        return True


# --- kernel drop counters
# ----------------------------------------------------------------------------
SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)
_SK_MEMINFO_DROPS = 8
_IF_DROP_FILES = ("rx_dropped", "rx_over_errors", "rx_fifo_errors", "rx_missed_errors")


def socket_drops(sock) -> int | None:
    """Datagrams the kernel dropped for this socket (receive queue full), or None if unavailable."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * 16)
    except (OSError, AttributeError, TypeError, ValueError):
        return None
    if len(raw) < 4 * (_SK_MEMINFO_DROPS + 1):
        return None
    return struct.unpack_from("I", raw, 4 * _SK_MEMINFO_DROPS)[0]


def interface_drops(channel: str, root: str | Path = "/sys/class/net") -> int | None:
    """Sum of the interface's receive drop/overrun counters, or None if it has none (not a network
    device)."""
    base = Path(root) / channel / "statistics"
    total = 0
    found = False
    for name in _IF_DROP_FILES:
        try:
            total += int((base / name).read_text().strip() or 0)
            found = True
        except (OSError, ValueError):
            continue
    return total if found else None


class KernelDrops:
    """New kernel drops since the last :meth:`poll` for a python-can bus (SocketCAN only; else
    always 0)."""

    def __init__(self, bus, channel: str | None, sys_root: str | Path = "/sys/class/net") -> None:
        self.sock = getattr(bus, "socket", None) if type(bus).__name__ == "SocketcanBus" else None
        self.channel = channel if self.sock is not None else None
        self.sys_root = sys_root
        self._last_sock = socket_drops(self.sock) if self.sock is not None else None
        self._last_if = interface_drops(self.channel, sys_root) if self.channel else None
        self.total = 0

    @property
    def available(self) -> bool:
        return self._last_sock is not None or self._last_if is not None

    def poll(self) -> int:
        new = 0
        if self._last_sock is not None:
            v = socket_drops(self.sock)
            if v is not None:
                new += (v - self._last_sock) & 0xFFFFFFFF
                self._last_sock = v
        if self._last_if is not None:
            v = interface_drops(self.channel, self.sys_root)
            if v is not None and v >= self._last_if:
                new += v - self._last_if
                self._last_if = v
        self.total += new
        return new
