"""The four per-wheel friction networks evaluated in the compiled core (eqs. 17-22).

``a_out = act(W a_in + b)`` per layer and wheel, in double precision from the model's float32
weights (:mod:`.onnx_mlp` reads them). An onnxruntime call costs ~15-35 us on this project's
machines whatever the network's size, more than the rest of a tick; the 4 x (4-25-25-5-1) networks
are ~3,400 multiply-adds. onnxruntime computes in float32, so the two differ by ~1e-7;
:class:`~brakesense.estimation.friction.FrictionANN` uses this only after both gave the same outputs
within :data:`PARITY_ABS` on the same inputs. Double precision in C is also the same on every CPU,
where onnxruntime's float32 kernels round differently with AVX2 and AVX-512.

How it is fast under mypyc (one call of the shipped model, same process, against onnxruntime's 15.5
us): the weights in ``list[float]`` cost 90 us (every element a boxed float); in ``librt.vecs.vec
[float]`` (mypyc's runtime library: unboxed doubles) 19 us; with ``i64`` indices (no tagged-int
conversion per access) 8.2 us. ``tanh`` as ``1 - 2 / (exp(2 z) + 1)``: mypyc compiles
``math.exp`` to the C function, ``math.tanh`` would be a call back into Python per neuron.
"""

from __future__ import annotations

import math
from typing import Final

from librt.vecs import vec
from mypy_extensions import i64

PARITY_ABS: Final = 1e-6  # |native - onnxruntime| allowed on every output (issue #17)
TANH: Final = 0
SIGMOID: Final = 1
RELU: Final = 2


def _activate(kind: int, z: float) -> float:
    if kind == SIGMOID:
        if z < -700.0:  # exp would overflow: the limit
            return 0.0
        return 1.0 / (1.0 + math.exp(-z))
    if kind == TANH:
        if z > 20.0:  # 1 - tanh(20) < 1e-17: the limit, without exp's overflow further out
            return 1.0
        if z < -20.0:
            return -1.0
        return 1.0 - 2.0 / (math.exp(2.0 * z) + 1.0)
    return 0.0 if z < 0.0 else z  # (NaN passes, as in onnxruntime)


class FrictionNet:
    """Stacked per-wheel networks: ``weights[l]`` of layer ``l`` flattened as ``[wheel][out][in]``,
    ``biases[l]`` as ``[wheel][out]``, ``sizes`` the layer widths from the input's (4) to the
    output's (1), ``kinds`` each layer's activation (TANH, SIGMOID or RELU)."""

    def __init__(
        self,
        weights: list[list[float]],
        biases: list[list[float]],
        sizes: list[int],
        kinds: list[int],
    ) -> None:
        n = len(kinds)
        if not (len(weights) == len(biases) == n == len(sizes) - 1 and n > 0 and sizes[-1] == 1):
            raise ValueError("FrictionNet: one weight, bias and activation per layer, one output")
        for k in range(n):
            if len(weights[k]) != 4 * sizes[k] * sizes[k + 1] or len(biases[k]) != 4 * sizes[k + 1]:
                raise ValueError(f"FrictionNet: layer {k + 1}'s weights do not match its sizes")
        self.weights: list[vec[float]] = [vec[float](w) for w in weights]
        self.biases: list[vec[float]] = [vec[float](b) for b in biases]
        self.sizes = sizes
        self.kinds = kinds
        width = max(sizes)
        self._a: vec[float] = vec[float]([0.0] * width)  # the layer input of one wheel
        self._z: vec[float] = vec[float]([0.0] * width)  # its output
        self.mu: list[float] = [0.0, 0.0, 0.0, 0.0]

    def run(self, x: list[float]) -> list[float]:
        """mu per wheel from the normalised inputs ``x`` (16 values, row i = wheel i); returns a new
        list."""
        n0 = self.sizes[0]
        a = self._a
        for w in range(4):
            for k in range(n0):
                a[k] = x[w * n0 + k]
            self.mu[w] = self._wheel(w)
        return list(self.mu)

    def _wheel(self, w: i64) -> float:
        a = self._a
        z = self._z
        sizes = self.sizes
        for layer in range(len(self.kinds)):
            n_in: i64 = sizes[layer]
            n_out: i64 = sizes[layer + 1]
            wt = self.weights[layer]
            b = self.biases[layer]
            kind = self.kinds[layer]
            base: i64 = w * n_out * n_in
            j: i64 = 0
            while j < n_out:
                s = b[w * n_out + j]
                row: i64 = base + j * n_in
                k: i64 = 0
                while k < n_in:
                    s += a[k] * wt[row + k]
                    k += 1
                z[j] = _activate(kind, s)
                j += 1
            a, z = z, a
        return a[0]
