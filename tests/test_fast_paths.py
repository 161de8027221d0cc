"""Replay's fast paths give exactly what the general ones give: the candump reader without
python-can, the positional estimate-frame encoder, the E2E CRC."""

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from brakesense.estimation.pipeline import Estimate, Mode
from brakesense.io.logs import read_frames, read_messages
from brakesense.io.read_report import ReadReport
from brakesense.service.codec import E2EProtector, crc8_sae_j1850
from brakesense.service.config import load_config
from brakesense.service.frames import frame_from_message
from brakesense.service.outputs import _EST_SIGNALS, OutputEncoder
from brakesense.units import WHEELS

DATA = Path(__file__).parent / "data"
RAV4 = DATA / "real" / "toyota_rav4_2018_highway_60s.log"


def _both(path: Path):
    """(fast reader's frames and report, python-can reader's frames and report) of one candump
    log."""
    r1, r2 = ReadReport(path), ReadReport(path)
    fast = list(read_frames(path, r1))
    slow = [frame_from_message(m) for m in read_messages(path, r2)]
    return (fast, vars(r1)), (slow, vars(r2))


def _same(path: Path) -> list:
    (fast, rep1), (slow, rep2) = _both(path)
    assert fast == slow and rep1 == rep2
    # the same types too (python-can's bools, ints and bytes), not merely equal values
    assert [tuple(map(type, f)) for f in fast] == [tuple(map(type, f)) for f in slow]
    return fast


def test_candump_fast_reader_equals_python_can_on_odd_but_legal_lines():
    frames = _same(DATA / "odd_but_legal.log")
    assert len(frames) == 10 and frames[7].is_error and frames[5].is_fd and frames[3].is_remote


@pytest.mark.skipif(not RAV4.is_file(), reason="shared RAV4 log not beside the checkout")
def test_candump_fast_reader_equals_python_can_on_a_real_log():
    assert len(_same(RAV4)) == 53800


LINE = st.one_of(
    # the plain shape, with every ID width, flag bit and data length, both directions
    st.builds(
        lambda ts, i, ext, d, suf: (
            f"({ts}) can0 {i:08X}#{d.hex().upper()}{suf}"
            if ext
            else f"({ts}) vcan1 {i & 0x7FF:03X}#{d.hex()}{suf}"
        ),
        st.sampled_from(
            ["0.000000", "1700000000.123456", "12.5", "99999999999.999999", "3.1234567"]
        ),
        st.sampled_from([0x123, 0x20000080, 0x200000FF, 0x1FFFFFFF, 0x20000000, 0x80, 0x7FF]),
        st.booleans(),
        st.binary(max_size=8),
        st.sampled_from(["", " R", " T"]),
    ),
    # what the plain pattern leaves to python-can or to the skip path
    st.sampled_from(
        [
            "(1.000000) can0 123#R",
            "(1.000000) can0 123#R8",
            "(1.000000) can0 456##1AABB",
            "(1.000000) can0 456##A11",
            "(1.000000)  can0 123#11",
            "(1.000000)\tcan0\t123#1122",
            "(1.000000) can0 123#112",
            "# a comment",
            "",
            "garbage",
            "(1.0) can0 12345#00",
            "(1.000000) can0 123#11 R",
            "(1.000000) can0 123#1122\r",
        ]
    ),
)


@settings(max_examples=60, deadline=None)
@given(lines=st.lists(LINE, max_size=40), cut=st.booleans())
def test_candump_fast_reader_equals_python_can_on_random_lines(tmp_path_factory, lines, cut):
    path = tmp_path_factory.mktemp("candump") / "x.log"
    path.write_text("\n".join(lines) + ("" if cut else "\n"))
    if not any(line.startswith("(1.000000) can0 456##A") for line in lines):
        _same(path)
        return
    # python-can's reader raises on an FD flag digit A-F (and so did replay): the fast reader skips
    # that line
    report = ReadReport(path)
    frames = list(read_frames(path, report))
    assert report.skipped >= 1 and not any(
        f.is_fd and f.data == bytes.fromhex("11") for f in frames
    )


