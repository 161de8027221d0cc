"""``brakesense monitor``: brakesense's estimate frames, decoded live (mass, mu, forces, validity,
health).

    brakesense monitor [--config FILE] [-i socketcan] [-c can0] [--json] [--duration S]

The summary (refreshed once a second) shows the latest values, each message's frame rate and age,
and the E2E errors (CRC, alive counter) the monitor found; ``--json`` prints one JSON object per
decoded frame instead (``{"t", "id", "name", "crc_ok", "counter_ok", "signals": {...}}``; NaN/SNA as
null).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque

from brakesense.estimation.modes import Mode
from brakesense.estimation.signal_checks import fault_names
from brakesense.service.config import STALE_GROUP_NAMES
from brakesense.service.frames import Frame
from brakesense.service.health import BusState
from brakesense.service.outputs import OutputDecoder, RecorderState, ServiceState
from brakesense.units import WHEELS

log = logging.getLogger("brakesense.monitor")


class MonitorState:
    """Decodes output frames and keeps what the summary shows (used by the CLI and the demo).

    :meth:`add`, :meth:`rate` and :meth:`summary` may be called from different threads (the demo
    adds from its receiving thread while the main thread renders); one lock keeps the arrival queues
    and latest values consistent between them. Read the other attributes (``dec`` counters,
    ``frames``) once the adding thread has stopped, as the demo does."""

    def __init__(self, cfg, data_time: bool = False) -> None:
        """``data_time``: rates per second of the frames' own time (a demo or replay faster than
        real time), not of the wall clock."""
        self.data_time = data_time
        self.data_arrivals: dict[str, deque] = {}
        self._newest_t = -(1 << 62)
        self.dec = OutputDecoder(cfg)
        self.names = {cid: entry[0] for cid, entry in self.dec.by_id.items()}
        self.latest: dict[str, object] = {}
        self.count: dict[str, int] = {n: 0 for n in self.names.values()}
        self.arrivals: dict[str, deque] = {n: deque() for n in self.names.values()}
        self.last_wall: dict[str, float] = {}
        self.frames = 0
        self._lock = threading.RLock()

    @property
    def ids(self) -> list[int]:
        return list(self.names)

    def add(self, f: Frame, wall: float | None = None):
        with self._lock:
            return self._add(f, wall)

    def _add(self, f: Frame, wall: float | None):
        d = self.dec.decode(f)
        if d is None:
            return None
        wall = time.monotonic() if wall is None else wall
        self.frames += 1
        self.latest[d.name] = d
        self.count[d.name] += 1
        a = self.arrivals[d.name]
        a.append(wall)
        while a and wall - a[0] > 2.0:
            a.popleft()
        if self.data_time:
            b = self.data_arrivals.setdefault(d.name, deque())
            b.append(f.t_us)
            while b and f.t_us - b[0] > 2_000_000:
                b.popleft()
            self._newest_t = max(self._newest_t, f.t_us)
        self.last_wall[d.name] = wall
        return d

    def rate(self, name: str, now: float) -> float:
        """Frames of ``name`` that arrived within the last second before ``now`` [1/s]
        (``data_time``: within the last second of data before its newest frame)."""
        with self._lock:
            if self.data_time:
                # within the last second of the newest data of any message:
                b = self.data_arrivals.get(name)
                newest = self._newest_t  # a message that stopped goes to 0
                return float(sum(1 for t in b if newest - t < 1_000_000)) if b else 0.0
            return float(sum(1 for t in self.arrivals[name] if now - t <= 1.0))

    def summary(self, now: float | None = None, title: str = "") -> str:
        with self._lock:
            return self._summary(now, title)

    def _summary(self, now: float | None, title: str) -> str:
        now = time.monotonic() if now is None else now
        lines = [f"brakesense monitor {title}".rstrip()]
        m = self.latest.get("BS_Mass")
        lines += ["  no brakesense frames yet"] if m is None else _mass_lines(m.values)
        lines.append("  wheel          " + "".join(f"{w:>9}" for w in WHEELS))
        for name, line in (
            ("BS_Mu", _mu_line),
            ("BS_BrakeForce", _fx_line),
            ("BS_WheelLoad", _fz_line),
            ("BS_Status", _status_line),
            ("BS_Diag", _diag_line),
        ):
            d = self.latest.get(name)
            if d is not None:
                lines.append(line(d.values))
        lines.append("  frames  " + " | ".join(self._rates(now)))
        lines.append(
            f"  errors  crc {self.dec.crc_errors}  counter {self.dec.counter_errors}  "
            f"length {self.dec.dlc_errors}  (*: not valid)"
        )
        return "\n".join(lines)

    def _rates(self, now: float) -> list[str]:
        """Each message's frame rate and the age of its latest frame (``-``: none yet)."""
        rates = []
        for name in self.count:
            if name in self.last_wall:
                age = (now - self.last_wall[name]) * 1e3
                unit = "/s of data" if self.data_time else "/s"
                rates.append(f"{name} {self.rate(name, now):.0f}{unit} age {age:.0f} ms")
            else:
                rates.append(f"{name} -")
        return rates


