"""Per-wheel road friction: brake-window averaging and the ANN classifier (paper Sec. 5, eqs. 15-22,
Alg. 2).

The brake-window averaging that feeds the networks (Algorithm 2 first part) is
:mod:`brakesense.estimation.friction_window`.

ANN classifier (:class:`FrictionANN`, Algorithm 2 second part, eqs. 17-22)
--------------------------------------------------------------------------
Input of wheel i: ``x_i = [V0/80, dVx_mean/10, sigma_mean_i, m_v/4000]`` (Alg. 2 ANN line 1). The
paper does not state units: its training speeds are 25-107 km/h and masses 1642-2042 kg, so ``V0``
is in **km/h** (0.3-1.3 after /80; in m/s it would be 0.1-0.4), ``dVx`` in m/s^2 (a full stop, about
-10 m/s^2 -> -1), mass in kg (~0.4-0.5). Deceleration and slip keep their sign (negative when
braking), as in the paper. These constants live in :class:`FrictionFeatures` (``DEFAULT_FEATURES``);
the training code imports them and writes them into the model (``brakesense.normalisation``), and
the estimator normalises with the constants the model declares.

Per wheel: 4 -> 25 (tanh, eq. 21) -> 25 (sigmoid) -> 5 (sigmoid) -> 1 (sigmoid, eq. 22), y = W a + b
with ``W1 [25,4] ... W4 [1,5]`` (eqs. 17-20). When ``dVx_mean == 0`` the paper outputs mu = 0 (Alg.
2 ANN lines 7-8); the integrated estimator instead does not run the network and keeps the last valid
mu.

ONNX contract (one file for the four wheels; the training engineer exports to this)
-----------------------------------------------------------------------------------
* opset >= 13, one input ``"x"``: ``tensor(float)`` (float32), shape ``[4, 4]``: row i = wheel i
  (FL, FR, RL, RR), columns = normalised ``[V0, dVx_mean, sigma_mean_i, m_v]`` as above.
* one output ``"mu"``: ``tensor(float)``, shape ``[4, 1]`` or ``[4]``: road friction of wheel i, mu0
  = 1 convention (``brakesense.tire``), nominally in (0, 1) from the sigmoid output layer.
* the four per-wheel networks are inside the one graph (e.g. x -> Reshape [4,1,4] -> MatMul with
  stacked ``W1^T [4,4,25]`` -> Add ``b1 [4,1,25]`` -> Tanh -> ... -> Sigmoid [4,1,1] -> Reshape
  [4,1]; or four sub-graphs and a Concat). :func:`reference_forward` is the numpy reference it must
  reproduce.
* ``metadata_props`` (string key/values):

  - ``brakesense.normalisation`` (required): JSON of :class:`FrictionFeatures`, e.g.
    ``{"v0_kph": 80.0, "decel_mps2": 10.0, "slip": 1.0, "mass_kg": 4000.0}`` (input = raw /
    constant).
  - ``brakesense.window_s`` (required): averaging window in seconds used for the training data, e.g.
    ``"0.02"``; the estimator refuses a model whose window differs from its configuration.
  - ``brakesense.v0_mode`` (optional, default ``"brake_onset"``): ``"brake_onset"`` or
    ``"per_window"`` (``relatch_v0_each_window``); must match the estimator configuration.
  - ``brakesense.trigger_ratio``, ``brakesense.v_emit_mps`` (optional): the windows the training
    data came from (``FrictionWindowConfig.trigger_ratio`` / ``v_emit_mps``); an estimator
    configured otherwise runs, and logs a warning: its network then reads windows of a part of the
    braking it was not trained on.
  - ``brakesense.vehicle``, ``brakesense.vehicle_sha256``, ``brakesense.tire_sha256`` (optional):
    the car the training runs were simulated on (its name, sha256 of its vehicle file and .tir
    file); ``serve`` and ``replay`` warn when the configured vehicle differs
    (:func:`brakesense.service.core.model_vehicle_mismatch`).
  - ``brakesense.contract`` (optional): ``"friction-ann/1"``; ``brakesense.wheels``:
    ``"FL,FR,RL,RR"``; anything else (data set, date) is kept in :attr:`FrictionANN.metadata`.

The runner loads the file with onnxruntime (CPU, intra_op_num_threads = inter_op_num_threads = 1,
sequential execution), which checks the contract. A graph of the first form (the one ``brakesense
train`` exports) then runs in the compiled core (:mod:`.friction_net`, its weights read by
:mod:`.onnx_mlp`), once it gave onnxruntime's outputs within 1e-6 on 64 inputs: one window costs
about half an onnxruntime call. Any other graph, or ``runtime="onnxruntime"``, runs one
onnxruntime call per window for all four wheels, on preallocated input/output arrays bound once
(onnxruntime IO binding).
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Protocol

import numpy as np

import brakesense.estimation.friction_net as _nets
from brakesense.errors import FrictionModelError, FrictionModelNotFound
from brakesense.estimation.friction_net import PARITY_ABS, RELU, SIGMOID, TANH, FrictionNet
from brakesense.estimation.friction_window import DECEL_SOURCES
from brakesense.estimation.onnx_mlp import read_stacked_mlp
from brakesense.units import KPH

log = logging.getLogger(__name__)

DEFAULT_MODEL_PATH = (
    Path(__file__).resolve().parent.parent / "data" / "models" / "friction_ann_c_class.onnx"
)
LAYER_SIZES = (4, 25, 25, 5, 1)  # paper Fig. 4
META_NORMALISATION = "brakesense.normalisation"
META_WINDOW = "brakesense.window_s"
META_V0_MODE = "brakesense.v0_mode"
META_DECEL = "brakesense.decel_source"
META_TRIGGER = "brakesense.trigger_ratio"
META_V_EMIT = "brakesense.v_emit_mps"
META_VEHICLE = "brakesense.vehicle"
META_VEHICLE_SHA = "brakesense.vehicle_sha256"
META_TIRE_SHA = "brakesense.tire_sha256"
META_CONTRACT = "brakesense.contract"
META_WHEELS = "brakesense.wheels"
CONTRACT = "friction-ann/1"
V0_MODES = ("brake_onset", "per_window")
# FrictionANN's runtimes: "native" evaluates a stacked-MLP graph in the core once it matched
# onnxruntime (friction_net), any other graph on onnxruntime; "auto" the same where the core is
# compiled (or BRAKESENSE_PURE_PYTHON asks for the Python reference), else onnxruntime;
# "onnxruntime" always on onnxruntime
RUNTIMES = ("auto", "native", "onnxruntime")
PARITY_INPUTS = 64  # inputs the native evaluation is checked on against onnxruntime at load
# brakesense._core_build.PURE_ENV (not imported: _core_build imports this package; a test holds them
# equal)
PURE_ENV = "BRAKESENSE_PURE_PYTHON"


def nets_compiled() -> bool:
    """Whether :mod:`.friction_net` runs as the C extension (the whole core is compiled or none of
    it, brakesense._core_build)."""
    return not str(getattr(_nets, "__file__", "")).endswith(".py")


# --- features ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrictionFeatures:
    """ANN input normalisation (Alg. 2 ANN line 1): each feature is divided by its constant.

    ``v0_kph``: V0 is converted m/s -> km/h, then divided by this; ``decel_mps2``: dVx_mean [m/s^2];
    ``slip``: mean slip ratio [-]; ``mass_kg``: estimated mass [kg]. Feature order: v0, decel, slip,
    mass.
    """

    v0_kph: float = 80.0
    decel_mps2: float = 10.0
    slip: float = 1.0
    mass_kg: float = 4000.0

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> FrictionFeatures:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise FrictionModelError(
                f"'{META_NORMALISATION}' is not JSON ({exc}); expected e.g. "
                f"{DEFAULT_FEATURES.to_json()}"
            ) from exc
        names = {f.name for f in fields(cls)}
        if not isinstance(data, dict) or set(data) != names:
            raise FrictionModelError(
                f"'{META_NORMALISATION}' must have exactly the keys {sorted(names)}, got {data!r}"
            )
        vals = {}
        for k, v in data.items():
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not math.isfinite(v)
                or v == 0
            ):
                raise FrictionModelError(
                    f"'{META_NORMALISATION}': '{k}' must be a finite non-zero number, got {v!r}"
                )
            vals[k] = float(v)
        return cls(**vals)


DEFAULT_FEATURES = FrictionFeatures()


def ann_inputs(
    v0_mps: float | np.ndarray,
    decel_mps2: float | np.ndarray,
    slip: np.ndarray,
    mass_kg: float | np.ndarray,
    features: FrictionFeatures = DEFAULT_FEATURES,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Normalised ANN inputs, float32 ``[..., 4, 4]``: row = wheel (FL, FR, RL, RR), column =
    feature.

    ``v0_mps`` V0 [m/s], ``decel_mps2`` window-mean dVx/dt [m/s^2] (negative when braking), ``slip``
    window-mean slip per wheel ``[..., 4]``, ``mass_kg`` [kg]. Scalars broadcast over the leading
    shape.
    """
    slip = np.asarray(slip, dtype=float)
    v0 = np.asarray(v0_mps, dtype=float)
    dv = np.asarray(decel_mps2, dtype=float)
    m = np.asarray(mass_kg, dtype=float)
    lead = np.broadcast_shapes(v0.shape, dv.shape, m.shape, slip.shape[:-1])
    if out is None:
        out = np.empty(lead + (4, 4), dtype=np.float32)
    out[..., 0] = (v0 / (KPH * features.v0_kph))[..., None]
    out[..., 1] = (dv / features.decel_mps2)[..., None]
    out[..., 2] = slip / features.slip
    out[..., 3] = (m / features.mass_kg)[..., None]
    return out