def _estimate(rng: np.random.Generator) -> Estimate:
    e = Estimate()

    # what an estimate can hold: NaN, +-inf (SNA, like NaN), zeros, out-of-range values (saturated),
    # ordinary ones
    def pick():
        return rng.choice(
            [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e9, -1e9, float(rng.normal() * 5000)]
        )

    # (a compiled core checks the type, as its annotation says)
    e.state = Mode(int(rng.integers(0, 7)))
    e.mass_kg = float(rng.choice([math.nan, rng.uniform(500, 4000), 1e7]))
    e.mass_valid, e.mass_active, e.brake_active = (bool(x) for x in rng.integers(0, 2, 3))
    e.v0_mps = float(rng.choice([math.nan, rng.uniform(0, 80), 500.0]))
    for name in ("mu", "mu_age_s", "fx_N", "fz_N"):
        getattr(e, name)[:] = [pick() for _ in range(4)]
    e.mu_age_s[:] = [float(rng.choice([math.inf, math.nan, rng.uniform(0, 30)])) for _ in range(4)]
    e.mu_valid[:] = rng.integers(0, 2, 4).astype(bool)
    e.fx_valid[:] = rng.integers(0, 2, 4).astype(bool)
    e.wheel_flags[:] = rng.integers(0, 256, 4)
    return e


def test_positional_estimate_frames_equal_the_dict_encoder():
    cfg = load_config()
    fast, ref = OutputEncoder(cfg), OutputEncoder(cfg)
    assert all(ref.msgs[n].positional is not None for n in _EST_SIGNALS)
    rng = np.random.default_rng(3)
    for k in range(400):
        e = _estimate(rng)
        got: list = []
        fast.estimate_frames(e, 1000 * k, got)
        # the reference: the dict per frame that estimate_frames built before the positional
        # encoders
        want = []
        v0 = e.v0_mps
        mu, mv, fx, fv, fz, fl = (
            x.tolist() for x in (e.mu, e.mu_valid, e.fx_N, e.fx_valid, e.fz_N, e.wheel_flags)
        )
        age = max(e.mu_age_s.tolist())
        wheels = list(enumerate(WHEELS))
        dicts = [
            {
                "Mode": int(e.state),
                "Mass": e.mass_kg,
                "MassValid": int(e.mass_valid),
                "MassActive": int(e.mass_active),
                "BrakeActive": int(e.brake_active),
                "MassNominal": ref.mass_nominal,
                "BrakeSwitchOnly": ref.switch_only,
                "V0": v0 * 3.6 if v0 == v0 else math.nan,
            },
            {
                "MuAge": age if age <= 25.4 else math.nan,
                **{f"Mu_{w}": mu[i] for i, w in wheels},
                **{f"MuValid_{w}": int(mv[i]) for i, w in wheels},
            },
            {
                **{f"Fx_{w}": fx[i] for i, w in wheels},
                **{f"FxValid_{w}": int(fv[i]) for i, w in wheels},
            },
            {
                **{f"Fz_{w}": fz[i] for i, w in wheels},
                **{f"FzExtrap_{w}": 1 if fl[i] & 8 else 0 for i, w in wheels},
            },
        ]
        for o, d in zip(ref._est, dicts):
            want.append(ref._frame(o, d, 1000 * k))
        assert got == want


def test_an_output_dbc_without_some_signals_uses_the_dict_encoder(tmp_path):
    """A user's DBC whose BS_Mass lacks MassNominal: that message goes through the dict encoder,
    which leaves the signal out; every other signal decodes to what the full DBC's positional
    encoder sends."""
    from dataclasses import replace

    from brakesense.service.outputs import OutputDecoder

    cfg = load_config()
    text = cfg.dbc_path.read_text()
    lines = [ln for ln in text.splitlines() if " MassNominal " not in ln]
    assert len(lines) < len(text.splitlines())
    dbc = tmp_path / "no_mass_nominal.dbc"
    dbc.write_text("\n".join(lines) + "\n")
    small = replace(cfg, output=replace(cfg.output, dbc_path=dbc))
    enc, ref = OutputEncoder(small), OutputEncoder(cfg)
    assert enc.msgs["BS_Mass"].positional is None and enc.msgs["BS_Mu"].positional is not None
    e = _estimate(np.random.default_rng(1))
    a, b = [], []
    enc.estimate_frames(e, 0, a)
    ref.estimate_frames(e, 0, b)
    assert [f.can_id for f in a] == [f.can_id for f in b]
    got = {d.name: d for d in map(OutputDecoder(small).decode, a)}
    want = {d.name: d for d in map(OutputDecoder(cfg).decode, b)}
    for name, d in want.items():
        assert got[name].crc_ok
        expect = {k: v for k, v in d.values.items() if k != "MassNominal"}
        assert got[name].values == pytest.approx(expect, nan_ok=True), name


