"""Property-based (hypothesis): random frames and random frame sequences never crash the codec, the
service core or the estimator, and every estimate stays sane: finite or flagged invalid, mass within
its physical bounds, mu in [0, 1.5] or invalid, validity flags consistent with the values and the
mode."""

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from brakesense.estimation import ConstantFriction
from brakesense.estimation.friction import FrictionANN
from brakesense.estimation.pipeline import Estimator, EstimatorConfig, Mode, SensorSample, WheelFlag
from brakesense.service.codec import E_DLC, E_NAN, E_RANGE, FrameDecoder, MessageCodec, load_dbc
from brakesense.service.config import load_config
from brakesense.service.core import ServiceCore
from brakesense.service.frames import Advance, Frame
from brakesense.service.outputs import OutputDecoder
from brakesense.vehicle import load_vehicle

REAL_DBC = Path(__file__).parent / "data" / "real" / "toyota_new_mc_pt_generated.dbc"
CFG = load_config()
DB = load_dbc()
INPUT_IDS = [0x0C8, 0x0D0, 0x0D2, 0x0D8, 0x0E4, 0x1F4]
OUTPUT_IDS = sorted(CFG.output.ids.values())
CODECS = {m.frame_id: MessageCodec(m) for m in DB.messages}
MU_MAX = 1.5
_ANN = {}
# derandomized: the same examples on every run and machine (a failure is reproducible, never a lucky
# draw); the sizes keep the default tier fast, `--hypothesis-profile` does not raise them: edit here
# to explore more
SETTINGS = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def ann(kind: str):
    """ConstantFriction, or a real onnxruntime network with random weights (any output in (0,
    1))."""
    if kind not in _ANN:
        if kind == "const":
            _ANN[kind] = ConstantFriction(0.8)
        else:
            from test_friction import make_friction_onnx, random_weights

            path = Path(tempfile.mkdtemp(prefix="bs-props-")) / "f.onnx"
            _ANN[kind] = FrictionANN(make_friction_onnx(path, random_weights(11)))
    return _ANN[kind]


# --- codec
# ---------------------------------------------------------------------------------------------
def _dbcs():
    dbs = [DB]
    if REAL_DBC.is_file():
        dbs.append(load_dbc(REAL_DBC))
    return dbs


ALL_CODECS = [MessageCodec(m) for db in _dbcs() for m in db.messages]


@SETTINGS
@given(st.integers(0, len(ALL_CODECS) - 1), st.binary(max_size=64))
def test_codec_never_raises_and_returns_finite_values_or_a_code(i, data):
    mc = ALL_CODECS[i]
    r = mc.decode_checked(data)
    if type(r) is int:
        assert r in (E_DLC, E_RANGE, E_NAN)
        assert r != E_DLC or len(data) != mc.length
    else:
        assert len(data) == mc.length and len(r) == len(mc.signal_names)
        if not mc.multiplexed:
            assert all(isinstance(v, (int, float)) and math.isfinite(v) for v in r)
            for v, s in zip(r, mc.layouts):  # in range: what "checked" promises
                if s.minimum is not None and s.raw_lo is not None:
                    assert v >= s.minimum - abs(s.scale)
                if s.maximum is not None and s.raw_hi is not None:
                    assert v <= s.maximum + abs(s.scale)


@SETTINGS
@given(
    st.lists(
        st.tuples(
            st.integers(0, 0x1FFFFFFF),
            st.binary(max_size=64),
            st.booleans(),
            st.booleans(),
            st.booleans(),
            st.booleans(),
        ),
        max_size=40,
    )
)
def test_frame_decoder_never_raises_and_counts_every_frame(frames):
    fd = FrameDecoder(DB)
    n_ok = 0
    for cid, data, ext, rtr, err, is_fd in frames:
        r = fd.decode(cid, data, ext, rtr, err, is_fd)
        n_ok += r is not None
    assert fd.decoded == n_ok
    assert fd.decoded + fd.ignored + sum(fd.errors.values()) == len(frames)


# --- frame sequences through the service core
# ---------------------------------------------------------------
def _valid_payload(draw, cid: int) -> bytes:
    """A frame the DBC accepts, with random values anywhere in the signals' ranges (wild but
    decodable)."""
    mc = CODECS[cid]
    vals = {}
    for s in mc.layouts:
        lo = s.minimum if s.minimum is not None else 0.0
        hi = s.maximum if s.maximum is not None else 1.0
        vals[s.name] = draw(st.floats(lo, hi, allow_nan=False))
    return mc.encode(vals)


