"""The recorder's text encoders: the same JSON documents as json.dumps of the records' dicts
(non-finite -> null), byte for byte, and readable by every reader of recordings (recorder, replay,
mcap's readers, recover)."""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from brakesense.estimation import ConstantFriction, Estimator, run_offline
from brakesense.io.logs import read_frames
from brakesense.io.mcap_log import read_mcap_frames
from brakesense.io.read_report import ReadReport
from brakesense.io.recorder import (
    EST_KEYS,
    INPUT_KEYS,
    McapFile,
    SyncRecorder,
    _to_json,
    dumps_null,
    estimate_text,
    frame_text,
    inputs_text,
    iter_messages,
    json_template,
    read_inputs,
    record_text,
)
from brakesense.replay.recover import recover
from brakesense.service.frames import Advance, Frame
from brakesense.vehicle import VehicleParams

NAN, INF = math.nan, math.inf
# every kind of float json.dumps and str() might spell differently: non-finite, signed zero,
# subnormal, huge
FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([NAN, INF, -INF, -0.0, 0.0, 5e-324, 1e16, 1e-5, 1.0, 1e300]),
)
NUMBERS = st.one_of(FLOATS, st.integers(-(1 << 40), 1 << 40), st.booleans())
FOUR = st.lists(FLOATS, min_size=4, max_size=4)
BOOLS4 = st.lists(st.booleans(), min_size=4, max_size=4)


def expected(rec: tuple) -> str:
    """The document as the recorder wrote it before the text encoders: json.dumps of the dict,
    NaN/inf -> null."""
    return dumps_null(_to_json(rec)[2])


def in_record(
    t, scalars, om, brake_on, bp, defl, stale, valid=True, vx_age=0.0, om_age=(0.0, 0.0, 0.0, 0.0)
):
    return ("in", t, *scalars, om, brake_on, bp, defl, valid, vx_age, list(om_age), stale)


def est_record(t, state, mass, flags4, v0, lists, faults=0):
    mu, mu_valid, age, used, fx, fx_valid, fz, slip, wf = lists
    return (
        "est",
        t,
        state,
        mass,
        *flags4,
        v0,
        mu,
        mu_valid,
        age,
        used,
        fx,
        fx_valid,
        fz,
        slip,
        wf,
        faults,
    )


@settings(max_examples=300, deadline=None)
@given(
    t=st.integers(0, 1 << 50),
    scalars=st.lists(NUMBERS, min_size=5, max_size=5),
    om=FOUR,
    brake_on=st.booleans(),
    bp=FLOATS,
    defl=st.lists(NUMBERS, min_size=4, max_size=4),
    stale=st.integers(0, 63),
    valid=st.booleans(),
    vx_age=FLOATS,
    om_age=FOUR,
)
def test_inputs_text_is_json_dumps_with_null(
    t, scalars, om, brake_on, bp, defl, stale, valid, vx_age, om_age
):
    rec = in_record(t, scalars, om, brake_on, bp, defl, stale, valid, vx_age, om_age)
    text = inputs_text(rec)
    assert text == expected(rec)
    assert record_text(rec) == ("in", t, text)
    assert list(json.loads(text)) == [*INPUT_KEYS, "t_us"]


@settings(max_examples=300, deadline=None)
@given(
    t=st.integers(0, 1 << 50),
    state=st.integers(-3, 9),
    mass=FLOATS,
    flags4=BOOLS4,
    v0=FLOATS,
    floats=st.lists(FOUR, min_size=6, max_size=6),
    bools=st.lists(BOOLS4, min_size=2, max_size=2),
    wf=st.lists(st.integers(0, 255), min_size=4, max_size=4),
    faults=st.integers(0, 255),
)
def test_estimate_text_is_json_dumps_with_null(
    t, state, mass, flags4, v0, floats, bools, wf, faults
):
    mu, age, used, fx, fz, slip = floats
    rec = est_record(
        t, state, mass, flags4, v0, (mu, bools[0], age, used, fx, bools[1], fz, slip, wf), faults
    )
    text = estimate_text(rec)
    assert text == expected(rec)
    assert record_text(rec) == ("est", t, text)
    assert list(json.loads(text)) == [*EST_KEYS, "t_us", "state_name"]


