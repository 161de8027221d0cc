"""Algorithm 2: brake-window averaging, ANN inputs, ONNX runner vs the numpy reference."""

import json
import math

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from brakesense.errors import FrictionModelError, FrictionModelNotFound
from brakesense.estimation.friction import (
    DEFAULT_FEATURES,
    FrictionANN,
    FrictionFeatures,
    ann_inputs,
    reference_forward,
)
from brakesense.estimation.friction_window import BrakeWindowAverager, FrictionWindowConfig
from brakesense.units import KPH


# --- ONNX test-model builder (also used by test_pipeline.py and benchmarks/bench_estimator.py)
# -------------
def random_weights(seed: int = 0, scale: float = 0.5) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    shapes = {
        "W1": (4, 25, 4),
        "b1": (4, 25),
        "W2": (4, 25, 25),
        "b2": (4, 25),
        "W3": (4, 5, 25),
        "b3": (4, 5),
        "W4": (4, 1, 5),
        "b4": (4, 1),
    }
    return {k: rng.normal(0.0, scale, s).astype(np.float32) for k, s in shapes.items()}


def default_metadata(window_s: float = 0.02, **extra: str) -> dict[str, str]:
    meta = {
        "brakesense.normalisation": DEFAULT_FEATURES.to_json(),
        "brakesense.window_s": repr(window_s),
        "brakesense.contract": "friction-ann/1",
        "brakesense.wheels": "FL,FR,RL,RR",
        "brakesense.decel_source": "ax",
    }
    meta.update(extra)
    return meta


def make_friction_onnx(
    path,
    weights: dict[str, np.ndarray],
    metadata: dict[str, str] | None = None,
    input_name: str = "x",
    output_shape=(4, 1),
) -> str:
    """The four 4-25-25-5-1 networks as one batched-MatMul graph (the contract in friction.py)."""
    inits = [
        numpy_helper.from_array(np.array([4, 1, 4], np.int64), "shape_in"),
        numpy_helper.from_array(np.array(output_shape, np.int64), "shape_out"),
    ]
    nodes = [helper.make_node("Reshape", [input_name, "shape_in"], ["a0"])]
    acts = ["Tanh", "Sigmoid", "Sigmoid", "Sigmoid"]
    prev = "a0"
    for layer, act in enumerate(acts, start=1):
        # [4, in, out]
        w = np.ascontiguousarray(np.transpose(weights[f"W{layer}"], (0, 2, 1))).astype(np.float32)
        b = weights[f"b{layer}"].astype(np.float32)[:, None, :]  # [4, 1, out]
        inits += [numpy_helper.from_array(w, f"W{layer}T"), numpy_helper.from_array(b, f"b{layer}")]
        nodes += [
            helper.make_node("MatMul", [prev, f"W{layer}T"], [f"m{layer}"]),
            helper.make_node("Add", [f"m{layer}", f"b{layer}"], [f"z{layer}"]),
            helper.make_node(act, [f"z{layer}"], [f"a{layer}"]),
        ]
        prev = f"a{layer}"
    nodes.append(helper.make_node("Reshape", [prev, "shape_out"], ["mu"]))
    graph = helper.make_graph(
        nodes,
        "friction_ann",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, [4, 4])],
        [helper.make_tensor_value_info("mu", TensorProto.FLOAT, list(output_shape))],
        initializer=inits,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="brakesense-tests"
    )
    model.ir_version = 9
    for k, v in (default_metadata() if metadata is None else metadata).items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return str(path)


# --- features
# ------------------------------------------------------------------------------------------------
def test_ann_inputs_hand():
    # V0 25 m/s = 90 km/h -> 90/80 = 1.125; dV/dt -6 -> -0.6; slip as is; 1800 kg / 4000 = 0.45
    x = ann_inputs(25.0, -6.0, np.array([-0.05, -0.04, -0.03, -0.02]), 1800.0)
    assert x.dtype == np.float32 and x.shape == (4, 4)
    expect = [[1.125, -0.6, s, 0.45] for s in (-0.05, -0.04, -0.03, -0.02)]
    assert np.allclose(x, expect, atol=1e-7)


