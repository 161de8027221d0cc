"""The frame record the service, traffic generator, recorder and replay share (no heavy imports
here).

Time is an integer number of microseconds of *data time* (``t_us``): the receive timestamp of a live
frame (CLOCK_REALTIME on SocketCAN), the log time of a recorded or simulated one. Integer
microseconds make tick boundaries exact and identical between a live run and the replay of its
recording.
"""

from __future__ import annotations

import re
from typing import NamedTuple


class Frame(NamedTuple):
    t_us: int
    can_id: int
    data: bytes
    is_extended: bool = False
    is_remote: bool = False
    is_error: bool = False
    # a CAN FD frame (counted and dropped on IDs the DBC defines as classic CAN)
    is_fd: bool = False

    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6


class Advance(NamedTuple):
    """Data time moved on without a frame (live bus silence); replay applies it like the live
    service did."""

    t_us: int


def to_us(t_s: float) -> int:
    return int(round(t_s * 1e6))


def frame_from_message(msg) -> Frame:
    """python-can ``Message`` -> :class:`Frame`. Never raises for a malformed message: a missing or
    non-finite timestamp becomes 0 (the core then sees a clock step), missing data an empty
    payload."""
    ts = msg.timestamp
    try:
        t_us = int(round(ts * 1e6))
    except (TypeError, ValueError, OverflowError):
        t_us = 0
    data = msg.data
    return Frame(
        t_us,
        int(msg.arbitration_id or 0),
        bytes(data) if data is not None else b"",
        bool(msg.is_extended_id),
        bool(msg.is_remote_frame),
        bool(msg.is_error_frame),
        bool(getattr(msg, "is_fd", False)),
    )


def frame_to_message(f: Frame):
    import can

    return can.Message(
        timestamp=f.t_us * 1e-6,
        arbitration_id=f.can_id,
        data=f.data,
        is_extended_id=f.is_extended,
        is_remote_frame=f.is_remote,
        is_error_frame=f.is_error,
        dlc=len(f.data),
        is_fd=f.is_fd,
    )


def as_frame(item) -> Frame | Advance:
    """Accept a Frame, an Advance, a python-can Message or a ``(t_s, can_id, data)`` tuple."""
    if isinstance(item, (Frame, Advance)):
        return item
    if hasattr(item, "arbitration_id"):
        return frame_from_message(item)
    t, cid, data = item[:3]
    return Frame(to_us(t), int(cid), bytes(data))


def candump_line(f: Frame, interface: str = "can0") -> str:
    """``candump -L`` line: ``(1700000000.123456) can0 0D0#0011223344556677``."""
    sec, us = divmod(f.t_us, 1_000_000)
    ident = f"{f.can_id:08X}" if f.is_extended else f"{f.can_id:03X}"
    payload = "R" if f.is_remote else f.data.hex().upper()
    return f"({sec}.{us:06d}) {interface} {ident}#{payload}"


# the common candump -L line: timestamp, interface, 3- or 8-digit ID, data digits (an even number:
# checked after the match, twice as fast as a repeated pair group), optional direction; single
# spaces only, so python-can's own split gives the same fields (see candump_frame)
CANDUMP_PLAIN = re.compile(
    r"\((\d+\.\d+)\) \S+ ([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#([0-9A-Fa-f]*)(?: [TR])?"
)
_CAN_ERR_FLAG = 0x20000000  # python-can's CanutilsLogReader: an ID with both bits is an error frame
_CAN_ERR_BUSERROR = 0x00000080


def candump_frame(ts: str, ident: str, data: str) -> Frame:
    """A plain candump line's fields (``CANDUMP_PLAIN``'s groups) -> Frame, exactly as python-can's
    ``CanutilsLogReader`` followed by ``frame_from_message`` gives it."""
    try:
        # python-can parses the timestamp as a float; frame_from_message rounds
        t_us = round(float(ts) * 1e6)
    except OverflowError:  # hundreds of digits: infinite as a float; frame_from_message makes it 0
        t_us = 0
    can_id = int(ident, 16)
    # python-can: Message(is_error_frame=True)
    if can_id & _CAN_ERR_FLAG and can_id & _CAN_ERR_BUSERROR:
        return Frame(t_us, 0, b"", True, False, True, False)
    return Frame(
        t_us, can_id & 0x1FFFFFFF, bytes.fromhex(data), len(ident) > 3, False, False, False
    )


_CANDUMP_REMOTE = re.compile(r"\((\d+\.\d+)\) \S+ ([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#R\d?(?: [TR])?")


def parse_candump_line(line: str) -> Frame | None:
    """Inverse of :func:`candump_line` (data and remote frames); ``None`` for anything else (blank,
    CAN FD, unparsable: :func:`brakesense.io.logs.read_frames` reads those through
    python-can)."""
    text = line.strip()
    m = CANDUMP_PLAIN.fullmatch(text)
    if m is not None and not len(m[3]) & 1:
        return candump_frame(*m.groups())
    m = _CANDUMP_REMOTE.fullmatch(text)
    if m is not None:
        f = candump_frame(m[1], m[2], "")
        return f._replace(is_remote=True) if not f.is_error else f
    return None