@settings(max_examples=200, deadline=None)
@given(
    t=st.integers(0, 1 << 50),
    cid=st.integers(0, (1 << 29) - 1),
    data=st.binary(max_size=64),
    flags=st.lists(st.booleans(), min_size=4, max_size=4),
)
def test_frame_text_is_json_dumps(t, cid, data, flags):
    f = Frame(t, cid, data, *flags)
    assert frame_text(f) == json.dumps(_to_json(("rx", f))[2])
    assert record_text(("tx", f)) == ("tx", t, frame_text(f))


def test_non_finite_values_are_null():
    rec = in_record(7, [NAN, INF, -INF, 0.5, -0.0], [NAN, 1.0, INF, -INF], True, NAN, [NAN] * 4, 3)
    d = json.loads(inputs_text(rec))
    assert (
        d["vx_mps"] is None
        and d["ax_mps2"] is None
        and d["ay_mps2"] is None
        and d["yaw_rate_radps"] == 0.5
    )
    assert d["omega_radps"] == [None, 1.0, None, None] and d["deflection_m"] == [None] * 4
    assert (
        d["brake_on"] is True
        and d["brake_pressure_Pa"] is None
        and d["stale"] == 3
        and d["t_us"] == 7
    )
    assert "NaN" not in inputs_text(rec) and "Infinity" not in inputs_text(rec)
    lists = (
        [NAN] * 4,
        [False] * 4,
        [INF] * 4,
        [1.0] * 4,
        [NAN] * 4,
        [True] * 4,
        [-INF] * 4,
        [NAN] * 4,
        [0] * 4,
    )
    e = json.loads(estimate_text(est_record(9, 5, NAN, [True, False, True, False], INF, lists)))
    assert e["mass_kg"] is None and e["v0_mps"] is None and e["mu_age_s"] == [None] * 4
    assert (
        e["state_name"] == "BRAKE_ESTIMATING"
        and e["mu_valid"] == [False] * 4
        and e["fx_valid"] == [True] * 4
    )


def test_numpy_values_fall_back_to_json_dumps_or_match_it():
    # a numpy float inside a list prints as "np.float64(...)": that record takes the json.dumps path
    om = [np.float64(1.5), 2.0, np.float64(NAN), 3.0]
    rec = in_record(
        1, [np.float64(0.25), 0.0, 0.0, 0.0, 0.0], om, False, np.float64(INF), [0.0] * 4, 0
    )
    assert record_text(rec)[2] == expected(rec)
    assert json.loads(record_text(rec)[2])["omega_radps"] == [1.5, 2.0, None, 3.0]
    # an unknown mode number is written as its digits, as before
    lists = tuple([0.0] * 4 for _ in range(9))
    rec = est_record(2, 42, 1800.0, [False] * 4, NAN, lists)
    assert (
        record_text(rec)[2] == expected(rec)
        and json.loads(record_text(rec)[2])["state_name"] == "42"
    )


def test_other_records_and_odd_shapes_keep_the_json_path():
    health = ("health", 5, {"state": "RUNNING", "x": NAN, "nested": {"y": INF}})
    assert record_text(health) == ("health", 5, expected(health))
    assert json.loads(record_text(health)[2]) == {
        "state": "RUNNING",
        "x": None,
        "nested": {"y": None},
        "t_us": 5,
    }
    assert record_text(("adv", 9)) == ("adv", 9, '{"t_us": 9}')
    # not the record the core writes: still what json.dumps of its dict gives
    short = (
        "in",
        1,
        0.0,
        0.0,
    )
    assert record_text(short) == ("in", 1, expected(short))