@st.composite
def frame_sequences(draw):
    n = draw(st.integers(1, 60))
    t = draw(st.integers(0, 50_000_000))
    items = []
    for _ in range(n):
        step = draw(st.sampled_from(["small"] * 12 + ["same", "back", "far_back", "gap", "jump"]))
        t += {
            "small": draw(st.integers(0, 4_000)),
            "same": 0,
            "back": -draw(st.integers(1, 50_000)),
            "far_back": -draw(st.integers(100_001, 3_000_000)),
            "gap": draw(st.integers(4_000, 200_000)),
            "jump": draw(st.integers(5_000_001, 9_000_000)),
        }[step]
        kind = draw(
            st.sampled_from(["valid"] * 6 + ["random", "error", "remote", "fd", "ours", "advance"])
        )
        if kind == "advance":
            items.append(Advance(t))
            continue
        if kind == "valid":
            cid = draw(st.sampled_from(INPUT_IDS))
            items.append(Frame(t, cid, _valid_payload(draw, cid)))
            continue
        cid = draw(st.sampled_from(INPUT_IDS + OUTPUT_IDS + [0, 0x7FF, 0x1ABCDEF]))
        data = draw(st.binary(max_size=64))
        items.append(
            Frame(
                t,
                cid,
                data,
                is_extended=cid > 0x7FF or draw(st.booleans()) and kind == "random",
                is_remote=kind == "remote",
                is_error=kind == "error",
                is_fd=kind == "fd",
            )
        )
    return items


def check_estimate(e, est) -> None:
    plaus = est.plaus
    assert math.isfinite(e.mass_kg) and plaus.mass_lo <= e.mass_kg <= plaus.mass_hi, e.mass_kg
    for i in range(4):
        if e.mu_valid[i]:
            assert math.isfinite(e.mu[i]) and 0.0 <= e.mu[i] <= MU_MAX, e.mu
        if e.fx_valid[i]:
            assert math.isfinite(e.fx_N[i]), e.fx_N
        if e.wheel_flags[i] & (
            WheelFlag.WHEEL_SPEED_IMPLAUSIBLE | WheelFlag.DEFLECTION_IMPLAUSIBLE
        ):
            assert not e.fx_valid[i] and not e.mu_valid[i]
        assert not (math.isfinite(e.mu_age_s[i]) and e.mu_age_s[i] < 0)
    if e.state == Mode.INVALID_INPUT:
        assert not e.fx_valid.any()
    assert isinstance(e.mass_valid, bool) and isinstance(e.brake_active, bool)


def check_outputs(frames, dec: OutputDecoder) -> None:
    for f in frames:
        d = dec.decode(f)
        assert d is not None and d.crc_ok and d.counter_ok, (f, d and d.values)
        v = d.values
        if d.name == "BS_Mass":
            assert math.isfinite(v["Mass"]) and 0 < v["Mass"] <= 6000
        elif d.name == "BS_Mu":
            for w in ("FL", "FR", "RL", "RR"):
                if v[f"MuValid_{w}"]:
                    assert math.isfinite(v[f"Mu_{w}"]) and 0 <= v[f"Mu_{w}"] <= 1.022
        elif d.name == "BS_BrakeForce":
            for w in ("FL", "FR", "RL", "RR"):
                if v[f"FxValid_{w}"]:
                    assert math.isfinite(v[f"Fx_{w}"])


@pytest.mark.parametrize("model", ["const", "onnx"])
def test_random_frame_sequences_never_crash_the_core_and_estimates_stay_sane(model):
    friction = ann(model)

    @settings(SETTINGS, max_examples=20)
    @given(frame_sequences())
    def prop(items):
        core = ServiceCore(CFG, ann=friction)
        dec = OutputDecoder(CFG)
        out = []
        for item in items:
            core.process(item, out)  # never raises
            # stepped since the last (re)start: the estimate describes real ticks
            if core.est.stepped:
                check_estimate(core.est.estimate, core.est)
            check_outputs(out, dec)
            out.clear()
        st_ = core.stats
        assert st_.frames == sum(isinstance(i, Frame) for i in items)
        assert (
            core.agg.decoder.decoded
            + core.agg.decoder.ignored
            + sum(core.agg.errors.values())
            + st_.foreign_frames
            == st_.frames
        )

    prop()


# --- the estimator on its own: any sample, finite or not
# ---------------------------------------------------
_ANY = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e3, 1e3), st.just(0.0))
_SPEED = st.one_of(st.floats(-5.0, 200.0), _ANY)
_DEFL = st.one_of(st.floats(-0.1, 0.5), _ANY)


@st.composite
def samples(draw):
    n = draw(st.integers(1, 40))
    out = []
    base = draw(st.floats(0.0, 60.0))
    for _ in range(n):
        wild = draw(st.booleans())
        om = [draw(_SPEED) if wild else base / 0.334 * draw(st.floats(0.0, 1.2)) for _ in range(4)]
        out.append(
            SensorSample(
                draw(_SPEED) if wild else base,
                draw(st.one_of(st.floats(-15, 15), _ANY)),
                draw(st.floats(-15, 15)),
                draw(st.floats(-2, 2)),
                draw(st.one_of(st.floats(-1, 1), _ANY)),
                om,
                draw(st.booleans()),
                draw(st.one_of(st.floats(0, 3e7), _ANY)),
                [draw(_DEFL) for _ in range(4)],
                draw(st.booleans()),
            )
        )
        # the same sample held for a while (frames are 10 ms)
        for _ in range(draw(st.integers(0, 30))):
            out.append(out[-1])
    return out