def test_ann_inputs_batched():
    v0 = np.array([10.0, 20.0])
    slip = np.array([[-0.1] * 4, [-0.2] * 4])
    x = ann_inputs(v0, np.array([-1.0, -2.0]), slip, np.array([1600.0, 2000.0]))
    assert x.shape == (2, 4, 4)
    assert np.allclose(x[1, 2], [20.0 * 3.6 / 80, -0.2, -0.2, 0.5])


def test_features_json_roundtrip_and_errors():
    f = FrictionFeatures(v0_kph=100.0)
    assert FrictionFeatures.from_json(f.to_json()) == f
    with pytest.raises(FrictionModelError, match="keys"):
        FrictionFeatures.from_json(json.dumps({"v0_kph": 80.0}))
    with pytest.raises(FrictionModelError, match="not JSON"):
        FrictionFeatures.from_json("{oops")
    with pytest.raises(FrictionModelError, match="non-zero"):
        FrictionFeatures.from_json(
            json.dumps({"v0_kph": 0, "decel_mps2": 10, "slip": 1, "mass_kg": 4000})
        )


# --- averaging
# ------------------------------------------------------------------------------------------------
def drive(
    avg,
    dt,
    t_end,
    v_of_t,
    slip=(-0.05, -0.04, -0.03, -0.02),
    brake=lambda t: True,
    swa_ok=lambda t: True,
):
    """Run the averager; returns [(t, v0, decel, slip)] for the windows."""
    out = []
    for k in range(int(round(t_end / dt))):
        t = k * dt
        if avg.update(v_of_t(t), list(slip), brake(t), swa_ok(t)):
            out.append((t, avg.out_v0, avg.out_decel, list(avg.out_slip)))
    return out


def test_window_hand_eq15():
    # N = 4 samples (window 4 ms at 1 kHz). Speeds 20.0 (latch V0), 19.3 (< 0.97*20 = 19.4:
    # counted), 19.25, 19.19, 19.1 dV/dt: (19.3-20)/0.001 = -700, (19.25-19.3)/0.001 = -50, -60, -90
    # -> mean = -900/4 = -225 m/s^2
    avg = BrakeWindowAverager(0.001, FrictionWindowConfig(decel_source="vx", window_s=0.004))
    assert avg.n == 4
    speeds = [20.0, 19.3, 19.25, 19.19, 19.1]
    slips = [[0.0] * 4, [-0.1] * 4, [-0.2] * 4, [-0.3] * 4, [-0.4, -0.2, 0.0, 0.2]]
    ready = [avg.update(v, s, True, True) for v, s in zip(speeds, slips)]
    assert ready == [False, False, False, False, True]
    assert avg.out_v0 == 20.0
    assert avg.out_decel == pytest.approx(-225.0)
    # mean slip (Alg. 2 lines 11-13), not the mean slip difference of eq. 16:
    # FL (-0.1-0.2-0.3-0.4)/4 = -0.25, FR -0.2, RL -0.15, RR -0.1
    assert avg.out_slip == pytest.approx([-0.25, -0.2, -0.15, -0.1])


def test_trigger_at_0p97_v0_and_back_to_back_windows():
    # v = 20 - 4.3 t from brake onset: 0.97 V0 = 19.4 reached at t = 0.6/4.3 = 0.13953 s -> first
    # counted tick t = 0.140
    dt = 0.001
    avg = BrakeWindowAverager(dt, FrictionWindowConfig.paper(decel_source="vx"))
    assert avg.n == 20
    wins = drive(avg, dt, 0.5, lambda t: 20.0 - 4.3 * t)
    t_first = 0.140 + 19 * dt  # 20 samples: t = 0.140 ... 0.159
    assert wins[0][0] == pytest.approx(t_first)
    assert [w[0] for w in wins] == pytest.approx([t_first + 0.02 * i for i in range(len(wins))])
    for _t, v0, dv, s in wins:
        assert v0 == 20.0
        assert dv == pytest.approx(-4.3, rel=1e-9)
        assert s == pytest.approx([-0.05, -0.04, -0.03, -0.02])
    assert avg.triggered


