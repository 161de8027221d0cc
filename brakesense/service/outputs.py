"""Estimate and status frames: encoding (service side) and decoding with E2E checks (monitor,
tests).

The frames are the ``BS_*`` messages of ``dbc/brakesense.dbc`` (see its comments for the signals and
the E2E scheme) with the CAN IDs of the configuration's ``[output.ids]``. Every frame carries an
alive counter (0..14, per message) and a CRC-8/SAE-J1850 over its data ID and payload
(:class:`~.codec.E2EProtector`). NaN or infinite estimates are sent as the signal's SNA raw value;
finite values outside a signal's range saturate.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import IntEnum

from brakesense.errors import ConfigError
from brakesense.service.codec import E2EProtector, MessageCodec, load_dbc
from brakesense.service.config import DIAG_MESSAGE, OUTPUT_MESSAGES, STATUS_MESSAGE, ServiceConfig
from brakesense.service.frames import Frame
from brakesense.units import WHEELS

NAN = math.nan
_FZ_EXTRAPOLATED = 8  # WheelFlag.FZ_EXTRAPOLATED (brakesense.estimation.pipeline)
MU_AGE_MAX_S = 25.4


class ServiceState(IntEnum):
    INIT = 0
    RUNNING = 1
    DEGRADED = 2
    STOPPING = 3
    FAULT = 4


class RecorderState(IntEnum):
    OFF = 0
    RECORDING = 1
    ERROR = 2
    DROPPING = 3


# The estimate frames' values, in the order OutputEncoder.estimate_frames builds them (every 10 ms:
# a tuple in a fixed order to a generated positional encoder, instead of a dict per frame and a
# lookup per signal).
_EST_SIGNALS = {
    "BS_Mass": (
        "Mode",
        "Mass",
        "MassValid",
        "MassActive",
        "BrakeActive",
        "MassNominal",
        "BrakeSwitchOnly",
        "V0",
        "InputFaults",
    ),
    "BS_Mu": ("MuAge", *(f"Mu_{w}" for w in WHEELS), *(f"MuValid_{w}" for w in WHEELS)),
    "BS_BrakeForce": (*(f"Fx_{w}" for w in WHEELS), *(f"FxValid_{w}" for w in WHEELS)),
    "BS_WheelLoad": (*(f"Fz_{w}" for w in WHEELS), *(f"FzExtrap_{w}" for w in WHEELS)),
}
_E2E_SIGNALS = ("AliveCounter", "CRC")


class _Out:
    __slots__ = (
        "name",
        "codec",
        "e2e",
        "can_id",
        "extended",
        "counter",
        "positional",
        "zeros",
        "counter_at",
    )

    def __init__(
        self, name: str, codec: MessageCodec, e2e: E2EProtector, can_id: int, extended: bool
    ) -> None:
        self.name = name
        self.codec = codec
        self.e2e = e2e
        self.can_id = can_id
        self.extended = extended
        self.counter = 0
        alive = next(s for s in codec.layouts if s.name == "AliveCounter")
        self.counter_at = (alive.pos // 8, alive.pos % 8)  # (byte, shift): checked in _prepare
        # (*values, counter, crc, *zeros): _positional_codec
        self.positional: Callable[..., bytes] | None = None
        self.zeros: tuple[int, ...] = ()
        names = _EST_SIGNALS.get(name)
        if names is not None and set(names) <= set(codec.signal_names):
            self.positional, self.zeros = _positional_codec(codec, names)


def _positional_codec(
    codec: MessageCodec, names: tuple[str, ...]
) -> tuple[Callable[..., bytes], tuple[int, ...]]:
    """A codec of ``codec``'s message taking ``names``, the E2E signals and then every other signal
    of the message positionally; the other signals get 0, as ``MessageCodec.encode`` gives a signal
    missing from its dict, so both encodings produce the same bytes."""
    rest = tuple(n for n in codec.signal_names if n not in names and n not in _E2E_SIGNALS)
    mc = MessageCodec(codec.message, (*names, *_E2E_SIGNALS, *rest))
    return mc.encode_tuple, (0,) * len(rest)


def _prepare(cfg: ServiceConfig) -> dict[str, tuple[MessageCodec, E2EProtector, int]]:
    db = load_dbc(cfg.output.dbc_path)
    out = {}
    names = [*OUTPUT_MESSAGES, STATUS_MESSAGE] + (
        [DIAG_MESSAGE] if DIAG_MESSAGE in cfg.output.ids else []
    )
    for name in names:
        msg = db.get_message_by_name(name)
        mc = MessageCodec(msg)
        attr = msg.dbc.attributes.get("BS_E2E_DataID") if msg.dbc is not None else None
        if attr is None:
            raise ConfigError(
                f"output DBC: message {name} lacks the BS_E2E_DataID attribute; use "
                "dbc/brakesense.dbc"
            )
        crc = next((s for s in mc.layouts if s.name == "CRC"), None)
        if crc is None or crc.length != 8 or crc.pos % 8 or crc.big_endian:
            raise ConfigError(
                f"output DBC: message {name} needs an 8-bit byte-aligned Intel signal 'CRC'"
            )
        alive = next((s for s in mc.layouts if s.name == "AliveCounter"), None)
        if alive is None or alive.big_endian or alive.length != 4 or alive.pos % 8 + 4 > 8:
            raise ConfigError(
                f"output DBC: message {name} needs a 4-bit Intel signal 'AliveCounter' inside one "
                "byte"
            )
        out[name] = (
            mc,
            E2EProtector(int(attr.value), crc.pos // 8, mc.length),
            cfg.output.ids[name],
        )
    return out


class OutputEncoder:
    """Builds the estimate frames from an :class:`~brakesense.estimation.pipeline.Estimate`."""

    def __init__(self, cfg: ServiceConfig) -> None:
        ext = cfg.output.extended_ids
        self.msgs = {
            name: _Out(name, mc, e2e, cid, ext) for name, (mc, e2e, cid) in _prepare(cfg).items()
        }
        self.mass_nominal = 0 if cfg.has_suspension else 1
        self.switch_only = 1 if cfg.brake_switch_only else 0
        self._est = [self.msgs[n] for n in OUTPUT_MESSAGES]
        self._status = self.msgs[STATUS_MESSAGE]
        self._diag = self.msgs.get(DIAG_MESSAGE)

    def _frame(self, o: _Out, values: dict, t_us: int) -> Frame:
        values["AliveCounter"] = o.counter
        o.counter = o.counter + 1 if o.counter < 14 else 0
        values["CRC"] = 0
        payload = bytearray(o.codec.encode(values))
        return Frame(t_us, o.can_id, o.e2e.protect(payload), o.extended)

    def _frame_values(self, o: _Out, values: tuple, t_us: int) -> Frame:
        """Like :meth:`_frame` from the values of ``_EST_SIGNALS[o.name]`` in order (same bytes)."""
        # an output DBC without some of our signals: the dict path ignores them
        if o.positional is None:
            return self._frame(o, dict(zip(_EST_SIGNALS[o.name], values)), t_us)
        c = o.counter
        o.counter = c + 1 if c < 14 else 0
        payload = bytearray(o.positional(*values, c, 0, *o.zeros))
        return Frame(t_us, o.can_id, o.e2e.protect(payload), o.extended)

    def estimate_frames(self, e, t_us: int, out: list) -> None:
        """The four estimate frames of estimate ``e`` at data time ``t_us``, appended to ``out``."""
        mass, mu_m, fx_m, fz_m = self._est
        frame = self._frame_values
        v0 = e.v0_mps
        out.append(
            frame(
                mass,
                (
                    int(e.state),
                    e.mass_kg,
                    int(e.mass_valid),
                    int(e.mass_active),
                    int(e.brake_active),
                    self.mass_nominal,
                    self.switch_only,
                    v0 * 3.6 if v0 == v0 else NAN,
                    e.input_faults & 0xFF,
                ),
                t_us,
            )
        )
        age = max(e.mu_age_s.tolist())
        if not age <= MU_AGE_MAX_S:
            age = NAN
        # the valid flags go in as Python bools (tolist): an integer signal encodes round(True) = 1,
        # as int(True)
        out.append(frame(mu_m, (age, *e.mu.tolist(), *e.mu_valid.tolist()), t_us))
        out.append(frame(fx_m, (*e.fx_N.tolist(), *e.fx_valid.tolist()), t_us))
        extrap = [1 if f & _FZ_EXTRAPOLATED else 0 for f in e.wheel_flags.tolist()]
        out.append(frame(fz_m, (*e.fz_N.tolist(), *extrap), t_us))

    def status_frame(
        self,
        t_us: int,
        state: int,
        late_ticks: int,
        dropped: int,
        error_frames: int,
        recorder_state: int,
        stale_mask: int,
    ) -> Frame:
        return self._frame(
            self._status,
            {
                "ServiceState": int(state),
                "LateTicks": late_ticks & 0xFFFF,
                "FramesDropped": dropped & 0xFFFF,
                "ErrorFrames": error_frames & 0xFF,
                "RecorderState": int(recorder_state),
                "InputStale": stale_mask & 0x3F,
            },
            t_us,
        )

    def diag_frame(
        self,
        t_us: int,
        bus_state: int,
        id_conflict: bool,
        errors: dict,
        missed: int,
        tx_errors: int,
    ) -> Frame | None:
        """BS_Diag (None when the output DBC has no BS_Diag): per-kind bad-frame counters and bus
        health."""
        o = self._diag
        if o is None:
            return None
        return self._frame(
            o,
            {
                "BusState": int(bus_state),
                "IdConflict": 1 if id_conflict else 0,
                "DlcErrors": errors["dlc"] & 0xFF,
                "RangeErrors": errors["range"] & 0xFF,
                "NanErrors": errors["nan"] & 0xFF,
                "RemoteFrames": errors["remote_frame"] & 0xF,
                "FdFrames": errors["fd"] & 0xF,
                "MissedFrames": missed & 0xFF,
                "TxErrors": tx_errors & 0xFF,
            },
            t_us,
        )

    def recount(self, frames: list[Frame], unsent: dict[tuple[int, bool], int]) -> list[Frame]:
        """``frames`` (in order) after ``unsent[key]`` older frames of ID ``key`` were left unsent:
        each later frame of such an ID gets the alive counter (and CRC) it has when those frames
        never existed, and the encoder goes on from there, so the counter steps +1 per transmission
        (AUTOSAR E2E profile 1: a receiver reads a counter jump as lost frames). Frames of other IDs
        are returned unchanged."""
        by_key = {(o.can_id, o.extended): o for o in self.msgs.values()}
        out = []
        for f in frames:
            n = unsent.get((f.can_id, f.is_extended), 0)
            o = by_key.get((f.can_id, f.is_extended))
            if n == 0 or o is None:
                out.append(f)
                continue
            k, shift = o.counter_at
            payload = bytearray(f.data)
            c = ((payload[k] >> shift & 0xF) - n) % 15
            payload[k] = payload[k] & ~(0xF << shift) & 0xFF | c << shift
            out.append(f._replace(data=o.e2e.protect(payload)))
        for key, n in unsent.items():
            o = by_key.get(key)
            if o is not None and n:
                o.counter = (o.counter - n) % 15
        return out

    @property
    def ids(self) -> dict[str, int]:
        return {n: o.can_id for n, o in self.msgs.items()}

    @property
    def keys(self) -> set[tuple[int, bool]]:
        """(CAN ID, extended) of every frame brakesense may send."""
        return {(o.can_id, o.extended) for o in self.msgs.values()}


class DecodedOutput:
    __slots__ = ("t_us", "name", "can_id", "values", "crc_ok", "counter_ok")

    def __init__(self, t_us, name, can_id, values, crc_ok, counter_ok) -> None:
        self.t_us = t_us
        self.name = name
        self.can_id = can_id
        self.values = values
        self.crc_ok = crc_ok
        self.counter_ok = counter_ok

    def as_dict(self) -> dict:
        vals = {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in self.values.items()
        }
        return {
            "t": self.t_us * 1e-6,
            "id": self.can_id,
            "name": self.name,
            "crc_ok": self.crc_ok,
            "counter_ok": self.counter_ok,
            "signals": vals,
        }


class OutputDecoder:
    """Decodes brakesense's frames: SNA raw values -> NaN, CRC and alive-counter sequence
    checked."""

    def __init__(self, cfg: ServiceConfig) -> None:
        self.by_id: dict[int, tuple[str, MessageCodec, E2EProtector, dict[str, float]]] = {}
        for name, (mc, e2e, cid) in _prepare(cfg).items():
            sna = {}
            for s in mc.layouts:
                if s.sna_raw is not None:
                    sna[s.name] = (
                        s.sna_raw if s.kind == "identity" else s.sna_raw * s.scale + s.offset
                    )
            self.by_id[cid] = (name, mc, e2e, sna)
        self.last_counter: dict[int, int] = {}
        self.crc_errors = 0
        self.counter_errors = 0
        self.dlc_errors = 0

    @property
    def ids(self) -> list[int]:
        return list(self.by_id)

    def decode(self, f: Frame) -> DecodedOutput | None:
        entry = self.by_id.get(f.can_id)
        if entry is None or f.is_error or f.is_remote:
            return None
        name, mc, e2e, sna = entry
        if len(f.data) != mc.length:
            self.dlc_errors += 1
            return None
        vals = mc.decode(f.data)
        for k, v in sna.items():
            if vals[k] == v:
                vals[k] = NAN
        crc_ok = e2e.check(f.data)
        if not crc_ok:
            self.crc_errors += 1
        c = vals["AliveCounter"]
        last = self.last_counter.get(f.can_id)
        counter_ok = last is None or c == (last + 1) % 15
        if not counter_ok:
            self.counter_errors += 1
        self.last_counter[f.can_id] = c
        return DecodedOutput(f.t_us, name, f.can_id, vals, crc_ok, counter_ok)