# --- ANN ------------------------------------------------------------------------------------------
def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-z))


def reference_forward(weights: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """Numpy forward pass of the four per-wheel networks (eqs. 17-22), float64.

    ``weights``: ``W1 [4,25,4]``, ``b1 [4,25]``, ``W2 [4,25,25]``, ``b2 [4,25]``, ``W3 [4,5,25]``,
    ``b3 [4,5]``, ``W4 [4,1,5]``, ``b4 [4,1]`` (leading axis = wheel, ``y = W a + b``).
    ``x``: ``[..., 4, 4]`` (wheel, feature). Returns mu ``[..., 4]``.
    """
    a = np.asarray(x, dtype=float)[..., None]  # [..., 4, 4, 1]
    w = {k: np.asarray(v, dtype=float) for k, v in weights.items()}
    a = np.tanh(w["W1"] @ a + w["b1"][..., None])  # eq. 17 with f1 = tanh (eq. 21)
    a = _sigmoid(w["W2"] @ a + w["b2"][..., None])  # eq. 18
    a = _sigmoid(w["W3"] @ a + w["b3"][..., None])  # eq. 19
    a = _sigmoid(w["W4"] @ a + w["b4"][..., None])  # eq. 20, f4 sigmoid (eq. 22)
    return a[..., 0, 0]


class FrictionModel(Protocol):
    """What the estimator needs from a friction classifier (:class:`FrictionANN`,
    :class:`ConstantFriction`)."""

    features: FrictionFeatures
    window_s: float | None
    v0_mode: str | None
    decel_source: str | None

    def predict_features(
        self, v0_mps: float, decel_mps2: float, slip: list[float], mass_kg: float
    ) -> list[float]: ...


class ConstantFriction:
    """A stand-in classifier that always answers ``mu`` (tests, training-data extraction,
    baselines)."""

    def __init__(self, mu: float = 1.0, features: FrictionFeatures = DEFAULT_FEATURES) -> None:
        self.mu = float(mu)
        self.features = features
        self.window_s: float | None = None
        self.v0_mode: str | None = None
        self.decel_source: str | None = None
        self.metadata: dict[str, str] = {}

    def predict_features(
        self, v0_mps: float, decel_mps2: float, slip: list[float], mass_kg: float
    ) -> list[float]:
        return [self.mu, self.mu, self.mu, self.mu]


class FrictionANN:
    """Runs the friction ONNX model (contract in the module doc), all wheels in one call: in the
    compiled core where the graph allows (``runtime`` says which ran), else with onnxruntime."""

    def __init__(self, path: str | Path = DEFAULT_MODEL_PATH, runtime: str = "auto") -> None:
        # imported here so that importing the estimation package stays light
        import onnxruntime as ort

        if runtime not in RUNTIMES:
            raise ValueError(f"FrictionANN: runtime must be one of {RUNTIMES}, got {runtime!r}")

        self.path = Path(path)
        if not self.path.is_file():
            raise FrictionModelNotFound(
                f"friction model not found: {self.path}; train and export one with `brakesense "
                "train` (or pass model_path=... to a model that follows the contract in "
                "brakesense.estimation.friction)"
            )
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(
                str(self.path), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own exception types
            raise FrictionModelError(
                f"{self.path}: onnxruntime cannot load it ({exc}); re-export the model "
                f"with `brakesense train`"
            ) from exc
        self._check_io()
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        self.metadata = meta
        self.features, self.window_s, self.v0_mode = self._parse_metadata(meta)
        # Models exported before the option existed were trained on Vx differences.
        self.decel_source = meta.get(META_DECEL, "vx")
        if self.decel_source not in DECEL_SOURCES:
            raise FrictionModelError(
                f"{self.path}: '{META_DECEL}' must be one of {DECEL_SOURCES}, "
                f"got {self.decel_source!r}"
            )
        self.trigger_ratio = self._optional_number(meta, META_TRIGGER)
        self.v_emit_mps = self._optional_number(meta, META_V_EMIT)
        self.x = np.zeros((4, 4), dtype=np.float32)  # preallocated input, filled in place
        self._x_flat = self.x.reshape(-1)
        # warm-up (first run allocates) and shape check
        first = self.session.run(["mu"], {"x": self.x})[0]
        if first.size != 4:
            raise FrictionModelError(
                f"{self.path}: output 'mu' has {first.size} values, expected 4 (one per wheel)"
            )
        # Bind the preallocated input and output buffers once: a run then neither converts nor
        # allocates.
        self.mu_out = np.zeros(first.shape, dtype=np.float32)
        self._mu_flat = self.mu_out.reshape(-1)
        self._binding = self.session.io_binding()
        self._binding.bind_cpu_input("x", self.x)
        self._binding.bind_output(
            "mu", "cpu", 0, np.float32, list(first.shape), self.mu_out.ctypes.data
        )
        self._run_bound = self.session.run_with_iobinding
        # "native" once the compiled core's evaluation of the same weights is used (runtime "auto"
        # and the graph is the contract's stacked MLP, checked against onnxruntime here)
        self.runtime = "onnxruntime"
        self.net: FrictionNet | None = None
        if runtime == "auto" and not nets_compiled() and not os.environ.get(PURE_ENV):
            # a core that could not be compiled (or was edited since): interpreted, the networks
            # cost ~400 us a window, onnxruntime ~15-30 us. The Python reference run
            # (BRAKESENSE_PURE_PYTHON) keeps the compiled core's arithmetic, the spec it checks.
            log.info("%s: friction networks on onnxruntime (the core is not compiled)", self.path)
        elif runtime != "onnxruntime":
            try:
                self.net, why = self._native_net()
            except Exception as exc:  # any file onnxruntime loads must start the daemon
                self.net, why = None, f"not evaluable natively ({type(exc).__name__}: {exc})"
            if self.net is not None:
                self.runtime = "native"
            else:
                log.info("%s: friction networks on onnxruntime (%s)", self.path.name, why)

    def _native_net(self) -> tuple[FrictionNet | None, str]:
        """The same weights in the compiled core, if the graph is the stacked MLP and both give the
        same outputs (within PARITY_ABS) on a spread of inputs."""
        layers, why = read_stacked_mlp(self.path)
        if layers is None:
            return None, f"graph not the stacked MLP: {why}"
        kinds = {"Tanh": TANH, "Sigmoid": SIGMOID, "Relu": RELU}
        net = FrictionNet(
            [np.transpose(L.weight, (0, 2, 1)).astype(float).ravel().tolist() for L in layers],
            [L.bias.astype(float).ravel().tolist() for L in layers],
            [4] + [int(L.weight.shape[2]) for L in layers],
            [kinds[L.activation] for L in layers],
        )
        rng = np.random.default_rng(0)
        for k in range(PARITY_INPUTS):
            x = (rng.normal(0.0, 1.0, (4, 4)) * (k % 4)).astype(np.float32)  # also all zeros
            want = self.session.run(["mu"], {"x": x})[0].reshape(-1).tolist()
            got = net.run(x.reshape(-1).tolist())
            for g, w in zip(got, want):
                d = abs(g - w)
                if not d <= PARITY_ABS:  # (a NaN on either side too)
                    return None, f"it differs from onnxruntime by {d:.2g} (> {PARITY_ABS:g})"
        return net, ""

    def _check_io(self) -> None:
        inputs = self.session.get_inputs()
        outputs = self.session.get_outputs()
        if len(inputs) != 1 or inputs[0].name != "x":
            raise FrictionModelError(
                f"{self.path}: expected one input named 'x', got "
                f"{[i.name for i in inputs]}; see the ONNX contract in "
                "brakesense.estimation.friction"
            )
        if inputs[0].type != "tensor(float)":
            raise FrictionModelError(
                f"{self.path}: input 'x' must be float32, got {inputs[0].type}"
            )
        shape = inputs[0].shape
        if len(shape) != 2 or any(isinstance(d, int) and d != 4 for d in shape):
            raise FrictionModelError(f"{self.path}: input 'x' must have shape [4, 4], got {shape}")
        names = [o.name for o in outputs]
        if "mu" not in names:
            raise FrictionModelError(
                f"{self.path}: no output named 'mu' (outputs: {names}); see the ONNX contract"
            )
        out = outputs[names.index("mu")]
        if out.type != "tensor(float)":
            raise FrictionModelError(f"{self.path}: output 'mu' must be float32, got {out.type}")

    def _optional_number(self, meta: dict[str, str], key: str) -> float | None:
        if key not in meta:
            return None
        try:
            v = float(meta[key])
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and v >= 0):
            raise FrictionModelError(
                f"{self.path}: '{key}' must be a non-negative number, got {meta[key]!r}"
            )
        return v

    def _parse_metadata(self, meta: dict[str, str]) -> tuple[FrictionFeatures, float, str]:
        if META_NORMALISATION not in meta or META_WINDOW not in meta:
            missing = [k for k in (META_NORMALISATION, META_WINDOW) if k not in meta]
            raise FrictionModelError(
                f"{self.path}: metadata_props lack {', '.join(missing)}; export with e.g. "
                f"{META_NORMALISATION}={DEFAULT_FEATURES.to_json()} and {META_WINDOW}=0.02 (see "
                "the ONNX contract)"
            )
        features = FrictionFeatures.from_json(meta[META_NORMALISATION])
        try:
            window_s = float(meta[META_WINDOW])
        except ValueError:
            window_s = math.nan
        if not (math.isfinite(window_s) and window_s > 0):
            raise FrictionModelError(
                f"{self.path}: '{META_WINDOW}' must be a positive number of seconds, "
                f"got {meta[META_WINDOW]!r}"
            )
        v0_mode = meta.get(META_V0_MODE, "brake_onset")
        if v0_mode not in V0_MODES:
            raise FrictionModelError(
                f"{self.path}: '{META_V0_MODE}' must be one of {V0_MODES}, got {v0_mode!r}"
            )
        return features, window_s, v0_mode

    def run(self, x: np.ndarray | None = None) -> list[float]:
        """mu per wheel from normalised inputs ``x [4, 4]`` (default: the preallocated
        ``self.x``)."""
        if x is not None:
            self.x[...] = x
        if self.net is not None:  # the float32 inputs, as onnxruntime would read them
            return self.net.run(self._x_flat.tolist())
        self._run_bound(self._binding)
        return self._mu_flat.tolist()

    def predict_features(
        self, v0_mps: float, decel_mps2: float, slip: list[float], mass_kg: float
    ) -> list[float]:
        """mu per wheel from raw window features (normalised here with ``self.features``)."""
        f = self.features
        v = v0_mps / (KPH * f.v0_kph)
        d = decel_mps2 / f.decel_mps2
        m = mass_kg / f.mass_kg
        s = f.slip
        self._x_flat[:] = (
            v,
            d,
            slip[0] / s,
            m,
            v,
            d,
            slip[1] / s,
            m,
            v,
            d,
            slip[2] / s,
            m,
            v,
            d,
            slip[3] / s,
            m,
        )
        return self.run()