def test_templates_refuse_keys_the_token_rewrite_would_change():
    for bad in ("nan_count", "inflow", "True", "pct%", "f(x)"):
        with pytest.raises(ValueError):
            json_template(("ok", bad))
    assert json_template(("a", "b"), strings=("b",)) % (1, "x") == '{"a": 1, "b": "x"}'


def _records():
    frames = [Frame(1000 * k, 0x0D0 + k % 3, bytes(range(k % 9)), k % 5 == 0) for k in range(300)]
    recs = []
    for k, f in enumerate(frames):
        recs.append(("rx", f))
        om = [10.0 + k / 7, NAN if k % 11 == 0 else 10.1, 10.2, INF if k % 13 == 0 else 10.3]
        recs.append(
            in_record(
                f.t_us,
                [27.7 + k / 3, -0.5, 0.1, NAN, 0.0],
                om,
                k % 2 == 0,
                1e5 / 3,
                [0.01] * 4,
                k % 64,
                k % 17 != 0,
                (k % 10) * 1e-3,
                [(k % 10) * 1e-3, 0.001, 0.0, 0.009],
            )
        )
        lists = (
            [0.5, NAN, 0.3, 0.2],
            [True, False, True, True],
            [0.01, INF, 0.02, 0.03],
            [0.5, 1.0, 0.3, 0.2],
            [-3000.5, -2999.25, -1500.125, -1499.0],
            [True] * 4,
            [5000.0, 5001.0, 4000.0, 3999.0],
            [-0.05, -0.04, NAN, -0.02],
            [1, 0, 8, 9],
        )
        recs.append(
            est_record(f.t_us, k % 7, 1800.0 + k / 9, [k % 2 == 0, False, True, False], NAN, lists)
        )
        if k % 10 == 0:
            recs.append(("tx", Frame(f.t_us, 0x3A0, bytes(8))))
        if k % 100 == 0:
            recs.append(("adv", f.t_us + 1))
            recs.append(("health", f.t_us, {"state": "RUNNING", "missed_frames": k, "ratio": NAN}))
    return frames, recs


TOPIC = {
    "rx": "/can/rx",
    "tx": "/can/tx",
    "in": "/brakesense/inputs",
    "est": "/brakesense/estimate",
    "adv": "/brakesense/time",
    "health": "/brakesense/health",
}


def _write(path: Path, recs) -> None:
    # these tests are about the JSON text encoding
    rec = SyncRecorder(path, {"test": "1"}, encoding="json")
    for r in recs:
        rec.put(r)
    rec.close()


