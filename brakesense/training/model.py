"""The four per-wheel friction networks in PyTorch (paper Fig. 4, eqs. 17-22) and their ONNX export.

Per wheel: 4 -> 25 (tanh) -> 25 (sigmoid) -> 5 (sigmoid) -> 1 (sigmoid), ``y = W a + b``. The four
wheels' networks are independent (separate weights, separate losses) but are stored as stacked
tensors ``W_l [4, out, in]`` and evaluated with batched matrix products, so one forward pass serves
all wheels.

Input conditioning: the paper's normalised inputs (``x = raw / constant``,
:class:`FrictionFeatures`) have quite different spreads (the mass feature spans only 0.41-0.56),
which slows gradient training. The model therefore standardises internally, ``x' = (x - mean) /
std`` with constants fixed from the training set, and the export folds that affine map into the
first layer (``W1' = W1 / std``, ``b1' = b1 - W1' mean``), so the exported graph is exactly the
paper's network on the paper's normalised inputs (the ONNX contract of
:mod:`brakesense.estimation.friction`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from brakesense.estimation.friction import (
    CONTRACT,
    LAYER_SIZES,
    META_CONTRACT,
    META_DECEL,
    META_NORMALISATION,
    META_V0_MODE,
    META_WHEELS,
    META_WINDOW,
    FrictionFeatures,
)
from brakesense.units import WHEELS

N_WHEELS = 4
OPSET = 17


class FrictionNets(nn.Module):
    """Four stacked per-wheel networks; ``forward(x [B, 4, 4]) -> mu [B, 4]`` (``logits`` before
    f4)."""

    def __init__(
        self,
        in_mean: np.ndarray | None = None,
        in_std: np.ndarray | None = None,
        sizes: tuple[int, ...] = LAYER_SIZES,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.sizes = tuple(sizes)
        mean = (
            torch.zeros(N_WHEELS, sizes[0])
            if in_mean is None
            else torch.as_tensor(in_mean, dtype=torch.float64)
        )
        std = (
            torch.ones(N_WHEELS, sizes[0])
            if in_std is None
            else torch.as_tensor(in_std, dtype=torch.float64)
        )
        self.register_buffer("in_mean", mean.reshape(N_WHEELS, sizes[0]).to(torch.float32))
        self.register_buffer("in_std", std.reshape(N_WHEELS, sizes[0]).to(torch.float32))
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            # Glorot/Xavier uniform (suits tanh/sigmoid), zero bias; drawn from the given generator
            bound = math.sqrt(6.0 / (fan_in + fan_out))
            w = (torch.rand(N_WHEELS, fan_out, fan_in, generator=generator) * 2.0 - 1.0) * bound
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(N_WHEELS, fan_out)))

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """``x [B, 4 wheels, 4 features]`` -> pre-sigmoid output of the last layer ``[B, 4]``."""
        a = ((x - self.in_mean) / self.in_std).transpose(0, 1)  # [4, B, 4]
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            z = torch.bmm(a, w.transpose(1, 2)) + b[:, None, :]  # y = W a + b, eqs. 17-20
            if i == last:
                return z[..., 0].transpose(0, 1)
            # f1 = tanh (eq. 21), f2, f3 = sigmoid (eq. 22)
            a = torch.tanh(z) if i == 0 else torch.sigmoid(z)
        raise AssertionError("unreachable")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(x))  # f4 = sigmoid (eq. 22)

    def paper_weights(self) -> dict[str, np.ndarray]:
        """Weights on the paper's normalised inputs (standardisation folded into layer 1), float64,
        in the layout of :func:`brakesense.estimation.friction.reference_forward`: ``W1 [4,25,4]``,
        ``b1 [4,25]``..."""
        out: dict[str, np.ndarray] = {}
        mean = self.in_mean.detach().double().numpy()
        std = self.in_std.detach().double().numpy()
        for i, (w, b) in enumerate(zip(self.weights, self.biases), start=1):
            w = w.detach().double().numpy().copy()
            b = b.detach().double().numpy().copy()
            if i == 1:
                w = w / std[:, None, :]
                b = b - np.einsum("wok,wk->wo", w, mean)
            out[f"W{i}"], out[f"b{i}"] = w, b
        return out


def export_onnx(
    weights: dict[str, np.ndarray],
    path,
    features: FrictionFeatures,
    window_s: float,
    v0_mode: str,
    metadata: dict[str, str] | None = None,
    decel_source: str = "ax",
) -> bytes:
    """Write the friction ONNX model of the contract in :mod:`brakesense.estimation.friction`.

    Graph (all float32): ``x [4,4] -> Reshape [4,1,4] -> MatMul W1^T [4,4,25] -> Add b1 [4,1,25] ->
    Tanh -> MatMul/Add/Sigmoid (25) -> MatMul/Add/Sigmoid (5) -> MatMul/Add/Sigmoid (1) -> Reshape
    [4,1] = mu``. Returns the serialised bytes (also written to ``path``). Deterministic: same
    weights, same bytes.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    n_layers = len([k for k in weights if k.startswith("W")])
    inits = [
        numpy_helper.from_array(
            np.array([N_WHEELS, 1, LAYER_SIZES[0]], dtype=np.int64), "shape_in"
        ),
        numpy_helper.from_array(np.array([N_WHEELS, 1], dtype=np.int64), "shape_out"),
    ]
    nodes = [helper.make_node("Reshape", ["x", "shape_in"], ["a0"], name="reshape_in")]
    prev = "a0"
    for i in range(1, n_layers + 1):
        # [4, in, out]
        wt = np.ascontiguousarray(np.transpose(weights[f"W{i}"], (0, 2, 1))).astype(np.float32)
        b = weights[f"b{i}"].astype(np.float32)[:, None, :]  # [4, 1, out]
        inits += [numpy_helper.from_array(wt, f"W{i}T"), numpy_helper.from_array(b, f"b{i}")]
        act = "Tanh" if i == 1 else "Sigmoid"
        nodes += [
            helper.make_node("MatMul", [prev, f"W{i}T"], [f"m{i}"], name=f"matmul{i}"),
            helper.make_node("Add", [f"m{i}", f"b{i}"], [f"z{i}"], name=f"add{i}"),
            helper.make_node(act, [f"z{i}"], [f"a{i}"], name=f"{act.lower()}{i}"),
        ]
        prev = f"a{i}"
    nodes.append(helper.make_node("Reshape", [prev, "shape_out"], ["mu"], name="reshape_out"))
    graph = helper.make_graph(
        nodes,
        "friction_ann",
        inputs=[helper.make_tensor_value_info("x", TensorProto.FLOAT, [N_WHEELS, LAYER_SIZES[0]])],
        outputs=[helper.make_tensor_value_info("mu", TensorProto.FLOAT, [N_WHEELS, 1])],
        initializer=inits,
        doc_string="Per-wheel road friction classifiers 4-25-25-5-1 (tanh, sigmoid, sigmoid, "
        "sigmoid), rows FL, FR, RL, RR; Nguyen Minh & Jung 2022 Sec. 5",
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="brakesense.training",
        producer_version="1",
    )
    model.ir_version = 8  # readable by onnxruntime >= 1.10
    meta = {
        META_NORMALISATION: features.to_json(),
        META_WINDOW: repr(float(window_s)),
        META_V0_MODE: v0_mode,
        META_DECEL: decel_source,
        META_CONTRACT: CONTRACT,
        META_WHEELS: ",".join(WHEELS),
    }
    meta.update(metadata or {})
    for k in sorted(meta):
        entry = model.metadata_props.add()
        entry.key, entry.value = k, str(meta[k])
    onnx.checker.check_model(model)
    data = model.SerializeToString(deterministic=True)
    if path is not None:
        with open(path, "wb") as fh:
            fh.write(data)
    return data