@pytest.mark.parametrize("model", ["const", "onnx"])
def test_estimator_never_raises_on_any_sample_and_stays_sane(model):
    vehicle = load_vehicle("c_class")
    friction = ann(model)

    @SETTINGS
    @given(samples())
    def prop(seq):
        est = Estimator(vehicle, EstimatorConfig(), ann=friction, tire_map=_tire_map())
        for s in seq:
            e = est.step(s)
            check_estimate(e, est)

    prop()


_TM = {}


def _tire_map():
    if "tm" not in _TM:
        from brakesense.estimation.tire_map import TireMap

        _TM["tm"] = TireMap.load()
    return _TM["tm"]


def test_sanity_checks_catch_a_broken_estimate():
    """The checks above are not vacuous: they reject what a broken estimator would report."""
    est = Estimator(load_vehicle("c_class"), ann=ConstantFriction(0.8), tire_map=_tire_map())
    e = est.step(SensorSample(20.0, -3.0, 0.0, 0.0, 0.0, np.full(4, 19.0 / 0.334), True, math.nan))
    check_estimate(e, est)
    bad = e.copy()
    bad.mass_kg = 50_000.0
    with pytest.raises(AssertionError):
        check_estimate(bad, est)
    bad = e.copy()
    bad.fx_valid[:] = True
    bad.fx_N[0] = math.nan
    with pytest.raises(AssertionError):
        check_estimate(bad, est)
    bad = e.copy()
    bad.mu_valid[1] = True
    bad.mu[1] = 1.7
    with pytest.raises(AssertionError):
        check_estimate(bad, est)


@pytest.mark.parametrize(
    "field, value",
    [
        ("vx_mps", -6e307),
        ("ax_mps2", 2.1e305),
        ("ax_mps2", -1e308),
        ("omega", 1e308),
        ("omega", -1e308),
        ("ay_mps2", 1e306),
        ("vx_mps", 1e308),
    ],
)
def test_estimator_survives_finite_but_absurd_values(field, value):
    """Found by the property test above: overflowing intermediate values (filters, pitch, slip)
    never raise; the input checks flag the burst (the ay burst is too short for the ay/yaw
    cross-check, and the estimate only has to survive it) and the estimates are valid again once
    their clean time has passed."""
    est = Estimator(
        load_vehicle("c_class"), EstimatorConfig(), ann=ConstantFriction(0.8), tire_map=_tire_map()
    )
    # a constant speed: a constant deceleration would contradict it (the speed-vs-accelerometer
    # check)
    normal = dict(
        vx_mps=20.0,
        ax_mps2=-0.2,
        ay_mps2=0.0,
        yaw_rate_radps=0.0,
        swa_rad=0.0,
        omega_radps=np.full(4, 19.0 / 0.334),
        brake_on=True,
    )
    clean = int(round(est.config.signal_checks.clean_s / est.dt))
    flagged = 0
    for k in range(30 + clean + 20):
        kw = dict(normal)
        if 20 <= k < 25:
            if field == "omega":
                kw["omega_radps"] = np.array([value, 19.0 / 0.334, -value, 19.0 / 0.334])
            else:
                kw[field] = value
        e = est.step(SensorSample(**kw))
        check_estimate(e, est)
        flagged += bool(e.input_faults)
    assert flagged >= (0 if field == "ay_mps2" else clean)
    assert not e.input_faults and e.fx_valid.all()  # normal after the clean time
    assert np.all((e.fx_N < 0) & (e.fx_N > -20_000)), e.fx_N  # and no filter kept the burst


def test_an_outage_before_the_first_tick_leaves_the_estimate_unstepped():
    """Found by the property above: frames at t=0, then 5 s of silence (ticks skipped, none run):
    the estimator says it has not stepped (its estimate is still the reset one), and the first
    tick after the outage makes it a real one."""
    core = ServiceCore(CFG, ann=ConstantFriction(0.8))
    out: list = []
    for _ in range(3):
        core.process(Frame(0, 0xC8, bytes(8)), out)
    core.process(Advance(5_000_001), out)
    assert core.stats.ticks_skipped > 0 and not core.est.stepped
    core.process(Frame(5_000_001, 0xC8, bytes(8)), out)
    core.process(Advance(5_010_001), out)
    assert core.est.stepped
    check_estimate(core.est.estimate, core.est)