def test_default_trigger_at_0p99_v0_and_last_window_above_10kph():
    # brakesense's defaults: 0.99 V0 = 19.8 reached at t = 0.2/4.3 = 0.046512 s -> counted from
    # 0.047, ends 0.066
    dt = 0.001
    cfg = FrictionWindowConfig(decel_source="vx")
    assert (cfg.trigger_ratio, cfg.v_emit_mps) == (0.99, pytest.approx(10.0 * KPH))
    wins = drive(BrakeWindowAverager(dt, cfg), dt, 0.3, lambda t: 20.0 - 4.3 * t)
    assert wins[0][0] == pytest.approx(0.066)
    slow = drive(BrakeWindowAverager(dt, cfg), dt, 1.0, lambda t: max(11.0 * KPH - 2.0 * t, 0.0))

    def v(t):
        return max(11.0 * KPH - 2.0 * t, 0.0)

    assert slow and all(v(w[0]) > 10.0 * KPH for w in slow)
    # and the last one: the next ends 2 m/s^2 x 20 ms lower
    assert v(slow[-1][0]) < 10.0 * KPH + 2.0 * cfg.window_s
    assert FrictionWindowConfig.paper(window_s=0.01) == FrictionWindowConfig(
        trigger_ratio=0.97, v_emit_mps=5.0 * KPH, window_s=0.01
    )


def test_window_is_defined_in_time():
    def v(t):
        return 20.0 - 4.3 * t

    w1 = drive(
        BrakeWindowAverager(0.001, FrictionWindowConfig(decel_source="vx", window_s=0.02)),
        0.001,
        0.5,
        v,
    )
    a2 = BrakeWindowAverager(0.0005, FrictionWindowConfig(decel_source="vx", window_s=0.02))
    assert a2.n == 40
    w2 = drive(a2, 0.0005, 0.5, v)
    assert len(w1) == len(w2)
    # same windows in seconds (ends differ by less than one sample), same features
    assert np.allclose([w[0] for w in w1], [w[0] for w in w2], atol=0.001)
    assert np.allclose([w[2] for w in w1], [w[2] for w in w2])
    # 10 ms at 2 kHz is 20 samples, like the paper's 20 samples at 1 kHz
    assert (
        BrakeWindowAverager(0.0005, FrictionWindowConfig(decel_source="vx", window_s=0.01)).n == 20
    )


def test_relatch_each_window_literal_mode():
    cfg = FrictionWindowConfig.paper(decel_source="vx", relatch_v0_each_window=True)
    wins = drive(BrakeWindowAverager(0.001, cfg), 0.001, 0.6, lambda t: 20.0 - 4.3 * t)
    # first window as before; then V0 is latched again at t = 0.160 (v = 19.312) and the next window
    # waits for v < 0.97*19.312 = 18.73264, i.e. t > (20-18.73264)/4.3 = 0.29474 -> counted from
    # 0.295, ends at 0.314
    assert wins[0][1] == 20.0
    assert wins[1][1] == pytest.approx(20.0 - 4.3 * 0.160)
    assert wins[1][0] == pytest.approx(0.314)


def test_release_relatches_v0_and_steering_drops_partial_window():
    dt = 0.001
    avg = BrakeWindowAverager(dt, FrictionWindowConfig.paper(decel_source="vx"))

    # brake from 0 to 0.2 s, release 0.2-0.3 s, brake again from 0.3 s
    def v(t):
        return 20.0 - 4.3 * t

    wins = drive(avg, dt, 0.5, v, brake=lambda t: not (0.2 <= t < 0.3))
    second = [w for w in wins if w[0] > 0.3]
    assert second and all(w[1] == pytest.approx(v(0.3)) for w in second)
    # steering beyond 20 deg for 5 ms in the middle of a window: that window is lost, the next ones
    # restart cleanly
    avg2 = BrakeWindowAverager(dt, FrictionWindowConfig.paper(decel_source="vx"))
    wins2 = drive(avg2, dt, 0.3, v, swa_ok=lambda t: not (0.165 <= t < 0.170))
    ends = [round(w[0], 6) for w in wins2]
    # restart at 0.170 -> 0.170 ... 0.189
    assert 0.159 in ends and 0.179 not in ends and 0.189 in ends
    assert all(w[1] == 20.0 for w in wins2)  # V0 kept through the steering excursion


