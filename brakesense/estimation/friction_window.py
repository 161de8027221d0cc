"""Brake-window averaging of the friction networks' inputs (paper Sec. 5, eq. 15-16, Algorithm 2
first part); a module of its own so it compiles with the estimation core (it runs every tick, the
networks once per window).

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

from brakesense.estimation.native import min4
from brakesense.units import KPH

DECEL_SOURCES: Final = ("ax", "vx")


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
    # True: literal Alg. 2 line 18 (V0 re-latched after every window)
    relatch_v0_each_window: bool = False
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
        slip: list[float],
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
                        locked = min4(s[0], s[1], s[2], s[3]) * inv_n < cfg.locked_slip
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
