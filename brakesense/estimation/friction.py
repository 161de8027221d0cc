"""Per-wheel road friction: brake-window averaging and the ANN classifier (paper Sec. 5, eqs. 15-22,
Alg. 2).

Data averaging (:class:`BrakeWindowAverager`, Algorithm 2 first part)
---------------------------------------------------------------------
At brake onset the vehicle speed is latched, ``V0 = V_x`` (flag = 1). Once ``V_x < r V0`` (the
trigger: it skips the pressure build-up; ``r = trigger_ratio``: paper 0.97, default 0.99, see
:class:`FrictionWindowConfig`), samples with ``1 km/h < V_x < r V0`` are accumulated in windows of
``N = round(window_s / dt)`` samples (paper: 20 samples at 1 kHz; here specified in time, 0.020 s,
so another sample rate gives the same window in seconds). Per window:

    dVx_mean     = (1/N) sum_t (V_x,t - V_x,t-1) / dt  (eq. 15, Alg. 2 l. 8-10) [m/s^2, < 0 braking]
    sigma_mean_i = (1/N) sum_t sigma_i,t               (Alg. 2 l. 11-13)      [-, < 0 braking]

When the window is complete and ``V_x > v_emit_mps`` (paper 5 km/h, default 10 km/h) the window
outputs are latched (``out_V0``, ``out_dVx``, ``out_sigma_i``, lines 14-17) and a *window-ready*
flag is raised; the counters restart (lines 19-21).
Outputs are held otherwise (eq. 15-16 second branch).

Choices where the paper is ambiguous or inconsistent (the training-data generator uses this same
class, so training and live estimation agree whatever is chosen here):

* **Mean slip, not mean slip difference.** Eq. 16 as printed averages ``sigma_t - sigma_t-1``, which
  telescopes to ``(sigma_end - sigma_start)/N`` ~ 0 in steady braking and carries no friction
  information; Algorithm 2 lines 11-13 average the slip itself. The slip is what the ANN needs:
  implemented that way.
* **Slip source.** Algorithm 2 line 11 writes the slip with the CG speed ``V_x``; Algorithm 3 line 1
  (and eq. 2) with the wheel-axle speed ``V_wx,i``. The averager takes whatever slip it is given;
  the estimator (and :func:`brakesense.estimation.pipeline.extract_windows`) feeds eq. 2 with
  ``V_wx,i`` (eqs. 3-6), the same slip the brake-force step uses. In straight braking both are
  identical; in a curve the wheel-axle form removes the +/- yaw_rate * t/2 bias between left and
  right wheels.
* **V0 latch semantics.** Read literally, line 18 (``flag = 0`` at every window end) re-latches V0
  on the next sample, and the next window only starts once the speed has dropped another 3 %: at mu
  = 0.1 (about 1 m/s^2) that is one window per ~0.8 s at 100 km/h. That contradicts Sec. 5.1 ("V0 is
  the initial velocity at the braking moment"; "the road friction coefficient is updated every
  twenty intervals over the entire process") and Sec. 8.2, where the trigger delay is only discussed
  at brake onset. Default (``relatch_v0_each_window=False``): V0 is latched once per braking event;
  after the trigger, windows follow back to back every ``window_s``. The literal reading is
  available as ``relatch_v0_each_window=True``.
* **Ends of a braking event.** Algorithm 2 has no rule for brake release (its flag would stay set
  into the next braking). Here releasing the brake clears the latch, the trigger and the partial
  window; held outputs stay. While braking with ``|SWA| > 20 deg`` (or invalid input) the partial
  window is discarded and V0 kept. A window that completes at ``V_x <= v_emit_mps`` is discarded
  (the literal algorithm would keep counting past ``N`` forever).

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

The runner uses one onnxruntime session (CPU, intra_op_num_threads = inter_op_num_threads = 1,
sequential execution) and one run per window for all four wheels, on preallocated input/output
arrays bound once (onnxruntime IO binding).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from brakesense.errors import FrictionModelError, FrictionModelNotFound
from brakesense.units import KPH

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
DECEL_SOURCES = ("ax", "vx")
META_CONTRACT = "brakesense.contract"
META_WHEELS = "brakesense.wheels"
CONTRACT = "friction-ann/1"
V0_MODES = ("brake_onset", "per_window")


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


# --- averaging ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrictionWindowConfig:
    """Algorithm 2 data-averaging settings (see module doc for the semantics)."""

    window_s: float = 0.020  # averaging window [s] (paper: 20 samples at 1 kHz)
    # Windows start once V_x < trigger_ratio * V0. Paper: 0.97. At 110 km/h and 0.4 g that is ~0.23
    # s after the onset, during which the brake force of a split-mu road runs on a friction bound
    # (the mean of the two sides): 0.99 gives the first window after ~0.08 s. The shipped model is
    # trained on these windows.
    trigger_ratio: float = 0.99
    v_floor_mps: float = 1.0 * KPH  # samples count only above this speed (eq. 15)
    # A completed window is output only above this speed (Alg. 2 line 14; paper: 5 km/h). ABS hands
    # the wheels back to the driver at ~5 km/h (the simulator's: 5.4 km/h) and the locked wheels
    # that follow run on the last friction. Below ~10 km/h the wheel-speed noise (~0.015 m/s, 0.5 %
    # of slip at 10 km/h) is a third of a 1.5 % slip and more: a wheel that the rear axle's
    # select-low keeps below its peak, whose friction the network can only guess from that slip, is
    # read well above its friction there, and the locked wheel after the hand-over then runs too
    # strong. 10 km/h (model retrained on the windows above it) against 7 km/h: the unseen 0.8/0.2
    # road's RR 0.72 -> 0.85, the paper's scenarios' worst wheel 0.950 -> 0.953 (``brakesense
    # evaluate --no-can``).
    v_emit_mps: float = 10.0 * KPH
    relatch_v0_each_window: bool = (
        False  # True: literal Alg. 2 line 18 (V0 re-latched after every window)
    )
    # Where the window's mean deceleration comes from. "vx": Alg. 2 lines 8-10 / eq. 15, the mean of
    # (Vx_t - Vx_t-1)/dt, which telescopes to (Vx_end - Vx_start)/window: two samples of a speed
    # that an ESC sends every 10 ms with ~0.03 m/s noise give +-2 m/s^2 per 20 ms window, i.e. +-0.2
    # in mu. "ax" (default): the mean of the longitudinal accelerometer over the same window, the
    # same physical quantity (the vehicle's velocity derivative) measured directly, ~50x less noisy.
    # The model records which one it was trained with (metadata brakesense.decel_source) and the
    # estimator refuses a mismatch.
    decel_source: str = "ax"
    # A window in which a wheel is locked (mean slip below this) says nothing about the road's peak
    # friction: it gives no new mu for any wheel (happens below ABS's cut-off speed, and without
    # ABS).
    locked_slip: float = -0.5

    def __post_init__(self) -> None:
        if self.decel_source not in DECEL_SOURCES:
            raise ValueError(
                f"FrictionWindowConfig.decel_source must be one of {DECEL_SOURCES}, got "
                f"{self.decel_source!r}"
            )

    @classmethod
    def paper(cls, **overrides) -> FrictionWindowConfig:
        """Algorithm 2 as printed: trigger 0.97 V0, windows output above 5 km/h."""
        kw: dict[str, Any] = dict(trigger_ratio=0.97, v_emit_mps=5.0 * KPH)
        kw.update(overrides)
        return cls(**kw)

    @property
    def v0_mode(self) -> str:
        return "per_window" if self.relatch_v0_each_window else "brake_onset"

    def samples_per_window(self, dt: float) -> int:
        """N = round(window_s / dt), at least 1."""
        return max(1, int(round(self.window_s / dt)))


class BrakeWindowAverager:
    """Algorithm 2 data averaging for the four wheels at once (Python floats, nothing allocated per
    tick).

    Call :meth:`update` once per tick. After a tick on which it returns True, ``out_v0`` [m/s],
    ``out_decel`` [m/s^2] and ``out_slip`` (list of 4) hold the new window; ``windows`` counts them.
    ``latched`` is Algorithm 2's flag, ``v0`` the latched speed (NaN when not latched),
    ``triggered`` whether ``V_x < trigger_ratio * V0`` has been reached in this braking.
    """

    __slots__ = (
        "dt",
        "config",
        "n",
        "_inv_dt",
        "_use_ax",
        "latched",
        "v0",
        "triggered",
        "count",
        "sum_dv",
        "sum_slip",
        "pre_vx",
        "out_v0",
        "out_decel",
        "out_slip",
        "windows",
        "ready",
    )

    def __init__(self, dt: float, config: FrictionWindowConfig | None = None) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.dt = float(dt)
        self.config = config or FrictionWindowConfig()
        self.n = self.config.samples_per_window(self.dt)
        self._inv_dt = 1.0 / self.dt
        self._use_ax = self.config.decel_source == "ax"
        self.sum_slip = [0.0, 0.0, 0.0, 0.0]
        self.out_slip = [0.0, 0.0, 0.0, 0.0]
        self.reset()

    def reset(self) -> None:
        """Back to Algorithm 2's initialisation (outputs cleared too)."""
        self.latched = False
        self.v0 = math.nan
        self.triggered = False
        self.count = 0
        self.sum_dv = 0.0
        s = self.sum_slip
        s[0] = s[1] = s[2] = s[3] = 0.0
        o = self.out_slip
        o[0] = o[1] = o[2] = o[3] = 0.0
        self.pre_vx = math.nan
        self.out_v0 = 0.0
        self.out_decel = 0.0
        self.windows = 0
        self.ready = False

    def _drop_window(self) -> None:
        self.count = 0
        self.sum_dv = 0.0
        s = self.sum_slip
        s[0] = s[1] = s[2] = s[3] = 0.0

    def release(self) -> None:
        """Brake released: clear latch, trigger and partial window (outputs are held)."""
        self.latched = False
        self.v0 = math.nan
        self.triggered = False
        self._drop_window()

    def interrupt(self) -> None:
        """Invalid input this tick: drop the partial window and forget the previous speed."""
        self._drop_window()
        self.pre_vx = math.nan
        self.ready = False

    def update(
        self,
        vx: float,
        slip: list[float] | tuple[float, ...],
        braking: bool,
        steering_ok: bool,
        ax: float = math.nan,
    ) -> bool:
        """One tick. ``vx`` [m/s], ``slip`` per wheel [-], ``braking``: brake applied,
        ``steering_ok``: ``|SWA| <= 20 deg``, ``ax`` longitudinal acceleration [m/s^2] (used when
        ``decel_source == "ax"``). Returns True when a window completed on this tick (``ready``)."""
        self.ready = False
        if not braking:
            if self.latched or self.count:
                self.release()
        elif not steering_ok:
            if self.count:
                self._drop_window()
        else:
            cfg = self.config
            if not self.latched:  # Alg. 2 lines 1-4
                self.v0 = vx
                self.latched = True
            # lines 5-6 with eq. 15's speed band
            if cfg.v_floor_mps < vx < cfg.trigger_ratio * self.v0:
                self.triggered = True
                pre = self.pre_vx
                if pre == pre:  # previous speed known (not NaN)
                    self.count += 1
                    self.sum_dv += ax if self._use_ax else (vx - pre) * self._inv_dt  # lines 8-9
                    s = self.sum_slip
                    s[0] += slip[0]  # line 12
                    s[1] += slip[1]
                    s[2] += slip[2]
                    s[3] += slip[3]
                    if self.count >= self.n:  # line 14
                        inv_n = 1.0 / self.count
                        locked = min(s) * inv_n < cfg.locked_slip
                        if vx > cfg.v_emit_mps and not locked:
                            self.out_decel = self.sum_dv * inv_n  # line 10 / 16
                            o = self.out_slip
                            o[0] = s[0] * inv_n  # line 13 / 15
                            o[1] = s[1] * inv_n
                            o[2] = s[2] * inv_n
                            o[3] = s[3] * inv_n
                            self.out_v0 = self.v0  # line 17
                            self.windows += 1
                            self.ready = True
                            if cfg.relatch_v0_each_window:  # line 18, literal reading
                                self.latched = False
                                self.triggered = False
                        self._drop_window()  # lines 19-21
        self.pre_vx = vx  # line 25
        return self.ready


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
    """Runs the friction ONNX model (contract in the module doc) with onnxruntime, all wheels in one
    call."""

    def __init__(self, path: str | Path = DEFAULT_MODEL_PATH) -> None:
        # imported here so that importing the estimation package stays light
        import onnxruntime as ort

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
        first = self.session.run(["mu"], {"x": self.x})[
            0
        ]  # warm-up (first run allocates) and shape check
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
        self._run_bound(self._binding)
        return self._mu_flat.tolist()
