"""Synthetic CAN traffic from a simulated run: the sensor frames a car would send, per the service
config.

:func:`sensor_frames` turns a :class:`~brakesense.sim.engine.RunResult` into the frames of the input
messages of a service configuration (default: the shipped ``c_class_can`` on
``dbc/brakesense.dbc``), each message at its DBC cycle time (``GenMsgCycleTime``, overridable),
stamped with *data time*. The values are the simulator's sensor signals converted back through the
configuration's mapping (exact inverse of what the service applies), so the same generator makes
traffic for any DBC a configuration maps. Signals the configuration does not map carry their DBC
start value (``GenSigStartValue``, e.g. the ``*_Valid`` flags).

Timing model: message ``i`` (in CAN-ID order) is sent at ``phase_i + k * cycle`` with ``phase_i = i
ms`` (modulo the cycle), carries the sensor sample of that instant, and is stamped ``TX_DELAY_US``
later (the time one 8-byte frame takes on a 500 kbit/s bus). The brake switch closes above
``BRAKE_SWITCH_PA`` of master pressure. Several runs are written one after another, ``RUN_GAP_S``
apart (a gap that makes the service reset its estimator, as it does after any data-time jump of more
than 5 s).

``write_traffic`` writes them as a log (any format :mod:`brakesense.io.logs` writes);
``play_on_bus`` sends them to a python-can bus in real time.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from brakesense.errors import ConfigError
from brakesense.io.bus import play_frames
from brakesense.io.logs import write_frames
from brakesense.service.codec import MessageCodec, load_dbc
from brakesense.service.config import load_config
from brakesense.service.frames import Frame
from brakesense.units import BAR, WHEELS

log = logging.getLogger(__name__)

TX_DELAY_US = 250
BRAKE_SWITCH_PA = 1.0 * BAR
RUN_GAP_S = 10.0

# service input -> (sensor signal of the RunResult, wheel index or None)
SOURCES: dict[str, tuple[str, int | None]] = {
    "vx": ("vx_mps", None),
    "ax": ("ax_mps2", None),
    "ay": ("ay_mps2", None),
    "yaw_rate": ("yaw_rate_radps", None),
    "swa": ("swa_rad", None),
    "brake_pressure": ("p_master_Pa", None),
    **{f"wheel_speed_{w}": ("omega_radps", i) for i, w in enumerate(WHEELS)},
    **{f"deflection_{w}": ("defl_m", i) for i, w in enumerate(WHEELS)},
}


def _si_series(result, name: str) -> np.ndarray:
    if name == "brake_switch":
        return (np.asarray(result.sensors["p_master_Pa"], float) > BRAKE_SWITCH_PA).astype(float)
    key, idx = SOURCES[name]
    a = np.asarray(result.sensors[key], dtype=float)
    return a if idx is None else a[:, idx]


def _split(values: np.ndarray, layouts) -> list[np.ndarray]:
    """Physical value -> per-signal physical values whose sum reproduces it (coarse first, then
    finer)."""
    out = []
    rem = values.astype(float)
    for s in layouts:
        if s.kind == "identity" and not s.is_float:
            raw = np.round(rem)
        else:
            raw = np.round((rem - s.offset) / s.scale)
        lo = s.raw_lo if s.raw_lo is not None else (-(1 << (s.length - 1)) if s.signed else 0)
        hi = (
            s.raw_hi
            if s.raw_hi is not None
            else ((1 << (s.length - 1)) - 1 if s.signed else s.mask)
        )
        raw = np.clip(raw, lo, hi)
        phys = raw if s.kind == "identity" else raw * s.scale + s.offset
        out.append(phys)
        rem = rem - phys
    return out


def sensor_frames(
    result, config=None, *, cycles_ms: dict[str, float] | None = None, t0_s: float = 0.0
):
    """The input frames of ``config`` (default: shipped ``c_class_can``) for one run, sorted by
    time."""
    cfg = config if config is not None else load_config()
    db = load_dbc(cfg.dbc_path)
    by_msg: dict[str, list] = {}
    for spec in cfg.inputs.values():
        by_msg.setdefault(spec.message, []).append(spec)
    msgs = sorted((db.get_message_by_name(m) for m in by_msg), key=lambda m: m.frame_id)
    t = np.asarray(result.t_s, dtype=float)
    dt = float(t[1] - t[0]) if len(t) > 1 else 1e-3
    t_end = float(t[-1])
    cycles_ms = dict(cycles_ms or {})
    unknown = sorted(set(cycles_ms) - set(by_msg))
    if unknown:
        raise ConfigError(
            f"cycles_ms names {unknown[0]!r}, which is not an input message; input messages: "
            f"{', '.join(sorted(by_msg))}"
        )
    frames = []
    for i, msg in enumerate(msgs):
        cycle = float(cycles_ms.get(msg.name) or msg.cycle_time or 10.0)
        phase = float(i % max(1, int(cycle)))
        t_nom = np.arange(phase, t_end * 1e3 + 1e-9, cycle) * 1e-3
        k = np.clip(np.round(t_nom / dt).astype(int), 0, len(t) - 1)
        mc = MessageCodec(msg)
        cols: dict[str, np.ndarray] = {}
        for spec in by_msg[msg.name]:
            si = _si_series(result, spec.name)[k]
            if spec.name == "brake_switch":
                on = spec.on_values[0] if spec.on_values else 1.0
                phys = [np.where(si > 0.5, on, 0.0)]
            else:
                phys = _split(
                    (si - spec.bias) / spec.scale,
                    [mc.layouts[mc.signal_names.index(s)] for s in spec.signals],
                )
            for name, col in zip(spec.signals, phys):
                cols[name] = col
        n = len(k)
        lists = []
        for s in msg.signals:
            if s.name in cols:
                lists.append(cols[s.name].tolist())
            else:
                init = s.initial if s.initial is not None else 0
                init = getattr(init, "value", init)
                lists.append([init] * n)
        enc = mc.encode_tuple
        # stamped at the instant of the sample it carries (for a cycle that is not a multiple of dt,
        # t_nom falls between samples and k rounds it to one)
        stamps = (np.round((t0_s + t[k]) * 1e6).astype(np.int64) + TX_DELAY_US).tolist()
        cid, ext = msg.frame_id, bool(msg.is_extended_frame)
        for j, row in enumerate(zip(*lists)):
            frames.append(Frame(stamps[j], cid, enc(*row), ext))
    frames.sort(key=lambda f: (f.t_us, f.can_id))
    return frames


def frames_for_results(results, config=None, **kw):
    """Frames of several runs back to back, ``RUN_GAP_S`` apart."""
    out = []
    t0 = 0.0
    for r in results:
        out += sensor_frames(r, config, t0_s=t0, **kw)
        t0 += float(r.t_s[-1]) + RUN_GAP_S
    return out


def write_traffic(results, path: str | Path, config=None) -> int:
    """The runs' sensor frames as a log of ``path``'s format
    (:func:`brakesense.io.logs.write_frames`: ``candump -L`` ``.log``, an MCAP with the frames on
    ``/can/rx``, ...); returns how many."""
    meta = {"source": "brakesense simulate", "runs": str(len(results))}
    return write_frames(path, frames_for_results(results, config), metadata=meta)


def play_on_bus(result, spec: str = "virtual:ch0", *, config=None, frames=None, **kw) -> int:
    """Send a run's sensor frames (or ``frames``) on a bus
    (:func:`brakesense.io.bus.play_frames`)."""
    return play_frames(frames if frames is not None else sensor_frames(result, config), spec, **kw)


def summary(frames) -> dict[int, int]:
    """Frames per CAN ID (diagnostics, tests)."""
    out: dict[int, int] = {}
    for f in frames:
        out[f.can_id] = out.get(f.can_id, 0) + 1
    return out


__all__ = [
    "sensor_frames",
    "frames_for_results",
    "write_traffic",
    "play_on_bus",
    "summary",
]
