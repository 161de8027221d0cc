"""The friction networks in the compiled core (friction_net) against onnxruntime on the same
weights: parity to 1e-6 (issue #17), and which graphs run where (onnx_mlp reads the stacked MLP;
any other graph, or one that does not match, stays on onnxruntime and says why)."""

from __future__ import annotations

import logging

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from test_friction import default_metadata, make_friction_onnx, random_weights

import brakesense.estimation.friction as friction
from brakesense.estimation import DEFAULT_MODEL_PATH
from brakesense.estimation.friction import FrictionANN
from brakesense.estimation.friction_net import PARITY_ABS, RELU, FrictionNet
from brakesense.estimation.onnx_mlp import read_stacked_mlp


def _worst(native: FrictionANN, ort: FrictionANN, n: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(n):
        x = (rng.normal(0.0, 1.0, (4, 4)) * rng.uniform(0.0, 4.0)).astype(np.float32)
        worst = max(worst, *(abs(a - b) for a, b in zip(native.run(x), ort.run(x))))
    return worst


def test_the_shipped_model_runs_natively_within_1e6_of_onnxruntime() -> None:
    native = FrictionANN(DEFAULT_MODEL_PATH, "native")
    ort = FrictionANN(DEFAULT_MODEL_PATH, "onnxruntime")
    assert (native.runtime, ort.runtime) == ("native", "onnxruntime")
    assert _worst(native, ort, 3000, seed=1) <= PARITY_ABS


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_weights_run_natively_within_1e6_of_onnxruntime(tmp_path, seed: int) -> None:
    path = make_friction_onnx(tmp_path / "m.onnx", random_weights(seed, scale=1.5))
    native, ort = FrictionANN(path, "native"), FrictionANN(path, runtime="onnxruntime")
    assert native.runtime == "native"
    assert _worst(native, ort, 1000, seed) <= PARITY_ABS
    # the window path the estimator calls gives the same friction too
    got = native.predict_features(25.0, -6.0, [-0.05, -0.04, -0.08, -0.02], 1800.0)
    want = ort.predict_features(25.0, -6.0, [-0.05, -0.04, -0.08, -0.02], 1800.0)
    assert got == pytest.approx(want, abs=PARITY_ABS)


def _four_subgraphs_and_concat(path) -> str:
    """The contract's other form: one network per wheel (Gather, Gemm layers) and a Concat."""
    w = random_weights(3)
    inits, nodes, outs = [], [], []
    for i in range(4):
        inits.append(numpy_helper.from_array(np.array([i], np.int64), f"row{i}"))
        nodes.append(helper.make_node("Gather", ["x", f"row{i}"], [f"x{i}"], axis=0))
        prev = f"x{i}"
        for layer, act in enumerate(["Tanh", "Sigmoid", "Sigmoid", "Sigmoid"], start=1):
            inits += [
                numpy_helper.from_array(w[f"W{layer}"][i].astype(np.float32), f"W{layer}_{i}"),
                numpy_helper.from_array(w[f"b{layer}"][i].astype(np.float32), f"b{layer}_{i}"),
            ]
            nodes += [
                helper.make_node(
                    "Gemm", [prev, f"W{layer}_{i}", f"b{layer}_{i}"], [f"g{layer}_{i}"], transB=1
                ),
                helper.make_node(act, [f"g{layer}_{i}"], [f"a{layer}_{i}"]),
            ]
            prev = f"a{layer}_{i}"
        outs.append(prev)
    nodes.append(helper.make_node("Concat", outs, ["mu"], axis=0))
    graph = helper.make_graph(
        nodes,
        "friction_ann_concat",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4, 4])],
        [helper.make_tensor_value_info("mu", TensorProto.FLOAT, [4, 1])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 9
    for k, v in default_metadata().items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return str(path)


def test_the_estimators_window_path_runs_natively_without_onnxruntime(monkeypatch) -> None:
    from brakesense.estimation import Estimator, Mode, SensorSample
    from brakesense.vehicle import VehicleParams

    ann = FrictionANN(DEFAULT_MODEL_PATH, "native")
    want = FrictionANN(DEFAULT_MODEL_PATH, "onnxruntime").predict_features(
        25.0, -6.0, [-0.05] * 4, 1800.0
    )

    def no_onnxruntime(*_args: object) -> None:
        raise AssertionError("onnxruntime called")

    monkeypatch.setattr(ann, "_run_bound", no_onnxruntime)
    assert ann.predict_features(25.0, -6.0, [-0.05] * 4, 1800.0) == pytest.approx(
        want, abs=PARITY_ABS
    )
    p = VehicleParams()
    est = Estimator(p, ann=ann)
    windows = 0
    for k in range(1500):  # 0.3 s rolling at 25 m/s, then braking at 6 m/s^2 and 5 % slip
        t = max(0.0, (k - 300) * 1e-3)
        v = 25.0 - 6.0 * t
        om = [v * (0.95 if k >= 300 else 1.0) / p.r_eff_m] * 4
        e = est.step(SensorSample(v, -6.0 if k >= 300 else 0.0, 0.0, 0.0, 0.0, om, k >= 300))
        windows += e.window_ready
    assert windows > 10 and e.state == Mode.BRAKE_ESTIMATING


def test_another_graph_stays_on_onnxruntime_and_says_why(tmp_path, caplog) -> None:
    path = _four_subgraphs_and_concat(tmp_path / "concat.onnx")
    layers, why = read_stacked_mlp(path)
    assert layers is None and "nodes" in why
    with caplog.at_level(logging.INFO, logger="brakesense.estimation.friction"):
        ann = FrictionANN(path, "native")
    assert ann.runtime == "onnxruntime" and ann.net is None
    assert "friction networks on onnxruntime (graph not the stacked MLP" in caplog.text
    assert len(ann.run(np.zeros((4, 4), np.float32))) == 4


def test_a_native_result_off_onnxruntime_is_not_used(tmp_path, caplog, monkeypatch) -> None:
    monkeypatch.setattr(friction, "PARITY_ABS", 0.0)  # any float32 rounding difference is too much
    path = make_friction_onnx(tmp_path / "m.onnx", random_weights(0, scale=1.5))
    with caplog.at_level(logging.INFO, logger="brakesense.estimation.friction"):
        ann = FrictionANN(path, "native")
    assert ann.runtime == "onnxruntime"
    assert "differs from onnxruntime by" in caplog.text


def test_a_damaged_file_is_not_read_as_a_network(tmp_path) -> None:
    path = make_friction_onnx(tmp_path / "m.onnx", random_weights(0))
    data = open(path, "rb").read()
    (tmp_path / "cut.onnx").write_bytes(data[: len(data) // 2])
    layers, why = read_stacked_mlp(tmp_path / "cut.onnx")
    assert layers is None and why.startswith("not read")
    assert read_stacked_mlp(tmp_path / "missing.onnx")[0] is None


def test_auto_is_native_where_the_core_is_compiled_or_the_reference_asked_for(monkeypatch) -> None:
    monkeypatch.delenv("BRAKESENSE_PURE_PYTHON", raising=False)
    monkeypatch.setattr(friction, "nets_compiled", lambda: True)
    assert FrictionANN(DEFAULT_MODEL_PATH).runtime == "native"
    monkeypatch.setattr(friction, "nets_compiled", lambda: False)  # no compiler at install
    assert FrictionANN(DEFAULT_MODEL_PATH).runtime == "onnxruntime"
    monkeypatch.setenv("BRAKESENSE_PURE_PYTHON", "1")  # the Python reference of the compiled core
    assert FrictionANN(DEFAULT_MODEL_PATH).runtime == "native"


def test_the_reference_runs_switch_is_the_builds_and_nets_compiled_says_what_runs() -> None:
    from brakesense._core_build import PURE_ENV, core_kind

    assert friction.PURE_ENV == PURE_ENV
    assert friction.nets_compiled() == (core_kind() == "compiled")


def test_an_unknown_runtime_is_refused() -> None:
    with pytest.raises(ValueError, match="runtime must be one of"):
        FrictionANN(DEFAULT_MODEL_PATH, runtime="cuda")


def test_relu_and_the_layer_checks() -> None:
    # one layer 4 -> 1 per wheel: relu(x . w + b), w = (1, -1, 0, 0), b = 0.5
    net = FrictionNet([[1.0, -1.0, 0.0, 0.0] * 4], [[0.5] * 4], [4, 1], [RELU])
    assert net.run([1.0, 0.0, 0, 0, 0.0, 2.0, 0, 0, 0.0, 0.0, 0, 0, -3.0, 0.0, 0, 0]) == [
        1.5,
        0.0,
        0.5,
        0.0,
    ]
    with pytest.raises(ValueError, match="do not match its sizes"):
        FrictionNet([[1.0] * 15], [[0.5] * 4], [4, 1], [RELU])
    with pytest.raises(ValueError, match="one output"):
        FrictionNet([[1.0] * 16], [[0.5] * 4], [4, 2], [RELU])


def _varint(x: int) -> bytes:
    out = b""
    while True:
        b, x = x & 0x7F, x >> 7
        out += bytes([b | (0x80 if x else 0)])
        if not x:
            return out


def _len(num: int, payload: bytes) -> bytes:
    return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def _var(num: int, value: int) -> bytes:
    return _varint(num << 3) + _varint(value)


@pytest.mark.parametrize(
    ("graph", "why"),
    [
        # TensorProto.float_data sent as a varint
        (_len(5, _len(8, b"W") + _var(2, 1) + _var(4, 3)), "not read (ValueError"),
        # a tensor name sent as a varint of a terabyte: never allocated
        (_len(5, _var(8, 10**12)), "not read (ValueError"),
        # a node without outputs
        (_len(1, _len(4, b"Reshape") + _len(1, b"x")) * 5, "without exactly one output"),
        # a length running past the end
        (_len(1, b"")[:-1] + b"\x7f", "not read (ValueError"),
    ],
)
def test_a_strange_file_is_answered_not_raised(tmp_path, graph: bytes, why: str) -> None:
    path = tmp_path / "odd.onnx"
    path.write_bytes(_len(7, graph))
    layers, reason = read_stacked_mlp(path)
    assert layers is None and why in reason
