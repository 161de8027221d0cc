"""Estimate and status frames: encoding (service side) and decoding with E2E checks (monitor, tests).

The frames are the ``BS_*`` messages of ``dbc/brakesense.dbc`` (see its comments for the signals and the
E2E scheme) with the CAN IDs of the configuration's ``[output.ids]``. Every frame carries an alive counter
(0..14, per message) and a CRC-8/SAE-J1850 over its data ID and payload (:class:`~.codec.E2EProtector`).
NaN estimates are sent as the signal's SNA raw value; values outside a signal's range saturate.
"""

from __future__ import annotations

import math
from enum import IntEnum

from brakesense.service.codec import E2EProtector, MessageCodec, load_dbc
from brakesense.service.config import DIAG_MESSAGE, OUTPUT_MESSAGES, STATUS_MESSAGE, ServiceConfig
from brakesense.service.frames import Frame
from brakesense.vehicle import WHEELS, ConfigError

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


class _Out:
    __slots__ = ("name", "codec", "e2e", "can_id", "extended", "counter")

    def __init__(self, name: str, codec: MessageCodec, e2e: E2EProtector, can_id: int, extended: bool) -> None:
        self.name = name
        self.codec = codec
        self.e2e = e2e
        self.can_id = can_id
        self.extended = extended
        self.counter = 0


def _prepare(cfg: ServiceConfig) -> dict[str, tuple[MessageCodec, E2EProtector, int]]:
    db = load_dbc(cfg.output.dbc_path)
    out = {}
    names = [*OUTPUT_MESSAGES, STATUS_MESSAGE] + ([DIAG_MESSAGE] if DIAG_MESSAGE in cfg.output.ids else [])
    for name in names:
        msg = db.get_message_by_name(name)
        mc = MessageCodec(msg)
        attr = msg.dbc.attributes.get("BS_E2E_DataID") if msg.dbc is not None else None
        if attr is None:
            raise ConfigError(f"output DBC: message {name} lacks the BS_E2E_DataID attribute; use dbc/brakesense.dbc")
        crc = next((s for s in mc.layouts if s.name == "CRC"), None)
        if crc is None or crc.length != 8 or crc.pos % 8 or crc.big_endian:
            raise ConfigError(f"output DBC: message {name} needs an 8-bit byte-aligned Intel signal 'CRC'")
        if "AliveCounter" not in mc.signal_names:
            raise ConfigError(f"output DBC: message {name} needs a signal 'AliveCounter'")
        out[name] = (mc, E2EProtector(int(attr.value), crc.pos // 8, mc.length), cfg.output.ids[name])
    return out


class OutputEncoder:
    """Builds the estimate frames from an :class:`~brakesense.estimation.pipeline.Estimate`."""

    def __init__(self, cfg: ServiceConfig) -> None:
        ext = cfg.output.extended_ids
        self.msgs = {name: _Out(name, mc, e2e, cid, ext) for name, (mc, e2e, cid) in _prepare(cfg).items()}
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

    def estimate_frames(self, e, t_us: int, out: list) -> None:
        mass, mu_m, fx_m, fz_m = self._est
        v0 = e.v0_mps
        out.append(self._frame(mass, {
            "Mode": int(e.state), "Mass": e.mass_kg, "MassValid": int(e.mass_valid), "MassActive": int(e.mass_active),
            "BrakeActive": int(e.brake_active), "MassNominal": self.mass_nominal,
            "BrakeSwitchOnly": self.switch_only, "V0": v0 * 3.6 if v0 == v0 else NAN}, t_us))
        mu = e.mu.tolist()
        mv = e.mu_valid.tolist()
        ages = e.mu_age_s.tolist()
        age = max(ages)
        if not age <= MU_AGE_MAX_S:
            age = NAN
        d = {"MuAge": age}
        for i, w in enumerate(WHEELS):
            d[f"Mu_{w}"] = mu[i]
            d[f"MuValid_{w}"] = int(mv[i])
        out.append(self._frame(mu_m, d, t_us))
        fx = e.fx_N.tolist()
        fv = e.fx_valid.tolist()
        d = {}
        for i, w in enumerate(WHEELS):
            d[f"Fx_{w}"] = fx[i]
            d[f"FxValid_{w}"] = int(fv[i])
        out.append(self._frame(fx_m, d, t_us))
        fz = e.fz_N.tolist()
        fl = e.wheel_flags.tolist()
        d = {}
        for i, w in enumerate(WHEELS):
            d[f"Fz_{w}"] = fz[i]
            d[f"FzExtrap_{w}"] = 1 if fl[i] & _FZ_EXTRAPOLATED else 0
        out.append(self._frame(fz_m, d, t_us))

    def status_frame(self, t_us: int, state: int, late_ticks: int, dropped: int, error_frames: int,
                     recorder_state: int, stale_mask: int) -> Frame:
        return self._frame(self._status, {
            "ServiceState": int(state), "LateTicks": late_ticks & 0xFFFF, "FramesDropped": dropped & 0xFFFF,
            "ErrorFrames": error_frames & 0xFF, "RecorderState": int(recorder_state), "InputStale": stale_mask & 0x3F,
        }, t_us)

    def diag_frame(self, t_us: int, bus_state: int, id_conflict: bool, errors: dict, missed: int,
                   tx_errors: int) -> Frame | None:
        """BS_Diag (None when the output DBC has no BS_Diag): per-kind bad-frame counters and bus health."""
        o = self._diag
        if o is None:
            return None
        return self._frame(o, {
            "BusState": int(bus_state), "IdConflict": 1 if id_conflict else 0, "DlcErrors": errors["dlc"] & 0xFF,
            "RangeErrors": errors["range"] & 0xFF, "NanErrors": errors["nan"] & 0xFF,
            "RemoteFrames": errors["remote_frame"] & 0xF, "FdFrames": errors["fd"] & 0xF,
            "MissedFrames": missed & 0xFF, "TxErrors": tx_errors & 0xFF}, t_us)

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
        vals = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in self.values.items()}
        return {"t": self.t_us * 1e-6, "id": self.can_id, "name": self.name, "crc_ok": self.crc_ok,
                "counter_ok": self.counter_ok, "signals": vals}


class OutputDecoder:
    """Decodes brakesense's frames: SNA raw values -> NaN, CRC and alive-counter sequence checked."""

    def __init__(self, cfg: ServiceConfig) -> None:
        self.by_id: dict[int, tuple[str, MessageCodec, E2EProtector, dict[str, float]]] = {}
        for name, (mc, e2e, cid) in _prepare(cfg).items():
            sna = {}
            for s in mc.layouts:
                if s.sna_raw is not None:
                    sna[s.name] = s.sna_raw if s.kind == "identity" else s.sna_raw * s.scale + s.offset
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
