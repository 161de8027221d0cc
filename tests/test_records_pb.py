"""Compact records (brakesense.io.records_pb): the shipped schema is what the code builds, the
one-pack encoding is what google.protobuf parses, and a protobuf recording reads back exactly (NaN
and inf kept)."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from brakesense.io import records_pb as pb
from brakesense.io.logs import read_frames
from brakesense.io.mcap_log import read_mcap_frames
from brakesense.io.read_report import ReadReport
from brakesense.io.recorder import EST_KEYS, INPUT_KEYS, SyncRecorder, iter_messages
from brakesense.service.frames import Frame

protobuf = pytest.importorskip("google.protobuf")

F = st.floats(allow_nan=True, allow_infinity=True, width=64)
F4 = st.lists(F, min_size=4, max_size=4)
B4 = st.lists(st.booleans(), min_size=4, max_size=4)
T = st.integers(0, (1 << 63) - 1)


def _classes():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(pb.file_descriptor_set()).file:
        pool.Add(f)
    return {
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{pb.PACKAGE}.{name}"))
        for name in pb.MESSAGES
    }


CLASSES = _classes()


def same(a, b) -> bool:
    if isinstance(a, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


def test_the_shipped_schema_is_what_the_code_builds():
    """`.venv/bin/python -m brakesense.io.records_pb` regenerates it."""
    assert pb.file_descriptor_set() == pb.build_file_descriptor_set()


@settings(max_examples=200, deadline=None)
@given(
    t=T,
    s=st.lists(F, min_size=5, max_size=5),
    om=F4,
    on=st.booleans(),
    bp=F,
    defl=F4,
    valid=st.booleans(),
    age=F,
    ages=F4,
    stale=st.integers(0, 63),
)
def test_inputs_parse_with_google_protobuf_and_decode_back(
    t, s, om, on, bp, defl, valid, age, ages, stale
):
    rec = ("in", t, *s, om, on, bp, defl, valid, age, ages, stale)
    data = pb.encode_inputs(rec)
    m = CLASSES["Inputs"].FromString(data)
    d = pb.decode_inputs(data)
    assert set(d) == {"t_us", *INPUT_KEYS}
    for k, v in zip(
        ("t_us", *INPUT_KEYS), (t, *s, om, on, bp, defl, valid, age, ages, stale), strict=True
    ):
        got = getattr(m, k)
        assert same(list(got) if isinstance(v, list) else got, v), k
        assert same(d[k], v), k


@settings(max_examples=200, deadline=None)
@given(
    t=T,
    state=st.integers(0, 6),
    mass=F,
    flags=B4,
    v0=F,
    mu=F4,
    mu_valid=B4,
    age=F4,
    used=F4,
    fx=F4,
    fx_valid=B4,
    fz=F4,
    slip=F4,
    wf=st.lists(st.integers(0, 255), min_size=4, max_size=4),
    faults=st.integers(0, 255),
)
def test_estimates_parse_with_google_protobuf_and_decode_back(
    t, state, mass, flags, v0, mu, mu_valid, age, used, fx, fx_valid, fz, slip, wf, faults
):
    values = (state, mass, *flags, v0, mu, mu_valid, age, used, fx, fx_valid, fz, slip, wf, faults)
    data = pb.encode_estimate(("est", t, *values))
    m = CLASSES["Estimate"].FromString(data)
    d = pb.decode_estimate(data)
    assert set(d) == {"t_us", "state_name", *EST_KEYS}
    assert d["state_name"] == pb.MODE_NAMES[state] and m.state == state
    for k, v in zip(EST_KEYS, values, strict=True):
        got = getattr(m, k)
        assert same(list(got) if isinstance(v, list) else got, v), k
        assert same(d[k], v), k


@settings(max_examples=200, deadline=None)
@given(
    t=T,
    cid=st.integers(0, (1 << 29) - 1),
    data=st.one_of(st.binary(max_size=64), st.binary(min_size=65, max_size=300)),
    flags=st.lists(st.booleans(), min_size=4, max_size=4),
)
def test_frames_parse_with_google_protobuf_and_decode_back(t, cid, data, flags):
    """Frames of any payload length, up to CAN FD's 64 bytes and longer (a damaged log's line:
    written, never a crash)."""
    f = Frame(t, cid, data, *flags)
    b = pb.encode_frame(f)
    m = CLASSES["CanFrame"].FromString(b)
    assert (m.t_us, m.id, m.data, m.dlc, m.ext, m.rtr, m.err, m.fd) == (
        t,
        cid,
        data,
        len(data),
        *flags,
    )
    assert pb.decode_frame(b) == f


def _inputs_record(t_us: int, k: int) -> tuple:
    """An inputs record with NaN and inf among its values; its ``stale`` is ``k % 64``."""
    nan, inf = math.nan, math.inf
    return (
        "in",
        t_us,
        20.0,
        -3.0,
        0.0,
        nan,
        0.0,
        [60.0, nan, inf, -inf],
        True,
        5e5,
        [0.1] * 4,
        True,
        0.001,
        [0.0] * 4,
        k % 64,
    )


def _estimate_record(t_us: int) -> tuple:
    return (
        "est",
        t_us,
        5,
        1800.0,
        True,
        False,
        True,
        False,
        math.nan,
        [0.5] * 4,
        [True] * 4,
        [0.0] * 4,
        [0.5] * 4,
        [-1000.0] * 4,
        [True] * 4,
        [4000.0] * 4,
        [-0.05] * 4,
        [0, 1, 2, 3],
        0,
    )


def _records_of_every_kind(frames: list[Frame]) -> list[tuple]:
    """Per frame: the frame, an inputs and an estimate record, and a health record (a JSON
    channel)."""
    recs: list[tuple] = []
    for k, f in enumerate(frames):
        recs.append(("rx", f))
        recs.append(_inputs_record(f.t_us, k))
        recs.append(_estimate_record(f.t_us))
        recs.append(("health", f.t_us, {"state": "RUNNING", "missed_frames": k}))
    return recs


def test_a_protobuf_recording_reads_back_exactly(tmp_path):
    frames = [Frame(1000 * k, 0x0D0 + k % 3, bytes([k % 256] * 8)) for k in range(50)]
    nan, inf = math.nan, math.inf
    recs = _records_of_every_kind(frames)
    path = tmp_path / "r.mcap"
    rec = SyncRecorder(path, {"test": "1"})
    for r in recs:
        rec.put(r)
    rec.close()
    docs = list(iter_messages(path))
    assert [t for t, _, _ in docs] == [
        {
            "rx": "/can/rx",
            "in": "/brakesense/inputs",
            "est": "/brakesense/estimate",
            "health": "/brakesense/health",
        }[r[0]]
        for r in recs
    ]
    ins = [d for t, _, d in docs if t == "/brakesense/inputs"]
    assert same(ins[0]["omega_radps"], [60.0, nan, inf, -inf]) and math.isnan(
        ins[0]["yaw_rate_radps"]
    )
    assert [d["stale"] for d in ins] == [k % 64 for k in range(50)]
    # the JSON channels stay JSON
    assert docs[3][2] == {
        "state": "RUNNING",
        "missed_frames": 0,
        "t_us": 0,
    }
    assert list(read_frames(path)) == frames
    report = ReadReport(path)
    assert (
        list(read_mcap_frames(path, report)) == frames
        and not report.damaged
        and report.frames == 50
    )


def test_a_json_recording_is_still_written_and_read_by_option(tmp_path):
    path = tmp_path / "j.mcap"
    rec = SyncRecorder(path, encoding="json")
    f = Frame(5, 0x123, b"\x01\x02")
    rec.put(("rx", f))
    rec.close()
    assert list(read_frames(path)) == [f]
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}


def test_record_encoding_is_a_configuration_key(tmp_path):
    from brakesense.service.config import (
        DEFAULT_CONFIG,
        ConfigError,
        load_config,
        resolve_config_path,
    )

    assert load_config().record.encoding == "protobuf"
    text = (
        resolve_config_path(DEFAULT_CONFIG)
        .read_text()
        .replace("[record]\n", '[record]\nencoding = "json"\n')
    )
    p = tmp_path / "c.toml"
    p.write_text(text)
    assert load_config(p).record.encoding == "json"
    p.write_text(text.replace('encoding = "json"', 'encoding = "xml"'))
    with pytest.raises(ConfigError, match=r"encoding = 'xml': use \"protobuf\""):
        load_config(p)


class _Collect:
    """A recorder that keeps what the core puts; ``tick_records`` as a protobuf recorder's, or
    none (the core then makes tuples)."""

    def __init__(self, encode_at_tick: bool) -> None:
        from brakesense.service.outputs import RecorderState

        self.recs: list[tuple] = []
        self.dropped = 0
        self.state = RecorderState.RECORDING
        if encode_at_tick:
            self.tick_records = pb.TickRecords

    def put(self, rec: tuple) -> None:
        self.recs.append(rec)


@pytest.fixture(scope="module")
def brake_frames():
    from simcache import simulated
    from test_service import BRAKE_RUN, MU

    from brakesense.estimation import ConstantFriction
    from brakesense.service.config import load_config
    from brakesense.sim.traffic import sensor_frames

    cfg = load_config()
    return cfg, sensor_frames(simulated(BRAKE_RUN), cfg), ConstantFriction(MU)


def _tick_records(brake_frames, encode_at_tick: bool) -> tuple[list[tuple], list[Frame]]:
    from brakesense.service.core import run_frames

    cfg, frames, ann = brake_frames
    rec = _Collect(encode_at_tick)
    out = run_frames(frames, cfg, ann=ann, recorder=rec)
    return [r for r in rec.recs if r[0] in ("in", "est")], out


@pytest.fixture(scope="module")
def tick_runs(brake_frames):
    """The braking run's per-tick records and output frames, encoded at the tick and as tuples."""
    return _tick_records(brake_frames, True), _tick_records(brake_frames, False)