def test_no_windows_below_5kph_and_outputs_held():
    dt = 0.001
    avg = BrakeWindowAverager(dt, FrictionWindowConfig.paper(decel_source="vx"))

    def v(t):
        return max(6.0 * KPH - 2.0 * t, 0.0)  # from 6 km/h down to 0 at 2 m/s^2

    wins = drive(avg, dt, 1.0, v)
    assert all(v(w[0]) > 5.0 * KPH for w in wins)
    last = (avg.out_v0, avg.out_decel)
    assert last == (wins[-1][1], wins[-1][2])  # held after the last emitted window


def test_interrupt_forgets_previous_speed():
    avg = BrakeWindowAverager(0.001, FrictionWindowConfig(decel_source="vx", window_s=0.002))
    avg.update(20.0, [0.0] * 4, True, True)
    avg.update(19.0, [0.0] * 4, True, True)  # counted, count = 1
    avg.interrupt()
    assert avg.count == 0
    assert not avg.update(18.9, [0.0] * 4, True, True)  # no previous speed: not counted
    assert avg.count == 0
    assert not avg.update(18.8, [0.0] * 4, True, True)
    assert avg.update(18.7, [0.0] * 4, True, True)
    assert avg.out_decel == pytest.approx(-100.0)


# --- ANN ----------------------------------------------------------------------------------------
def test_reference_forward_hand():
    # all weights 0 except W4 = 1: a1 = tanh(0) = 0, a2 = sigmoid(0) = 0.5, a3 = sigmoid(0) = 0.5,
    # mu = sigmoid(5 * 0.5) = 1/(1+exp(-2.5)) = 0.924141820
    w = {k: np.zeros_like(v) for k, v in random_weights().items()}
    w["W4"][:] = 1.0
    mu = reference_forward(w, np.ones((4, 4)))
    assert mu == pytest.approx([0.924141820] * 4)


@pytest.mark.parametrize("runtime", ["onnxruntime", "native"])
def test_onnx_matches_numpy_reference(tmp_path, runtime):
    w = random_weights(3, scale=1.0)
    ann = FrictionANN(make_friction_onnx(tmp_path / "m.onnx", w), runtime=runtime)
    assert ann.runtime == runtime
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = rng.normal(0, 1, (4, 4)).astype(np.float32)
        assert np.allclose(ann.run(x), reference_forward(w, x), atol=1e-6, rtol=0)
    # raw-feature entry point == reference on the normalised features
    slip = [-0.08, -0.07, -0.05, -0.04]
    mu = ann.predict_features(25.0, -6.5, slip, 1850.0)
    assert np.allclose(
        mu, reference_forward(w, ann_inputs(25.0, -6.5, np.array(slip), 1850.0)), atol=1e-6
    )
    assert (
        ann.window_s == 0.02 and ann.features == DEFAULT_FEATURES and ann.v0_mode == "brake_onset"
    )


@pytest.mark.parametrize("runtime", ["onnxruntime", "native"])
def test_onnx_flat_output_shape_accepted(tmp_path, runtime):
    w = random_weights(4)
    ann = FrictionANN(make_friction_onnx(tmp_path / "m.onnx", w, output_shape=(4,)), runtime)
    x = np.full((4, 4), 0.3, np.float32)
    assert np.allclose(ann.run(x), reference_forward(w, x), atol=1e-6)


