"""The layers of a friction model whose ONNX graph is the contract's stacked MLP, read from its
file.

The graph :func:`brakesense.training.model.export_onnx` writes (the contract's first form in
:mod:`brakesense.estimation.friction`)::

    x [4,4] -> Reshape [4,1,4]
      -> (MatMul W [4,n_in,n_out] -> Add b [4,1,n_out] -> Tanh | Sigmoid | Relu) x layers
      -> Reshape [4,1] = mu

:func:`read_stacked_mlp` returns its layers, or ``None`` with the reason for any other graph (four
sub-graphs and a Concat, other operators, external or non-float32 weights): such a model runs on
onnxruntime as before. The file is read with a few lines of protobuf wire format (ModelProto ->
GraphProto -> NodeProto / TensorProto field numbers of onnx.proto3): the daemon never imports onnx.
:class:`~brakesense.estimation.friction.FrictionANN` checks the layers against onnxruntime on the
same inputs before it uses them.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# onnx.proto3 field numbers
_MODEL_GRAPH = 7
_GRAPH_NODE, _GRAPH_INITIALIZER = 1, 5
_NODE_INPUT, _NODE_OUTPUT, _NODE_OP = 1, 2, 4
_TENSOR_DIMS, _TENSOR_TYPE, _TENSOR_FLOATS, _TENSOR_INT64S = 1, 2, 4, 7
_TENSOR_NAME, _TENSOR_RAW, _TENSOR_LOCATION = 8, 9, 14
_FLOAT, _INT64 = 1, 7  # TensorProto.DataType
ACTIVATIONS = ("Tanh", "Sigmoid", "Relu")


@dataclass(frozen=True)
class MlpLayer:
    """One layer of the four stacked networks: ``a_out = act(a_in @ weight[w] + bias[w])`` for
    wheel ``w``; ``weight [4, n_in, n_out]``, ``bias [4, n_out]`` (float32 values)."""

    weight: np.ndarray
    bias: np.ndarray
    activation: str  # one of ACTIVATIONS


@dataclass
class _Node:
    op: str
    inputs: list[str]
    outputs: list[str]


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        if i >= len(buf):
            raise ValueError("truncated varint")
        b = buf[i]
        i += 1
        v |= (b & 0x7F) << shift
        if not b & 0x80:
            return v, i
        shift += 7


def _fields(buf: bytes) -> list[tuple[int, int, int | bytes]]:
    """(field number, wire type, value) of one message: an int for a varint, the bytes of every
    other wire type (fixed 64 and 32 bit, length-delimited)."""
    out: list[tuple[int, int, int | bytes]] = []
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
            out.append((num, wt, v))
            continue
        if wt == 2:
            n, i = _varint(buf, i)
        elif wt in (1, 5):
            n = 8 if wt == 1 else 4
        else:
            raise ValueError(f"wire type {wt}")
        if i + n > len(buf):
            raise ValueError("truncated field")
        out.append((num, wt, buf[i : i + n]))
        i += n
    return out


def _bytes(v: int | bytes) -> bytes:
    """A length-delimited field's bytes; a varint where they belong is a damaged file (never taken
    as a length to allocate)."""
    if not isinstance(v, bytes):
        raise ValueError("a varint where bytes belong")
    return v


def _int(v: int | bytes) -> int:
    if not isinstance(v, int):
        raise ValueError("bytes where a varint belongs")
    return v


def _varints(v: int | bytes) -> list[int]:
    """A repeated integer field: one varint, or a packed run of them."""
    if isinstance(v, int):
        return [v]
    i, out = 0, []
    while i < len(v):
        x, i = _varint(v, i)
        out.append(x)
    return out


def _signed64(x: int) -> int:
    return x - (1 << 64) if x >> 63 else x


def _tensor(buf: bytes) -> tuple[str, np.ndarray | None]:
    """(name, values) of a TensorProto; values None for a type or storage this reader does not
    take."""
    name, dims, dtype = "", [], 0
    raw: bytes | None = None
    floats: list[float] = []
    ints: list[int] = []
    for num, _, v in _fields(buf):
        if num == _TENSOR_NAME:
            name = _bytes(v).decode()
        elif num == _TENSOR_DIMS:
            dims += [_signed64(x) for x in _varints(v)]
        elif num == _TENSOR_TYPE:
            dtype = _int(v)
        elif num == _TENSOR_RAW:
            raw = _bytes(v)
        elif num == _TENSOR_FLOATS:  # packed (length-delimited) or one fixed32 value
            b = _bytes(v)
            if len(b) % 4:
                raise ValueError("float_data not a whole number of floats")
            floats += list(struct.unpack(f"<{len(b) // 4}f", b))
        elif num == _TENSOR_INT64S:
            ints += [_signed64(x) for x in _varints(v)]
        elif num == _TENSOR_LOCATION and _int(v) == 1:  # EXTERNAL
            return name, None
    if dtype == _FLOAT:
        arr = np.frombuffer(raw, "<f4") if raw is not None else np.array(floats, np.float32)
    elif dtype == _INT64:
        arr = np.frombuffer(raw, "<i8") if raw is not None else np.array(ints, np.int64)
    else:
        return name, None
    if any(d < 0 for d in dims) or arr.size != (int(np.prod(dims)) if dims else 1):
        return name, None
    return name, arr.reshape(dims)


def _node(buf: bytes) -> _Node:
    node = _Node("", [], [])
    for num, _, v in _fields(buf):
        if num == _NODE_INPUT:
            node.inputs.append(_bytes(v).decode())
        elif num == _NODE_OUTPUT:
            node.outputs.append(_bytes(v).decode())
        elif num == _NODE_OP:
            node.op = _bytes(v).decode()
    return node


def _graph(path: Path) -> tuple[list[_Node], dict[str, np.ndarray | None]]:
    graphs = [v for num, _, v in _fields(path.read_bytes()) if num == _MODEL_GRAPH]
    if len(graphs) != 1:
        raise ValueError("no graph")
    nodes: list[_Node] = []
    inits: dict[str, np.ndarray | None] = {}
    for num, _, v in _fields(_bytes(graphs[0])):
        if num == _GRAPH_NODE:
            nodes.append(_node(_bytes(v)))
        elif num == _GRAPH_INITIALIZER:
            name, arr = _tensor(_bytes(v))
            inits[name] = arr
    return nodes, inits


def read_stacked_mlp(path: str | Path) -> tuple[list[MlpLayer] | None, str]:
    """The layers of ``path``'s graph if it is the contract's stacked MLP (``(layers, "")``), else
    ``(None, why)``."""
    try:
        return _match(*_graph(Path(path)))
    # whatever a damaged or unusual file makes of this reader (struct, index, decode, numpy
    # errors): that model runs on onnxruntime, which loaded it
    except Exception as exc:
        return None, f"not read ({type(exc).__name__}: {exc})"


def _match(
    nodes: list[_Node], inits: dict[str, np.ndarray | None]
) -> tuple[list[MlpLayer] | None, str]:
    if len(nodes) < 5 or (len(nodes) - 2) % 3:
        return None, f"{len(nodes)} nodes, not Reshape + 3 per layer + Reshape"
    if any(len(n.outputs) != 1 for n in nodes):
        return None, "a node without exactly one output"
    first, last = nodes[0], nodes[-1]
    if first.op != "Reshape" or first.inputs[:1] != ["x"] or last.op != "Reshape":
        return None, "not x -> Reshape ... -> Reshape"
    if last.outputs != ["mu"]:
        return None, "the last Reshape does not give 'mu'"
    prev = first.outputs[0]
    layers: list[MlpLayer] = []
    for k in range(1, len(nodes) - 1, 3):
        mm, add, act = nodes[k], nodes[k + 1], nodes[k + 2]
        if mm.op != "MatMul" or add.op != "Add" or act.op not in ACTIVATIONS:
            return None, f"layer {len(layers) + 1}: {mm.op}/{add.op}/{act.op}"
        if mm.inputs[:1] != [prev] or add.inputs[:1] != mm.outputs or act.inputs != add.outputs:
            return None, f"layer {len(layers) + 1}: not a chain"
        w = inits.get(mm.inputs[1]) if len(mm.inputs) == 2 else None
        b = inits.get(add.inputs[1]) if len(add.inputs) == 2 else None
        if w is None or b is None or w.dtype != np.float32 or b.dtype != np.float32:
            return None, f"layer {len(layers) + 1}: weights not float32 initializers"
        n_in = layers[-1].weight.shape[2] if layers else 4
        if w.ndim != 3 or w.shape[:2] != (4, n_in) or b.size != 4 * w.shape[2]:
            return None, f"layer {len(layers) + 1}: shapes {w.shape} / {b.shape}"
        layers.append(MlpLayer(w, b.reshape(4, w.shape[2]), act.op))
        prev = act.outputs[0]
    if last.inputs[:1] != [prev] or layers[-1].weight.shape[2] != 1:
        return None, "the output is not one value per wheel"
    return layers, ""
