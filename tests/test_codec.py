"""The generated codec: identical to cantools, faster, and bad frames are counted, never raised."""

import math
import random
import struct
from pathlib import Path

import cantools
import pytest

from brakesense.errors import ConfigError
from brakesense.service.codec import (
    DEFAULT_DBC,
    E2EProtector,
    FrameDecoder,
    MessageCodec,
    crc8_sae_j1850,
    load_dbc,
)
from brakesense.service.frames import parse_candump_line

REAL = Path(__file__).parent / "data" / "real"  # copied from shared/data/real (MIT; see its README)
RAV4_DBC = REAL / "toyota_new_mc_pt_generated.dbc"
RAV4_LOG = REAL / "toyota_rav4_2018_highway_60s.log"
needs_real = pytest.mark.skipif(
    not (RAV4_DBC.is_file() and RAV4_LOG.is_file()),
    reason="real RAV4 DBC/log not present (see tests/data/real/README.md)",
)
# overlapping signals in opendbc's file: cantools' decoder fails on it
CANTOOLS_CANNOT_DECODE = {"PCS_HUD"}


def _same(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if type(x) is not type(y):
            return False
        if x != y and not (isinstance(x, float) and math.isnan(x) and math.isnan(y)):
            return False
    return True


def _check_random_frames(db, n_per_msg: int, seed: int) -> int:
    rng = random.Random(seed)
    checked = 0
    for m in db.messages:
        mc = MessageCodec(m)
        for _ in range(n_per_msg):
            data = bytes(rng.randrange(256) for _ in range(m.length))
            try:
                ref = m.decode(data, decode_choices=False)
            except cantools.database.DecodeError:
                assert m.name in CANTOOLS_CANNOT_DECODE
                break
            got = mc.decode(data)
            assert _same(ref, got), (m.name, data.hex(), ref, got)
            tup = mc.decode_tuple(data)
            assert tup == tuple(got[k] for k in mc.signal_names)
            checked += 1
    return checked


def test_equal_to_cantools_on_random_frames_brakesense_dbc():
    assert _check_random_frames(load_dbc(DEFAULT_DBC), 400, 1) == 12 * 400


@needs_real
def test_equal_to_cantools_on_random_frames_rav4_dbc():
    db = load_dbc(RAV4_DBC)
    assert any(s.byte_order == "big_endian" for m in db.messages for s in m.signals)
    assert _check_random_frames(db, 150, 2) > 50 * 150


@needs_real
def test_equal_to_cantools_on_the_real_log():
    db = load_dbc(RAV4_DBC)
    fd = FrameDecoder(db)
    n = 0
    for line in RAV4_LOG.read_text().splitlines():
        f = parse_candump_line(line)
        if f is None or f.can_id not in fd.by_key:
            continue
        mc = fd.by_key[f.can_id]
        if mc.name in CANTOOLS_CANNOT_DECODE:
            continue
        ref = db.decode_message(f.can_id, f.data, decode_choices=False)
        assert _same(ref, mc.decode(f.data)), (line, ref)
        n += 1
    assert n > 38000  # 53,800 frames, 14,817 of IDs the DBC lacks


def _in_range_values(m, rng):
    vals = {}
    for s in m.signals:
        lo = -(1 << (s.length - 1)) if s.is_signed else 0
        hi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
        if s.minimum is not None and s.scale > 0:
            lo = max(lo, math.ceil((s.minimum - s.offset) / s.scale - 1e-6))
        if s.maximum is not None and s.scale > 0:
            hi = min(hi, math.floor((s.maximum - s.offset) / s.scale + 1e-6))
        raw = rng.randint(lo, hi)
        vals[s.name] = s.conversion.raw_to_scaled(raw, decode_choices=False)
    return vals


@pytest.mark.parametrize("path", [DEFAULT_DBC, pytest.param(RAV4_DBC, marks=needs_real)])
def test_encode_equal_to_cantools(path):
    db = load_dbc(path)
    rng = random.Random(3)
    for m in db.messages:
        if m.name in CANTOOLS_CANNOT_DECODE:
            continue
        mc = MessageCodec(m)
        for _ in range(60):
            vals = _in_range_values(m, rng)
            ref = m.encode(vals, scaling=True, strict=False)
            assert mc.encode(vals) == ref, (m.name, vals)
            assert _same(m.decode(ref, decode_choices=False), mc.decode(ref))


def test_motorola_signal_by_hand():
    # Toyota STEER_ANGLE: start 3, 12 bits, big-endian, signed, x1.5 deg -> MSB is bit 3 of byte 0
    dbc = """VERSION ""
BS_:
BU_: X
BO_ 37 STEER: 8 X
 SG_ STEER_ANGLE : 3|12@0- (1.5,0) [-500|500] "deg" X
 SG_ FRACTION : 39|4@0- (0.1,0) [-0.7|0.7] "deg" X
"""
    db = cantools.database.load_string(dbc, database_format="dbc")
    mc = MessageCodec(db.get_message_by_name("STEER"))
    raw = -7  # 12-bit two's complement 0xFF9: byte0 low nibble 0xF, byte1 0xF9
    data = bytes([0x0F, 0xF9, 0, 0, 0x30, 0, 0, 0])  # FRACTION raw +3 in bits 39..36
    v = mc.decode(data)
    assert v["STEER_ANGLE"] == pytest.approx(raw * 1.5)
    assert v["FRACTION"] == pytest.approx(0.3)
    assert mc.encode(v) == data


def test_bad_frames_are_counted_never_raised():
    db = load_dbc(DEFAULT_DBC)
    fd = FrameDecoder(db, {"ESC_WheelSpeeds": None, "SAS_SteeringAngle": ["SteerWhlAngle"]})
    good = struct.pack("<4H", 5000, 5000, 5000, 5000)
    assert fd.decode(0x0D0, good) is not None
    assert fd.decode(0x0D0, good[:7]) is None  # wrong length
    assert fd.decode(0x0D0, good + b"\0") is None
    # SNA / out of range
    assert fd.decode(0x0D0, struct.pack("<4H", 65535, 5000, 5000, 5000)) is None
    # 500.01 km/h > max
    assert fd.decode(0x0D0, struct.pack("<4H", 50001, 5000, 5000, 5000)) is None
    assert fd.decode(0x0D0, b"", is_remote=True) is None
    assert fd.decode(0, b"", is_error=True) is None
    assert fd.decode(0x123, good) is None  # not an input: ignored, not an error
    assert fd.decode(0x0D0, good, is_extended=True) is None  # 29-bit 0xD0 is another frame
    # SNA of a signed signal
    assert fd.decode(0x0C8, struct.pack("<hH", -32768, 0) + bytes(4)) is None
    assert fd.errors == {
        "dlc": 2,
        "fd": 0,
        "range": 3,
        "nan": 0,
        "error_frame": 1,
        "remote_frame": 1,
        "e2e": 0,
    }
    assert fd.ignored == 2 and fd.decoded == 1
    for junk in (b"", b"\xff" * 64, bytearray(8), memoryview(bytes(8))):
        fd.decode(0x0D0, bytes(junk))  # no exception whatever the payload


def test_nan_float_signal_counted():
    dbc = """VERSION ""
BS_:
BU_: X
BO_ 100 F: 8 X
 SG_ VAL : 0|32@1- (1,0) [-100|100] "m/s" X
 SG_ OTHER : 32|32@1- (2,0) [0|0] "" X
SIG_VALTYPE_ 100 VAL : 1;
"""
    db = cantools.database.load_string(dbc, database_format="dbc")
    fd = FrameDecoder(db)
    ok = struct.pack("<fi", 12.5, 7)
    _, vals = fd.decode(100, ok)
    assert vals == (12.5, 14)
    assert vals == tuple(db.decode_message(100, ok).values())
    assert fd.decode(100, struct.pack("<fi", math.nan, 0)) is None
    assert fd.decode(100, struct.pack("<fi", 150.0, 0)) is None
    assert fd.errors["nan"] == 1 and fd.errors["range"] == 1


def test_range_override_and_unchecked():
    db = load_dbc(DEFAULT_DBC)
    data = struct.pack("<4H", 40000, 0, 0, 0)  # 400 km/h
    strict = FrameDecoder(
        db, {"ESC_WheelSpeeds": None}, ranges={"ESC_WheelSpeeds": {"WhlSpd_FL": (0.0, 300.0)}}
    )
    assert strict.decode(0x0D0, data) is None
    loose = FrameDecoder(
        db, {"ESC_WheelSpeeds": None}, unchecked={"ESC_WheelSpeeds": ["WhlSpd_FL"]}
    )
    assert loose.decode(0x0D0, struct.pack("<4H", 65535, 0, 0, 0))[1][0] == pytest.approx(655.35)


def test_unknown_names_are_config_errors():
    db = load_dbc(DEFAULT_DBC)
    with pytest.raises(ConfigError, match="no message 'Nope'"):
        FrameDecoder(db, {"Nope": None})
    with pytest.raises(ConfigError, match="has no signal 'X'"):
        FrameDecoder(db, {"ESC_WheelSpeeds": ["X"]})
    with pytest.raises(ConfigError, match="not found"):
        load_dbc("/nonexistent/car.dbc")


def test_a_dbc_is_parsed_once_until_its_file_changes(tmp_path):
    import os

    path = tmp_path / "car.dbc"
    path.write_text(DEFAULT_DBC.read_text())
    db = load_dbc(path)
    assert load_dbc(str(path)) is db  # the replay's five users share one parse
    # the same size, rewritten in place: its times tell it apart
    text = DEFAULT_DBC.read_text().replace("BS_Mass:", "BS_Masz:")
    st = path.stat()
    path.write_text(text)
    assert path.stat().st_size == st.st_size
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    edited = load_dbc(path)
    assert edited is not db and any(m.name == "BS_Masz" for m in edited.messages)
    path.write_text("VERSION broken\nBO_ x")
    with pytest.raises(ConfigError, match="car.dbc: cantools cannot parse it"):
        load_dbc(path)


def test_crc8_and_e2e():
    assert crc8_sae_j1850(b"123456789") == 0x4B
    assert crc8_sae_j1850(b"") == 0x00  # init 0xFF xor 0xFF
    e2e = E2EProtector(0x0BA0, 0, 8)
    payload = bytearray(b"\x00\x05\x11\x22\x33\x44\x55\x66")
    frame = e2e.protect(payload)
    assert frame[0] == crc8_sae_j1850(bytes([0xA0, 0x0B]) + frame[1:])
    assert e2e.check(frame)
    for bit in range(8, 64):  # any single-bit error in the protected bytes is detected
        bad = bytearray(frame)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert not e2e.check(bytes(bad))
    assert not E2EProtector(0x0BA1, 0, 8).check(frame)  # another data ID: another message


# The codec's speed against cantools is measured by benchmarks/run.py (section 1), not by a timed
# test.


def test_shipped_dbc_name_beats_a_folder_of_that_name(tmp_path, monkeypatch):
    """In the source tree `brakesense` is also a folder: the name still means the shipped DBC."""
    from brakesense.service.codec import load_dbc

    (tmp_path / "brakesense").mkdir()
    monkeypatch.chdir(tmp_path)
    assert any(m.name == "BS_Mass" for m in load_dbc("brakesense").messages)


def test_encode_takes_numpy_scalars_and_sends_infinity_as_sna():
    import numpy as np

    from brakesense.service.codec import load_dbc

    m = load_dbc("brakesense").get_message_by_name("BS_Mass")
    mc = MessageCodec(m)
    vals = {"Mass": 1800.0, "MassValid": True, "V0": 50.0}
    ref = mc.encode(vals)
    assert mc.encode({"Mass": np.float32(1800.0), "MassValid": True, "V0": np.float64(50.0)}) == ref
    # numpy bools too (Estimate's flag arrays)
    assert mc.encode({**vals, "MassValid": np.bool_(True)}) == ref
    assert mc.encode({**vals, "MassValid": np.int64(1), "Mode": np.uint8(3)}) == mc.encode(
        {**vals, "Mode": 3}
    )
    sna = mc.encode({**vals, "V0": math.nan})
    assert mc.encode({**vals, "V0": math.inf}) == sna == mc.encode({**vals, "V0": -math.inf})
    assert mc.decode(sna)["V0"] != mc.decode(ref)["V0"]