def _mass_lines(v: dict) -> list[str]:
    """BS_Mass: the mode, the brake, the mass and where it comes from, and any implausible
    inputs."""
    mode = v["Mode"]
    try:
        mode = Mode(int(mode)).name
    except (ValueError, TypeError):
        mode = str(mode)
    mass = "-" if not _fin(v["Mass"]) else f"{v['Mass']:.1f} kg"
    src = (
        "estimated"
        if v["MassValid"]
        else ("nominal: no suspension sensors" if v["MassNominal"] else "not yet valid")
    )
    v0 = "" if not _fin(v["V0"]) else f"  V0 {v['V0']:.1f} km/h"
    lines = [
        f"  mode {mode:<18} brake {'ON ' if v['BrakeActive'] else 'off'}  mass {mass} ({src}){v0}"
    ]
    faults = v.get("InputFaults")  # absent from an older or a user's output DBC
    if _fin(faults) and int(faults):
        lines.append(
            "  IMPLAUSIBLE INPUTS: "
            + ", ".join(fault_names(int(faults)))
            + " (estimates not valid)"
        )
    return lines


def _mu_line(v: dict) -> str:
    return (
        "  mu             "
        + "".join(_cell(v[f"Mu_{w}"], "{:.3f}", v[f"MuValid_{w}"]) for w in WHEELS)
        + (f"   age {v['MuAge']:.1f} s" if _fin(v["MuAge"]) else "   age -")
    )


def _fx_line(v: dict) -> str:
    return "  Fx [N]         " + "".join(
        _cell(v[f"Fx_{w}"], "{:.0f}", v[f"FxValid_{w}"]) for w in WHEELS
    )


def _fz_line(v: dict) -> str:
    return "  Fz [N]         " + "".join(_cell(v[f"Fz_{w}"], "{:.0f}", True) for w in WHEELS)


def _status_line(v: dict) -> str:
    stale = int(v["InputStale"])
    stale_s = ",".join(g for b, g in enumerate(STALE_GROUP_NAMES) if stale >> b & 1) or "-"
    return (
        f"  service {_enum(ServiceState, v['ServiceState'])}  late ticks {v['LateTicks']}  "
        f"frames dropped {v['FramesDropped']}  error frames {v['ErrorFrames']}  recorder "
        f"{_enum(RecorderState, v['RecorderState'])}  stale inputs {stale_s}"
    )


def _diag_line(v: dict) -> str:
    return (
        "  bus "
        f"{_enum(BusState, v['BusState'])}{'  ID CONFLICT' if v['IdConflict'] else ''}  "
        f"bad frames: length {v['DlcErrors']} range {v['RangeErrors']} nan "
        f"{v['NanErrors']} remote {v['RemoteFrames']} fd {v['FdFrames']}  missed "
        f"{v['MissedFrames']}  tx errors {v['TxErrors']}"
    )


def _fin(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def _cell(x, fmt: str, valid) -> str:
    s = "-" if not _fin(x) else fmt.format(x)
    return f"{s + ('' if valid else '*'):>9}"


def _enum(cls, v) -> str:
    try:
        return cls(int(v)).name
    except (ValueError, TypeError):
        return str(v)
