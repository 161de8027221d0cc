"""Force balance: the four brake forces must add up to what the accelerometer says the tires do.

Not in the paper. Newton on the whole car, longitudinally, with the steering small (|SWA| <= 20 deg,
i.e. road-wheel angles ~1 deg, the estimator's own activation condition)::

    sum_i F_x,i = m a_x,meas + F_aero,        F_aero = 0.5 rho C_d A V_x^2            (N)

An accelerometer measures specific force (not d V_x / dt), so road grade does not enter: ``m
a_x,meas`` is the sum of the non-gravitational forces, i.e. tire forces minus air drag. ``m`` is
Algorithm 1's mass.

The similarity method (eq. 26) gets each wheel's force from its slip, load and friction; the balance
corrects the four so that their sum is right, and shares the correction ``R = (m a_x + F_aero) - sum
F_x,i`` by how wrong each wheel's force is likely to be (``weighting = "sensitivity"``, the
default)::

    F_x,i <- F_x,i + R w_i / sum_j w_j,
    w_i = (s_mu dF_i/d(ln mu))^2 + (s_fz F_x,i)^2 + (s_sigma(V_x) dF_i/d sigma)^2

i.e. the least-squares correction of four independent errors under one exact constraint. The three
terms are the estimate's error sources: the friction (``mu_rel_sigma``, relative), the load and map
(``fz_rel_sigma``, relative) and the slip (``slip_sigma`` at ``slip_sigma_v_ref_mps``, growing as
1/V_x because wheel-speed noise over V_x is slip noise). The sensitivities come from the brake-force
model (:mod:`.brake_force`). A wheel in the tire's linear range has ``dF/d(ln mu) ~ 0``: its force
follows from its slip whatever the friction, so a friction error elsewhere (the low side of a
split-mu road, a lagging estimate at a road change) is put where it comes from, on the wheels near
their peak. ``weighting = "proportional"`` scales the four by one factor instead (``F_x,i <- F_x,i
(m a_x + F_aero) / sum F_x,j``).

Either way each wheel's factor ``F_new / F_old`` is limited to ``[ratio_min, ratio_max]``, and
nothing is changed (factor 1) when the estimated total is too small to divide by, or the car is not
decelerating.

The accelerometer is low-passed (``tau_s``) because its noise, times the mass, lands on the forces.
It is body-mounted: nose down in braking it reads ``g sin(pitch)`` of extra deceleration (~0.3 m/s^2
at 8 m/s^2); with ``EstimatorConfig.load_dynamics`` the estimator adds back the pitch of its
load-transfer model (:mod:`.load_transfer`) before the balance. The ratio limits and the minimum
total guard against what is left (road bumps, a wrong mass), not a calibration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from brakesense.estimation.filters import ema_gain
from brakesense.vehicle import VehicleParams

WEIGHTINGS: Final = ("sensitivity", "proportional")
# the slip-noise term stops growing below this speed (the slip filter takes over there)
V_MIN_MPS: Final = 2.0


@dataclass(frozen=True)
class ForceBalanceConfig:
    """Force-balance settings (module doc); ``enabled=False`` gives the paper's Algorithm 3 forces
    unscaled."""

    enabled: bool = True
    tau_s: float = 0.003  # low-pass time constant of a_x for the balance [s]
    # no scaling while |sum of estimated forces| or |m a_x + F_aero| is below this
    min_total_N: float = 300.0
    ratio_min: float = 0.5
    ratio_max: float = 2.0
    weighting: str = "sensitivity"  # or "proportional" (module doc)
    # Error model of the sensitivity weighting. Friction: the shipped ANN's validation RMSE is
    # 0.045-0.07 over mu 0.1-1 (reports/training), i.e. ~10 % at mid mu. Load and map: a few per
    # cent. Slip: wheel-speed noise (~0.05 rad/s per sample) and the vehicle speed's after the slip
    # filter, ~0.08 % at 20 m/s (set with the fixed 3 ms low-pass; the Kalman filter that replaced
    # it leaves about the same: on Fig. 16's rear right wheel at 15-25 m/s the filtered slip's error
    # has a standard deviation of 0.05 % against 0.06 % before).
    mu_rel_sigma: float = 0.10
    fz_rel_sigma: float = 0.02
    slip_sigma: float = 0.0008
    slip_sigma_v_ref_mps: float = 20.0

    def __post_init__(self) -> None:
        if not (
            self.tau_s >= 0 and self.min_total_N > 0 and 0 < self.ratio_min <= 1.0 <= self.ratio_max
        ):
            raise ValueError(
                "ForceBalanceConfig: need tau_s >= 0, min_total_N > 0 and 0 < ratio_min <= 1 <= "
                f"ratio_max, got tau_s={self.tau_s}, min_total_N={self.min_total_N}, "
                f"ratio_min={self.ratio_min}, ratio_max={self.ratio_max}"
            )
        if self.weighting not in WEIGHTINGS:
            raise ValueError(
                f"ForceBalanceConfig: weighting must be one of {WEIGHTINGS}, got {self.weighting!r}"
            )
        sig = (self.mu_rel_sigma, self.fz_rel_sigma, self.slip_sigma)
        weighted = self.weighting == "sensitivity"  # the error model is only read by that weighting
        if not (
            all(x >= 0 for x in sig)
            and (any(x > 0 for x in sig) or not weighted)
            and self.slip_sigma_v_ref_mps > 0
        ):
            raise ValueError(
                "ForceBalanceConfig: need mu_rel_sigma, fz_rel_sigma, slip_sigma >= 0 (not all 0 "
                f"with the sensitivity weighting) and slip_sigma_v_ref_mps > 0, got {sig} and "
                f"{self.slip_sigma_v_ref_mps}"
            )


class ForceBalance:
    """Per-tick force balance on Python floats: :meth:`update` every tick, :meth:`scale` while
    braking."""

    __slots__ = (
        "config",
        "alpha",
        "half_rho_cda",
        "ax_f",
        "ratio",
        "_weighted",
        "_smu2",
        "_sfz2",
        "_ss_v",
    )

    def __init__(
        self, vehicle: VehicleParams, dt: float, config: ForceBalanceConfig | None = None
    ) -> None:
        self.config = cfg = config or ForceBalanceConfig()
        self.alpha = ema_gain(dt, cfg.tau_s)
        self.half_rho_cda = 0.5 * vehicle.air_density_kg_m3 * vehicle.cd_a_m2
        self.ax_f = float("nan")
        # total factor of the last tick: sum after / sum before (1.0: not balanced)
        self.ratio = 1.0
        self._weighted = cfg.weighting == "sensitivity"
        self._smu2 = cfg.mu_rel_sigma**2
        self._sfz2 = cfg.fz_rel_sigma**2
        self._ss_v = cfg.slip_sigma * cfg.slip_sigma_v_ref_mps

    def reset(self) -> None:
        self.ax_f = float("nan")
        self.ratio = 1.0

    def update(self, ax: float) -> None:
        """Feed one accelerometer sample [m/s^2] (finite)."""
        f = self.ax_f
        self.ax_f = ax if f != f else f + self.alpha * (ax - f)

    def slip_var(self, vx: float) -> float:
        """Variance of a slip estimate at ``vx`` [m/s] (the error model, module doc)."""
        ss = self._ss_v / (vx if vx > V_MIN_MPS else V_MIN_MPS)
        return ss * ss

    @property
    def fz_var(self) -> float:
        """Relative variance of a load (and of the map), the error model's second term."""
        return self._sfz2

    def total(self, mass: float, vx: float) -> float:
        """Sum of the tire forces the accelerometer implies [N] (negative when braking)."""
        return mass * self.ax_f + self.half_rho_cda * vx * vx

    def scale(
        self,
        fx: list[float],
        mass: float,
        vx: float,
        dmu: list[float] | None = None,
        dslip: list[float] | None = None,
    ) -> float:
        """Correct the four forces ``fx`` [N] in place so that they sum to :meth:`total`; returns
        the total's factor (1.0: unchanged). ``dmu``, ``dslip``: |dF/d(ln mu)|, |dF/d sigma| per
        wheel [N] for the sensitivity weighting; without them (or with ``weighting =
        "proportional"``) one common factor."""
        cfg = self.config
        want = self.total(mass, vx)
        have = fx[0] + fx[1] + fx[2] + fx[3]
        m = cfg.min_total_N
        if not (want < -m and have < -m):  # False for NaN too
            self.ratio = 1.0
            return 1.0
        if (
            self._weighted
            and dmu is not None
            and dslip is not None
            and self._share(fx, want - have, vx, dmu, dslip)
        ):
            r = (fx[0] + fx[1] + fx[2] + fx[3]) / have
            self.ratio = r
            return r
        r = want / have
        if r < cfg.ratio_min:
            r = cfg.ratio_min
        elif r > cfg.ratio_max:
            r = cfg.ratio_max
        fx[0] *= r
        fx[1] *= r
        fx[2] *= r
        fx[3] *= r
        self.ratio = r
        return r

    def _share(
        self, fx: list[float], res: float, vx: float, dmu: list[float], dslip: list[float]
    ) -> bool:
        """Add ``res`` [N] to the forces by their error variances (module doc); False if no wheel
        has any."""
        ss = self._ss_v / (vx if vx > V_MIN_MPS else V_MIN_MPS)
        ss2 = ss * ss
        smu2 = self._smu2
        sfz2 = self._sfz2
        f0, f1, f2, f3 = fx
        m0, m1, m2, m3 = dmu
        s0, s1, s2, s3 = dslip
        w0 = smu2 * m0 * m0 + sfz2 * f0 * f0 + ss2 * s0 * s0
        w1 = smu2 * m1 * m1 + sfz2 * f1 * f1 + ss2 * s1 * s1
        w2 = smu2 * m2 * m2 + sfz2 * f2 * f2 + ss2 * s2 * s2
        w3 = smu2 * m3 * m3 + sfz2 * f3 * f3 + ss2 * s3 * s3
        wsum = w0 + w1 + w2 + w3
        if not wsum > 0.0:  # also NaN
            return False
        k = res / wsum
        cfg = self.config
        lo, hi = cfg.ratio_min, cfg.ratio_max
        g0 = f0 + k * w0
        g1 = f1 + k * w1
        g2 = f2 + k * w2
        g3 = f3 + k * w3
        # each wheel's factor g / f must stay in [lo, hi]; f <= 0 (a braked wheel), so f * hi is the
        # most negative force allowed. The common case (no wheel at a limit) stays unrolled: it runs
        # every braking tick.
        if (
            f0 * hi <= g0 <= f0 * lo
            and f1 * hi <= g1 <= f1 * lo
            and f2 * hi <= g2 <= f2 * lo
            and f3 * hi <= g3 <= f3 * lo
        ):
            fx[0] = g0
            fx[1] = g1
            fx[2] = g2
            fx[3] = g3
        else:
            _share_limited(fx, res, [w0, w1, w2, w3], lo, hi)
        return True


def _share_limited(fx: list[float], res: float, w: list[float], lo: float, hi: float) -> None:
    """Share ``res`` by the weights ``w`` with each factor in ``[lo, hi]``: a wheel that reaches its
    limit stays there and what it cannot take goes to the others by their weights (at most four
    rounds, one per wheel)."""
    f = list(fx)
    free = [True, True, True, True]
    left = res
    for _ in range(4):
        wsum = sum(w[i] for i in range(4) if free[i])
        if not wsum > 0.0:
            break
        k = left / wsum
        limited = False
        for i in range(4):
            if free[i]:
                g = f[i] + k * w[i]
                if g < f[i] * hi or g > f[i] * lo:
                    fx[i] = f[i] * hi if g < f[i] * hi else f[i] * lo
                    free[i] = False
                    left -= fx[i] - f[i]
                    limited = True
        if not limited:
            for i in range(4):
                if free[i]:
                    fx[i] = f[i] + k * w[i]
            return
    for i in range(4):  # no weight left (or every wheel at a limit): the rest keep their forces
        if free[i]:
            fx[i] = f[i]