def test_model_errors(tmp_path):
    with pytest.raises(FrictionModelNotFound, match="brakesense train"):
        FrictionANN(tmp_path / "none.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(FrictionModelError, match="cannot load"):
        FrictionANN(bad)
    w = random_weights()
    with pytest.raises(FrictionModelError, match="input named 'x'"):
        FrictionANN(make_friction_onnx(tmp_path / "a.onnx", w, input_name="features"))
    with pytest.raises(FrictionModelError, match="brakesense.window_s"):
        FrictionANN(
            make_friction_onnx(
                tmp_path / "b.onnx", w, {"brakesense.normalisation": DEFAULT_FEATURES.to_json()}
            )
        )
    with pytest.raises(FrictionModelError, match="v0_mode"):
        FrictionANN(
            make_friction_onnx(
                tmp_path / "c.onnx", w, default_metadata(**{"brakesense.v0_mode": "x"})
            )
        )


def test_predict_is_deterministic(tmp_path):
    w = random_weights(5)
    a = FrictionANN(make_friction_onnx(tmp_path / "m.onnx", w))
    b = FrictionANN(tmp_path / "m.onnx")
    r1 = [a.predict_features(20.0 + i, -5.0, [-0.05] * 4, 1800.0) for i in range(20)]
    r2 = [b.predict_features(20.0 + i, -5.0, [-0.05] * 4, 1800.0) for i in range(20)]
    assert r1 == r2
    assert all(math.isfinite(v) for row in r1 for v in row)


def test_window_deceleration_from_the_accelerometer_is_its_mean():
    # decel_source="ax" (the default): the window's deceleration is the mean of ax over its samples,
    # here ax = -5, -6, -7, -8 -> -6.5 m/s^2, whatever the (noisy) speed samples do.
    avg = BrakeWindowAverager(0.001, FrictionWindowConfig(window_s=0.004))
    vx = [20.0, 19.0, 19.3, 19.1, 19.2, 19.0]  # first sample latches V0; 0.97*V0 = 19.4
    ax = [0.0, -5.0, -6.0, -7.0, -8.0, -9.0]
    ready = [avg.update(v, [-0.05] * 4, True, True, a) for v, a in zip(vx, ax)]
    assert ready.index(True) == 4  # samples 1..4 (sample 0 latches V0 and gives the previous speed)
    assert avg.out_decel == pytest.approx((-5.0 - 6.0 - 7.0 - 8.0) / 4)


def test_window_with_a_locked_wheel_gives_no_friction_update():
    avg = BrakeWindowAverager(0.001, FrictionWindowConfig(window_s=0.003))
    slips = [-0.06, -0.06, -0.95, -0.06]  # RL locked
    out = [
        avg.update(20.0 - 0.01 * k - (1.0 if k else 0.0), slips, True, True, -7.0) for k in range(8)
    ]
    assert not any(out)
    ok = BrakeWindowAverager(0.001, FrictionWindowConfig(window_s=0.003))
    out = [
        ok.update(20.0 - 0.01 * k - (1.0 if k else 0.0), [-0.06] * 4, True, True, -7.0)
        for k in range(8)
    ]
    assert any(out)


def test_decel_source_mismatch_between_model_and_estimator_is_refused(tmp_path):
    from brakesense.errors import FrictionModelError
    from brakesense.estimation import Estimator, EstimatorConfig
    from brakesense.vehicle import load_vehicle

    p = make_friction_onnx(
        tmp_path / "vx.onnx",
        random_weights(1),
        default_metadata(**{"brakesense.decel_source": "vx"}),
    )
    with pytest.raises(FrictionModelError, match="decel_source='vx'"):
        Estimator(load_vehicle(), EstimatorConfig(), model_path=p)
    Estimator(
        load_vehicle(),
        EstimatorConfig(friction=FrictionWindowConfig(decel_source="vx")),
        model_path=p,
    )


def test_window_limits_the_model_was_trained_on_are_checked(tmp_path, caplog):
    from brakesense.estimation import Estimator, EstimatorConfig
    from brakesense.vehicle import load_vehicle

    trained = {"brakesense.trigger_ratio": "0.99", "brakesense.v_emit_mps": repr(10.0 * KPH)}
    p = make_friction_onnx(tmp_path / "m.onnx", random_weights(1), default_metadata(**trained))
    assert FrictionANN(p).trigger_ratio == 0.99 and FrictionANN(p).v_emit_mps == pytest.approx(
        10.0 * KPH
    )
    with caplog.at_level("WARNING", logger="brakesense.estimation.pipeline"):
        # the defaults: what it was trained on
        Estimator(load_vehicle(), EstimatorConfig(), model_path=p)
        assert not caplog.records
        Estimator(load_vehicle(), EstimatorConfig.paper(), model_path=p)  # runs, and says so
    assert "from 0.99 V0 down to 10 km/h" in caplog.text and "0.97 V0 down to 5 km/h" in caplog.text
    bad = make_friction_onnx(
        tmp_path / "bad.onnx",
        random_weights(1),
        default_metadata(**{"brakesense.v_emit_mps": "fast"}),
    )
    with pytest.raises(FrictionModelError, match="v_emit_mps' must be a non-negative number"):
        FrictionANN(bad)


def test_the_shipped_model_records_the_windows_it_was_trained_on():
    ann = FrictionANN()
    cfg = FrictionWindowConfig()
    assert (ann.trigger_ratio, ann.v_emit_mps) == (cfg.trigger_ratio, cfg.v_emit_mps)