@settings(max_examples=200, deadline=None)
@given(
    data_id=st.integers(0, 0xFFFF),
    payload=st.binary(min_size=1, max_size=64),
    pos=st.integers(0, 63),
)
def test_e2e_crc_is_crc8_sae_j1850_over_id_and_payload_without_the_crc_byte(data_id, payload, pos):
    k = pos % len(payload)
    e2e = E2EProtector(data_id, k, len(payload))
    body = bytes([data_id & 0xFF, data_id >> 8]) + payload[:k] + payload[k + 1 :]
    assert e2e.crc(payload) == crc8_sae_j1850(body)
    assert e2e.check(e2e.protect(bytearray(payload)))


def _json_frames(path: Path, report: ReadReport) -> list:
    """read_mcap_frames as it was: json.loads of every /can/rx and /brakesense/time message."""
    import json

    from brakesense.io.mcap_log import iter_records
    from brakesense.service.frames import Advance, Frame

    out = []
    for topic, _t, data in iter_records(path, report):
        try:
            if topic == "/can/rx":
                d = json.loads(data)
                report.frames += 1
                out.append(
                    Frame(
                        int(d["t_us"]),
                        int(d["id"]),
                        bytes.fromhex(d["data"]),
                        bool(d["ext"]),
                        bool(d["rtr"]),
                        bool(d["err"]),
                        bool(d.get("fd", False)),
                    )
                )
            elif topic == "/brakesense/time":
                out.append(Advance(int(json.loads(data)["t_us"])))
        except (ValueError, KeyError, TypeError) as exc:
            report.skipped += 1
            report.note(f"unreadable {topic} message: {exc}")
    return out


@settings(max_examples=40, deadline=None)
@given(
    frames=st.lists(
        st.tuples(
            st.integers(0, 1 << 45),
            st.integers(0, (1 << 29) - 1),
            st.binary(max_size=64),
            st.booleans(),
            st.booleans(),
            st.booleans(),
            st.booleans(),
        ),
        max_size=30,
    ),
    odd=st.lists(
        st.sampled_from(
            [
                '{"t_us": 5, "id": 1, "ext": false, "rtr": false, "err": false, "fd": false, '
                '"dlc": 1, "data": "ABC"}',
                '{"t_us": 5, "id": 1, "ext": false, "rtr": false, "err": false, "fd": false, '
                '"dlc": 1, "data": "AB"}',
                '{"t_us":5,"id":1,"ext":true,"rtr":false,"err":false,"data":"0a"}',
                '{"t_us": 05, "id": 1, "ext": false, "rtr": false, "err": false, "fd": false, '
                '"dlc": 0, "data": ""}',
                '{"t_us": 5.5, "id": 1, "ext": 1, "rtr": 0, "err": false, "fd": false, "dlc": 0, '
                '"data": ""}',
                '{"id": 1}',
                "not json",
            ]
        ),
        max_size=5,
    ),
)
def test_mcap_frame_reader_equals_json_loads(tmp_path_factory, frames, odd):
    from brakesense.io.mcap_log import read_mcap_frames
    from brakesense.io.recorder import SyncRecorder
    from brakesense.service.frames import Frame

    path = tmp_path_factory.mktemp("mcap") / "f.mcap"
    # the JSON reader's fast path (protobuf: tests/test_records_pb.py)
    rec = SyncRecorder(path, encoding="json")
    for k, fr in enumerate(frames):
        rec.put(("rx", Frame(*fr)))
        if k % 7 == 3:
            rec.put(("adv", fr[0] + 1))
    for text in odd:  # other writers' layouts and broken documents
        rec.file.write_text("rx", 0, text)
    rec.close()
    r1, r2 = ReadReport(path), ReadReport(path)
    got = list(read_mcap_frames(path, r1))
    assert got == _json_frames(path, r2)
    assert vars(r1) == vars(r2)
    # every flag of a recorded frame comes back, FD included (live, an FD frame on a classic ID is
    # dropped)
    assert [f for f in got if isinstance(f, Frame)][: len(frames)] == [Frame(*fr) for fr in frames]