def test_records_encoded_at_the_tick_are_the_tuples_encoded(tick_runs):
    """A protobuf recorder's core encodes the per-tick records at the tick, with the estimate's
    arrays in the message's bytes: every ``in`` and ``est`` message of a braking run (standstill,
    ABS, stop) is the one the tuple records encode to, and the output frames are unchanged."""
    (at_tick, out_a), (tuples, out_b) = tick_runs
    assert out_a == out_b
    assert len(at_tick) == len(tuples) > 10_000
    encode = {"in": pb.encode_inputs, "est": pb.encode_estimate}
    for a, b in zip(at_tick, tuples):
        assert a[2].__class__ is bytes and (a[0], a[1]) == (b[0], b[1])
        assert a[2] == encode[b[0]](b), (a[0], a[1])
    assert {pb.decode_estimate(r[2])["state_name"] for r in at_tick if r[0] == "est"} >= {
        "STANDSTILL_MASS",
        "DRIVING",
        "BRAKE_ESTIMATING",
    }


def test_the_estimate_arrays_live_in_the_message_bytes(brake_frames):
    import numpy as np

    from brakesense.service.core import build_estimator

    cfg, _, ann = brake_frames
    est = build_estimator(cfg, ann=ann)
    enc = pb.TickRecords(est)
    assert all(getattr(est.estimate, k) is a for k, a in enc.arrays.items())
    est.estimate.fx_N[2] = -1234.5
    assert pb.decode_estimate(enc.estimate(7000, est.estimate)[2])["fx_N"][2] == -1234.5
    # another estimate (not placed) is encoded from its own values; the placed one is untouched
    other = est.estimate.copy()
    other.fx_N[2] = -99.0
    assert pb.decode_estimate(enc.estimate(8000, other)[2])["fx_N"][2] == -99.0
    assert est.estimate.fx_N[2] == -1234.5
    # arrays placed elsewhere since: encoded from them, never from the stale buffer
    est.place_wheel_arrays({"fx_N": np.zeros(4)})
    est.estimate.fx_N[1] = -7.0
    assert pb.decode_estimate(enc.estimate(9000, est.estimate)[2])["fx_N"][1:3] == [-7.0, -1234.5]