def test_round_trip_through_every_reader(tmp_path):
    frames, recs = _records()
    path = tmp_path / "r.mcap"
    _write(path, recs)
    want = [(TOPIC[r[0]], json.loads(expected(r))) for r in recs]
    got = [(topic, d) for topic, _t, d in iter_messages(path)]
    # None for every non-finite value, same order, same keys
    assert json.dumps(got) == json.dumps(want)
    # the raw message bytes are json.dumps' text
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        reader = make_reader(fh)
        raw = [m.data.decode() for _s, _c, m in reader.iter_messages(log_time_order=False)]
        counts = reader.get_summary().statistics.channel_message_counts
    assert raw == [expected(r) for r in recs] and sum(counts.values()) == len(recs)
    # replay's readers: frames and data-time advances back, as recorded
    advances = [Advance(r[1]) for r in recs if r[0] == "adv"]
    back = list(read_frames(path))
    assert [x for x in back if isinstance(x, Frame)] == frames
    assert [x for x in back if isinstance(x, Advance)] == advances
    report = ReadReport(path)
    assert [
        x for x in read_mcap_frames(path, report) if isinstance(x, Frame)
    ] == frames and not report.damaged
    # a recording cut by a killed writer: recover rewrites every complete message
    cut = tmp_path / "cut.mcap"
    shutil.copy(path, cut)
    with cut.open("r+b") as fh:
        fh.truncate(path.stat().st_size * 2 // 3)
    fixed = tmp_path / "fixed.mcap"
    counts = recover(cut, fixed)
    assert counts["damaged"] and 0 < counts["messages"] < len(recs)
    assert [d for _t, _l, d in iter_messages(fixed)] == [d for _t, d in want[: counts["messages"]]]


def test_read_inputs_gives_run_offline_samples_and_marks_breaks(tmp_path, monkeypatch):
    _frames, recs = _records()
    ins = [r for r in recs if r[0] == "in"]
    # data time jumps 3 s at row 150
    gap = ins[:150] + [("in", r[1] + 3_000_000, *r[2:]) for r in ins[150:]]
    path = tmp_path / "in.mcap"
    _write(path, gap)
    got = read_inputs(path)
    assert list(got.samples) == list(INPUT_KEYS[:-1]) and got.samples["omega_age_s"].shape == (
        300,
        4,
    )
    om = got.samples["omega_radps"]  # null (a NaN or inf recorded) -> NaN
    np.testing.assert_array_equal(
        om[:2], [[10.0, NAN, 10.2, NAN], [10.0 + 1 / 7, 10.1, 10.2, 10.3]]
    )
    assert got.samples["brake_valid"].dtype == bool and not got.samples["brake_valid"][0]
    assert got.breaks.tolist() == [150] and got.t_s[150] - got.t_s[149] == pytest.approx(3.001)
    assert got.stale.tolist() == [r[-1] for r in ins]
    # takes them as they are
    run_offline(Estimator(VehicleParams(), ann=ConstantFriction(0.8)), got.samples)
    # read in parts: the same arrays
    monkeypatch.setattr("brakesense.io.recorder._ROWS_PER_PART", 7)
    parted = read_inputs(path)
    for k, v in got.samples.items():
        np.testing.assert_array_equal(parted.samples[k], v, err_msg=k)
    assert parted.breaks.tolist() == [150] and np.array_equal(parted.t_s, got.t_s)


def test_read_inputs_of_an_older_recording_and_of_an_empty_one(tmp_path):
    old = tmp_path / "old.mcap"  # input records from before brake_valid and the ages were recorded
    f = McapFile(old, 64 * 1024, {})
    for k in range(5):
        f.write_text(
            "in",
            1000 * k,
            json.dumps(
                {
                    "vx_mps": 20.0,
                    "ax_mps2": -3.0,
                    "ay_mps2": 0.0,
                    "yaw_rate_radps": 0.0,
                    "swa_rad": 0.0,
                    "omega_radps": [59.0] * 4,
                    "brake_on": True,
                    "brake_pressure_Pa": None,
                    "deflection_m": [None] * 4,
                    "stale": 0,
                    "t_us": 1000 * k,
                }
            ),
        )
    f.close()
    got = read_inputs(old)
    assert not {"brake_valid", "vx_age_s", "omega_age_s"} & set(got.samples) and len(got.t_s) == 5
    assert np.isnan(got.samples["brake_pressure_Pa"]).all() and got.breaks.size == 0
    out = run_offline(Estimator(VehicleParams(), ann=ConstantFriction(0.8)), got.samples)
    assert out["brake_active"].all()
    empty = tmp_path / "empty.mcap"
    _write(empty, [])
    e = read_inputs(empty)
    assert e.t_s.size == 0 and e.samples["omega_radps"].shape == (0, 4)


# --- the MCAP writer
# ------------------------------------------------------------------------------------
OPS = st.lists(
    st.one_of(
        st.tuples(
            st.just("msg"),
            st.integers(0, 9),
            st.integers(0, 1 << 40),
            st.binary(max_size=300),
            st.integers(0, (1 << 32) - 1),
        ),
        st.tuples(st.just("channel"), st.text(max_size=8)),
        st.tuples(st.just("schema"), st.binary(max_size=50)),
        st.tuples(
            st.just("meta"), st.dictionaries(st.text(max_size=5), st.text(max_size=5), max_size=3)
        ),
        st.tuples(st.just("flush")),
    ),
    max_size=80,
)


def _drive(writer, ops) -> None:
    writer.start(profile="", library="brakesense")
    sid = writer.register_schema(name="s", encoding="jsonschema", data=b"{}")
    channels = [writer.register_channel(topic="/a", message_encoding="json", schema_id=sid)]
    for op in ops:
        if op[0] == "msg":
            _, k, t, data, seq = op
            writer.add_message(
                channels[k % len(channels)], log_time=t, publish_time=t, data=data, sequence=seq
            )
        elif op[0] == "channel":
            channels.append(
                writer.register_channel(topic=f"/{op[1]}", message_encoding="json", schema_id=sid)
            )
        elif op[0] == "schema":
            sid = writer.register_schema(name="x", encoding="jsonschema", data=op[1])
        elif op[0] == "meta":
            writer.add_metadata("brakesense", op[1])
        else:
            writer.flush()
    writer.finish()


@settings(max_examples=150, deadline=None)
@given(
    ops=OPS,
    chunk_size=st.sampled_from([0, 100, 700, 64 * 1024]),
    compression=st.sampled_from(["zstd", "lz4", ""]),
    indexes=st.booleans(),
)
def test_chunked_writer_writes_the_file_mcaps_writer_writes(ops, chunk_size, compression, indexes):
    """With indexes or without (``[record] indexes = false``: mcap's writer with only the
    attachment and metadata indexes)."""
    import io

    from mcap.writer import CompressionType, IndexType, Writer

    from brakesense.io.mcap_writer import ChunkedWriter

    ours, theirs = io.BytesIO(), io.BytesIO()
    w = ChunkedWriter(ours, chunk_size=chunk_size, compression=compression, indexes=indexes)
    _drive(w, ops)
    kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE}[
        compression
    ]
    index_types = IndexType.ALL if indexes else IndexType.ATTACHMENT | IndexType.METADATA
    _drive(Writer(theirs, chunk_size=chunk_size, compression=kind, index_types=index_types), ops)
    assert ours.getvalue() == theirs.getvalue()


