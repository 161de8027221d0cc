"""Force balance: the four brake forces must add up to what the accelerometer says the tires do.

Not in the paper. Newton on the whole car, longitudinally, with the steering small (|SWA| <= 20 deg, i.e.
road-wheel angles ~1 deg, the estimator's own activation condition)::

    sum_i F_x,i = m a_x,meas + F_aero,        F_aero = 0.5 rho C_d A V_x^2            (N)

An accelerometer measures specific force (not d V_x / dt), so road grade does not enter: ``m a_x,meas`` is
the sum of the non-gravitational forces, i.e. tire forces minus air drag. ``m`` is Algorithm 1's mass.

The similarity method (eq. 26) gets the *split* between the wheels from each wheel's slip and load, but its
*level* is only as good as the friction it is fed: a mu that lags a road change by a window or two, the
bound used before the first window, a CG that a payload moved. The balance keeps the split and fixes the
level: while braking, the four forces are scaled by one common factor::

    F_x,i <- F_x,i * (m a_x + F_aero) / sum_j F_x,j

On a uniform road this removes most of what is left between the estimate and the truth (compare
``brakesense evaluate`` with the default configuration and with ``ForceBalanceConfig(enabled=False)``). It
cannot fix a wrong left/right split (split-mu roads): only the per-wheel friction can. The factor is limited to ``[ratio_min, ratio_max]`` and the scaling is skipped
(factor 1) when the estimated total is too small to divide by, or the car is not decelerating.

The accelerometer is low-passed (``tau_s``) because its noise, times the mass, lands on the forces. It is
body-mounted: nose down in braking it reads ``g sin(pitch)`` of extra deceleration (~0.3 m/s^2 at 8 m/s^2);
with ``EstimatorConfig.load_dynamics`` the estimator adds back the pitch of its load-transfer model
(:mod:`.load_transfer`) before the balance. The
ratio limits and the minimum total guard against what is left (road bumps, a wrong mass), not a calibration.
"""

from __future__ import annotations

from dataclasses import dataclass

from brakesense.vehicle import VehicleParams


@dataclass(frozen=True)
class ForceBalanceConfig:
    """Force-balance settings (module doc); ``enabled=False`` gives the paper's Algorithm 3 forces unscaled."""

    enabled: bool = True
    tau_s: float = 0.003  # low-pass time constant of a_x for the balance [s]
    min_total_N: float = 300.0  # no scaling while |sum of estimated forces| or |m a_x + F_aero| is below this
    ratio_min: float = 0.5
    ratio_max: float = 2.0

    def __post_init__(self) -> None:
        if not (self.tau_s >= 0 and self.min_total_N > 0 and 0 < self.ratio_min <= 1.0 <= self.ratio_max):
            raise ValueError(
                f"ForceBalanceConfig: need tau_s >= 0, min_total_N > 0 and 0 < ratio_min <= 1 <= ratio_max, got "
                f"tau_s={self.tau_s}, min_total_N={self.min_total_N}, ratio_min={self.ratio_min}, "
                f"ratio_max={self.ratio_max}")


class ForceBalance:
    """Per-tick force balance on Python floats: :meth:`update` every tick, :meth:`scale` while braking."""

    __slots__ = ("config", "alpha", "half_rho_cda", "ax_f", "ratio")

    def __init__(self, vehicle: VehicleParams, dt: float, config: ForceBalanceConfig | None = None) -> None:
        self.config = cfg = config or ForceBalanceConfig()
        self.alpha = 1.0 if cfg.tau_s <= 0 else min(1.0, dt / cfg.tau_s)
        self.half_rho_cda = 0.5 * vehicle.air_density_kg_m3 * vehicle.cd_a_m2
        self.ax_f = float("nan")
        self.ratio = 1.0  # factor applied on the last tick (1.0: not scaled)

    def reset(self) -> None:
        self.ax_f = float("nan")
        self.ratio = 1.0

    def update(self, ax: float) -> None:
        """Feed one accelerometer sample [m/s^2] (finite)."""
        f = self.ax_f
        self.ax_f = ax if f != f else f + self.alpha * (ax - f)

    def total(self, mass: float, vx: float) -> float:
        """Sum of the tire forces the accelerometer implies [N] (negative when braking)."""
        return mass * self.ax_f + self.half_rho_cda * vx * vx

    def scale(self, fx: list[float], mass: float, vx: float) -> float:
        """Scale the four forces ``fx`` [N] in place so that they sum to :meth:`total`; returns the factor."""
        cfg = self.config
        want = self.total(mass, vx)
        have = fx[0] + fx[1] + fx[2] + fx[3]
        m = cfg.min_total_N
        if not (want < -m and have < -m):  # False for NaN too
            self.ratio = 1.0
            return 1.0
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