def test_placing_the_wheel_arrays_checks_what_it_is_given(brake_frames):
    import numpy as np

    from brakesense.service.core import build_estimator

    cfg, _, ann = brake_frames
    est = build_estimator(cfg, ann=ann)
    with pytest.raises(ValueError, match="not a per-wheel Estimate field"):
        est.place_wheel_arrays({"mass_kg": np.zeros(4)})
    with pytest.raises(ValueError, match="dtype float64 needed"):
        est.place_wheel_arrays({"mu": np.zeros(4, np.float32)})
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        est.place_wheel_arrays({"mu": np.zeros(5)})
    # all checked before any is placed
    fx = est.estimate.fx_N
    with pytest.raises(ValueError):
        est.place_wheel_arrays({"fx_N": np.zeros(4), "mu": np.zeros(3)})
    assert est.estimate.fx_N is fx


def test_a_record_encoded_at_the_tick_writes_as_json_too(tick_runs):
    """A JSON file given protobuf-encoded per-tick records decodes them: the same documents."""
    import json

    from brakesense.io.recorder import record_text

    (at_tick, _), (tuples, _) = tick_runs
    for a, b in list(zip(at_tick, tuples))[::997]:
        assert json.loads(record_text(a)[2]) == json.loads(record_text(b)[2])
