"""Compact binary records: the per-tick inputs and estimates and the CAN frames as protobuf
messages.

Foxglove decodes protobuf natively from the schema MCAP carries (a serialized ``FileDescriptorSet``,
schema encoding ``protobuf``), so the recording's busiest channels need no JSON at all. Each message
has a fixed layout (every field written, numbers as ``double``/``fixed32``/``fixed64``, booleans and
the mode as one-byte varints, the per-wheel arrays as packed fields of four), so a record is encoded
with one ``struct.pack`` of a format made once, no per-value Python formatting, and decoded by one
``struct.unpack``; ``protobuf``'s own parser reads the same bytes (``tests/test_records_pb.py``
holds both to each other and to the descriptor). A value that is not available is NaN (protobuf
doubles carry it; JSON wrote null).

The descriptor is built with ``google.protobuf`` only where the schema is (re)generated
(``.venv/bin/python -m brakesense.io.records_pb`` writes
``brakesense/data/schemas/records.fds``); the daemon reads the shipped bytes and needs no protobuf
package.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from brakesense.estimation.modes import MODE_NAMES
from brakesense.service.core import estimate_record
from brakesense.service.frames import Frame

PACKAGE = "brakesense.pb"
FDS_PATH = Path(__file__).resolve().parent.parent / "data" / "schemas" / "records.fds"

# (name, kind) in field-number order; kinds: d double, b bool, e Mode enum, u fixed32, q fixed64,
# D4 four packed doubles, B4 four packed bools, U4 four packed fixed32
INPUT_FIELDS = (
    ("t_us", "q"),
    ("vx_mps", "d"),
    ("ax_mps2", "d"),
    ("ay_mps2", "d"),
    ("yaw_rate_radps", "d"),
    ("swa_rad", "d"),
    ("omega_radps", "D4"),
    ("brake_on", "b"),
    ("brake_pressure_Pa", "d"),
    ("deflection_m", "D4"),
    ("brake_valid", "b"),
    ("vx_age_s", "d"),
    ("omega_age_s", "D4"),
    ("stale", "u"),
)
ESTIMATE_FIELDS = (
    ("t_us", "q"),
    ("state", "e"),
    ("mass_kg", "d"),
    ("mass_valid", "b"),
    ("mass_active", "b"),
    ("brake_active", "b"),
    ("window_ready", "b"),
    ("v0_mps", "d"),
    ("mu", "D4"),
    ("mu_valid", "B4"),
    ("mu_age_s", "D4"),
    ("mu_used", "D4"),
    ("fx_N", "D4"),
    ("fx_valid", "B4"),
    ("fz_N", "D4"),
    ("slip", "D4"),
    ("wheel_flags", "U4"),
    ("input_faults", "u"),
)
FRAME_FIELDS = (
    ("t_us", "q"),
    ("id", "u"),
    ("ext", "b"),
    ("rtr", "b"),
    ("err", "b"),
    ("fd", "b"),
    ("dlc", "u"),
    ("data", "bytes"),
)
MESSAGES = {"Inputs": INPUT_FIELDS, "Estimate": ESTIMATE_FIELDS, "CanFrame": FRAME_FIELDS}

_WIRE = {"d": 1, "q": 1, "u": 5, "b": 0, "e": 0, "D4": 2, "B4": 2, "U4": 2, "bytes": 2}
_VALUE = {"d": "d", "q": "Q", "u": "I", "b": "B", "e": "B", "D4": "B4d", "B4": "B4B", "U4": "B4I"}
_LEN = {"D4": 32, "B4": 4, "U4": 16}


def _varint(v: int) -> bytes:
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _pieces(fields) -> list[tuple[str, int, str, str]]:
    """(name, tag, tag format, value format) of each field of a fixed-layout message up to a
    trailing bytes field: the tag as the little-endian integer of its varint bytes (one byte for
    field numbers up to 15, two above), so a pack writes it as a number, not as a bytes object."""
    out = []
    for number, (name, kind) in enumerate(fields, 1):
        if kind == "bytes":
            break
        tag = _varint(number << 3 | _WIRE[kind])
        out.append(
            (name, int.from_bytes(tag, "little"), "B" if len(tag) == 1 else "H", _VALUE[kind])
        )
    return out


def _layout(fields) -> tuple[struct.Struct, tuple[int, ...]]:
    """The struct of a fixed-layout message (without a trailing bytes field) and its tags."""
    pieces = _pieces(fields)
    return struct.Struct("<" + "".join(tf + vf for _, _, tf, vf in pieces)), tuple(
        tag for _, tag, _, _ in pieces
    )


_IN, _IN_TAGS = _layout(INPUT_FIELDS)
_EST, _EST_TAGS = _layout(ESTIMATE_FIELDS)
_FRAME, _FRAME_TAGS = _layout(FRAME_FIELDS)
_DATA_TAG = (len(FRAME_FIELDS) << 3) | 2  # field 8: one byte
# the data field's tag and length (a varint) for each payload length up to CAN FD's 64 bytes; a
# longer one (a damaged log's line) is written as its varint says
_DATA_HEADS = tuple(bytes((_DATA_TAG, n)) for n in range(65))
_IN_PACK = _IN.pack
_EST_PACK = _EST.pack
_FRAME_PACK = _FRAME.pack


def encode_inputs(rec: tuple) -> bytes:
    """An ``in`` record (``core.input_record``) as an ``Inputs`` message."""
    _, t_us, vx, ax, ay, yaw, swa, om, brake_on, bp, defl, bvalid, vx_age, om_age, stale = rec
    g = _IN_TAGS
    return _IN_PACK(
        g[0],
        t_us if t_us > 0 else 0,
        g[1],
        vx,
        g[2],
        ax,
        g[3],
        ay,
        g[4],
        yaw,
        g[5],
        swa,
        g[6],
        32,
        *om,
        g[7],
        1 if brake_on else 0,
        g[8],
        bp,
        g[9],
        32,
        *defl,
        g[10],
        1 if bvalid else 0,
        g[11],
        vx_age,
        g[12],
        32,
        *om_age,
        g[13],
        stale,
    )


def encode_estimate(rec: tuple) -> bytes:
    """An ``est`` record (``core.estimate_record``) as an ``Estimate`` message."""
    (
        _,
        t_us,
        state,
        mass,
        mvalid,
        mactive,
        bactive,
        ready,
        v0,
        mu,
        mu_valid,
        mu_age,
        mu_used,
        fx,
        fx_valid,
        fz,
        slip,
        flags,
        faults,
    ) = rec
    g = _EST_TAGS
    return _EST_PACK(
        g[0],
        t_us if t_us > 0 else 0,
        g[1],
        state,
        g[2],
        mass,
        g[3],
        mvalid,
        g[4],
        mactive,
        g[5],
        bactive,
        g[6],
        ready,
        g[7],
        v0,
        g[8],
        32,
        *mu,
        g[9],
        4,
        *mu_valid,
        g[10],
        32,
        *mu_age,
        g[11],
        32,
        *mu_used,
        g[12],
        32,
        *fx,
        g[13],
        4,
        *fx_valid,
        g[14],
        32,
        *fz,
        g[15],
        32,
        *slip,
        g[16],
        16,
        *flags,
        g[17],
        faults,
    )


def encode_frame(f: Frame) -> bytes:
    """A CAN frame as a ``CanFrame`` message."""
    g = _FRAME_TAGS
    n = len(f.data)
    return (
        _FRAME_PACK(
            g[0],
            f.t_us if f.t_us > 0 else 0,
            g[1],
            f.can_id,
            g[2],
            f.is_extended,
            g[3],
            f.is_remote,
            g[4],
            f.is_error,
            g[5],
            f.is_fd,
            g[6],
            n,
        )
        + (_DATA_HEADS[n] if n < 65 else bytes((_DATA_TAG,)) + _varint(n))
        + f.data
    )


# the Estimate's per-wheel fields that live in TickRecords' message bytes (numpy dtype by kind);
# wheel_flags (uint8 in the Estimate, fixed32 here) is packed on each tick
_PLACED = {"D4": "<f8", "B4": "?"}
_PLACED_ORDER = ("mu", "mu_valid", "mu_age_s", "mu_used", "fx_N", "fx_valid", "fz_N", "slip")


class TickRecords:
    """The service core's per-tick ``in`` and ``est`` records, encoded at the tick: ``(kind, data
    time in us, message bytes)``, which the recorder writes as they are.

    The estimate's per-wheel arrays are placed in the ``Estimate`` message's own bytes
    (``Estimator.place_wheel_arrays``): the estimator's tick writes its values there, and encoding
    an estimate packs its scalars and copies the buffer, instead of converting some forty values
    (``benchmarks/run.py`` section 4 times both ways, in isolation and in the service core). An
    estimate whose arrays are not the placed ones (another estimator's, or arrays placed since) is
    encoded from its own values through :func:`encode_estimate`: slower, never wrong, the placed
    buffer untouched."""

    def __init__(self, estimator=None) -> None:
        pieces = _pieces(ESTIMATE_FIELDS)
        buf = bytearray(_EST.size)
        self._buf = buf
        offsets: dict[str, int] = {}
        pos = 0
        for name, tag, tf, vf in pieces:
            struct.pack_into("<" + tf, buf, pos, tag)
            pos += struct.calcsize("<" + tf)
            offsets[name] = pos  # the value (for an array: its length byte)
            pos += struct.calcsize("<" + vf)
        self.arrays = {}
        for name, kind in ESTIMATE_FIELDS:
            if kind in _LEN:
                buf[offsets[name]] = _LEN[kind]
            if kind in _PLACED:
                self.arrays[name] = np.frombuffer(
                    buf, dtype=_PLACED[kind], count=4, offset=offsets[name] + 1
                )
        # t_us .. v0_mps (fields before the first array), then wheel_flags and input_faults
        n_head = next(i for i, (_, k) in enumerate(ESTIMATE_FIELDS) if k in _LEN)
        self._head = struct.Struct("<" + "".join(tf + vf for _, _, tf, vf in pieces[:n_head]))
        self._head_tags = tuple(tag for _, tag, _, _ in pieces[:n_head])
        assert dict(ESTIMATE_FIELDS)["wheel_flags"] == "U4" and pieces[-1][0] == "input_faults"
        _, ftag, ftf, fvf = pieces[-1]
        self._tail = struct.Struct("<" + _VALUE["U4"] + ftf + fvf)
        self._tail_at = offsets["wheel_flags"]
        self._faults_tag = ftag
        # the estimate whose arrays are this buffer's (None: none placed)
        self._placed = None
        place = getattr(estimator, "place_wheel_arrays", None)
        if place is not None:
            place(self.arrays)
            self._placed = estimator.estimate
        # (mu, mu_valid, mu_age_s, mu_used, fx_N, fx_valid, fz_N, slip): read each tick in place
        self._a = tuple(self.arrays.values())
        assert tuple(self.arrays) == _PLACED_ORDER

    def inputs(self, t_us: int, s, stale: int) -> tuple[str, int, bytes]:
        """The ``in`` record of sample ``s`` (an ``Inputs`` message, as :func:`encode_inputs`)."""
        # encode_inputs' pack, read from the sample instead of a tuple (no tuple, no call between);
        # tests/test_records_pb.py holds the two equal on every tick of a braking run
        g = _IN_TAGS
        return (
            "in",
            t_us,
            _IN_PACK(
                g[0],
                t_us if t_us > 0 else 0,
                g[1],
                s.vx_mps,
                g[2],
                s.ax_mps2,
                g[3],
                s.ay_mps2,
                g[4],
                s.yaw_rate_radps,
                g[5],
                s.swa_rad,
                g[6],
                32,
                *s.omega_radps,
                g[7],
                1 if s.brake_on else 0,
                g[8],
                s.brake_pressure_Pa,
                g[9],
                32,
                *s.deflection_m,
                g[10],
                1 if s.brake_valid else 0,
                g[11],
                s.vx_age_s,
                g[12],
                32,
                *s.omega_age_s,
                g[13],
                stale,
            ),
        )

    def estimate(self, t_us: int, e) -> tuple[str, int, bytes]:
        """The ``est`` record of estimate ``e`` (an ``Estimate`` message, as
        :func:`encode_estimate`)."""
        a = self._a
        if (
            e is not self._placed
            or e.mu is not a[0]
            or e.mu_valid is not a[1]
            or e.mu_age_s is not a[2]
            or e.mu_used is not a[3]
            or e.fx_N is not a[4]
            or e.fx_valid is not a[5]
            or e.fz_N is not a[6]
            or e.slip is not a[7]
        ):
            # not (or no longer) the placed estimate: encoded from its values, the buffer (the
            # placed estimator's output) untouched
            return ("est", t_us, encode_estimate(estimate_record(t_us, e)))
        buf = self._buf
        g = self._head_tags
        self._head.pack_into(
            buf,
            0,
            g[0],
            t_us if t_us > 0 else 0,
            g[1],
            e.state,
            g[2],
            e.mass_kg,
            g[3],
            e.mass_valid,
            g[4],
            e.mass_active,
            g[5],
            e.brake_active,
            g[6],
            e.window_ready,
            g[7],
            e.v0_mps,
        )
        self._tail.pack_into(
            buf, self._tail_at, 16, *e.wheel_flags.tolist(), self._faults_tag, e.input_faults
        )
        return ("est", t_us, bytes(buf))


def _unpacked(fields, values: tuple) -> dict:
    out = {}
    i = 1  # values alternate tag, value (and a length before each packed array)
    for name, kind in fields:
        if kind == "bytes":
            break
        if kind in _LEN:
            arr = list(values[i + 1 : i + 5])
            out[name] = [bool(v) for v in arr] if kind == "B4" else arr
            i += 6
        else:
            v = values[i]
            out[name] = bool(v) if kind == "b" else v
            i += 2
    return out


def decode_inputs(data: bytes) -> dict:
    """An ``Inputs`` message this module wrote -> the JSON document's keys and values (NaN, not
    null)."""
    return _unpacked(INPUT_FIELDS, _IN.unpack(data))


def decode_estimate(data: bytes) -> dict:
    d = _unpacked(ESTIMATE_FIELDS, _EST.unpack(data))
    s = d["state"]
    d["state_name"] = MODE_NAMES[s] if 0 <= s < len(MODE_NAMES) else str(s)
    return d


def decode_frame(data: bytes) -> Frame:
    head = _FRAME.size
    v = _FRAME.unpack_from(data)
    n = v[13]
    length = _varint(n)
    start = head + 1 + len(length)
    if len(data) != start + n or data[head] != _DATA_TAG or data[head + 1 : start] != length:
        raise ValueError("not a CanFrame this recorder wrote")
    return Frame(v[1], v[3], bytes(data[start:]), bool(v[5]), bool(v[7]), bool(v[9]), bool(v[11]))


def file_descriptor_set() -> bytes:
    """The shipped schema (``FDS_PATH``)."""
    return FDS_PATH.read_bytes()


# --- the descriptor (needs google.protobuf: where the schema is generated and in the tests)
# -------------------
def build_file_descriptor_set() -> bytes:
    from google.protobuf import descriptor_pb2 as d

    f = d.FileDescriptorProto(name="brakesense/records.proto", package=PACKAGE, syntax="proto3")
    mode = f.enum_type.add(name="Mode")
    for i, name in enumerate(MODE_NAMES):
        mode.value.add(name=name, number=i)
    types = {
        "d": d.FieldDescriptorProto.TYPE_DOUBLE,
        "q": d.FieldDescriptorProto.TYPE_FIXED64,
        "u": d.FieldDescriptorProto.TYPE_FIXED32,
        "b": d.FieldDescriptorProto.TYPE_BOOL,
        "e": d.FieldDescriptorProto.TYPE_ENUM,
        "D4": d.FieldDescriptorProto.TYPE_DOUBLE,
        "B4": d.FieldDescriptorProto.TYPE_BOOL,
        "U4": d.FieldDescriptorProto.TYPE_FIXED32,
        "bytes": d.FieldDescriptorProto.TYPE_BYTES,
    }
    for mname, fields in MESSAGES.items():
        m = f.message_type.add(name=mname)
        for number, (name, kind) in enumerate(fields, 1):
            fd = m.field.add(
                name=name,
                number=number,
                type=types[kind],
                label=(
                    d.FieldDescriptorProto.LABEL_REPEATED
                    if kind in _LEN
                    else d.FieldDescriptorProto.LABEL_OPTIONAL
                ),
            )
            if kind == "e":
                fd.type_name = f".{PACKAGE}.Mode"
    return d.FileDescriptorSet(file=[f]).SerializeToString(deterministic=True)


if __name__ == "__main__":
    FDS_PATH.parent.mkdir(parents=True, exist_ok=True)
    FDS_PATH.write_bytes(build_file_descriptor_set())
    print(f"wrote {FDS_PATH}")