def test_a_recording_without_indexes_reads_back_whole_and_smaller(tmp_path):
    """``[record] indexes = false`` and a higher zstd level: every message back in log-time order
    through mcap's reader and the statistics kept, in fewer bytes; no chunk or message index."""
    from mcap.reader import make_reader

    from brakesense.io.recorder import McapFile

    _frames, recs = _records()
    sizes, messages = {}, {}
    for name, kw in (("default", {}), ("compact", {"indexes": False, "level": 9})):
        path = tmp_path / f"{name}.mcap"
        f = McapFile(path, 2048, {"test": "1"}, encoding="protobuf", **kw)
        for r in recs:
            f.put(r)
        f.close()
        sizes[name] = path.stat().st_size
        with path.open("rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            assert summary.statistics.message_count == len(recs)
            assert bool(summary.chunk_indexes) == (name == "default")
            messages[name] = [(c.topic, m.log_time, m.data) for _s, c, m in reader.iter_messages()]
    assert messages["compact"] == messages["default"] and len(messages["default"]) == len(recs)
    assert sizes["compact"] < 0.8 * sizes["default"]


def test_recordings_open_in_mcaps_seeking_reader(tmp_path):
    from mcap.reader import make_reader

    _frames, recs = _records()
    path = tmp_path / "r.mcap"
    rec = SyncRecorder(path, {"test": "1"}, chunk_size=2048)  # many chunks
    for r in recs:
        rec.put(r)
    rec.close()
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(recs) and len(summary.chunk_indexes) > 10
        times = [m.log_time for _s, _c, m in reader.iter_messages(topics=["/brakesense/estimate"])]
        meta = list(reader.iter_metadata())
    assert times == sorted(r[1] * 1000 for r in recs if r[0] == "est")
    assert meta[0].metadata == {"test": "1"}
