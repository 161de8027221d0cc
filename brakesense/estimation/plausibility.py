"""Per-wheel sensor plausibility: stuck or outlying wheel speeds, deflections outside the suspension
travel.

A sensor that delivers finite, in-range values can still be wrong: a wheel-speed sensor stuck at its
last value, a wheel speed far from the other three (wrong wiring, a damaged tone ring), a strut
sensor reading beyond the suspension's travel. The estimator (:class:`~.pipeline.Estimator`) runs
these checks every tick and declares *that wheel* implausible; its estimates become invalid, the
other wheels are unaffected:

* wheel speed implausible: no new friction for that wheel (the window's slip of that wheel is
  garbage), ``mu_valid`` and ``fx_valid`` False, ``fx_N`` and ``slip`` NaN,
  ``WheelFlag.WHEEL_SPEED_IMPLAUSIBLE``; the service also leaves the wheel out of its vehicle-speed
  fallback;
* deflection implausible: the mass is not updated from deflections while any corner is implausible
  (it holds its value; ``mass_active`` False), that wheel's ``mu_valid``/``fx_valid`` False (a
  corner outside its travel means the quasi-static load model of eqs. 7-10 does not describe it:
  bump stop, broken spring, or a faulty sensor on that corner's harness),
  ``WheelFlag.DEFLECTION_IMPLAUSIBLE``.

Checks (circumferential speeds ``v_i = r_eff * omega_i``; ``a_i = v_i - (V_wx,i - mean V_wx)``
removes the left/right and front/rear differences a curve explains, from eqs. 3-6; ``ref`` = median
of the four ``a_i``):

* far from the others, not braking: ``|a_i - ref| > speed_tol_mps + speed_tol_rel * |ref|``. While
  braking wheels legitimately slip far below the others (ABS, a locked wheel), so only a wheel
  *faster* than every other wheel and than the vehicle (``v_i - V_wx,i``) by that tolerance counts
  (a braked wheel cannot run ahead of the car).
* stuck: the value has not changed while the reference speed moved by more than ``stuck_dv_mps`` (a
  frozen value on a car that is accelerating or slowing down); a frozen value below
  ``lock_speed_mps`` while braking is a locked wheel, not a stuck sensor.
* deflection outside ``[deflection_min_m, s0_i + deflection_travel_m]`` (``s0_i``: the empty car's
  static deflection of that corner). NaN (missing, stale) is not implausible: the mass estimator
  holds by itself.
* raw mass from the four deflections outside ``[mass_min_factor, mass_max_factor] * m_empty``
  (widened to include the configured nominal mass): not fed to the mass filter, so the estimate
  stays in that range.

A wheel speed becomes implausible after ``speed_persist_s`` of failing checks and plausible again
after ``recover_s`` of passing the full (two-sided) check with the brake released; a deflection
after ``recover_s`` back in range. All of it is a few float comparisons per wheel and tick, no
allocation, no clock: deterministic like the rest of the estimator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from brakesense.estimation.native import sort4
from brakesense.vehicle import VehicleParams

NAN: Final = math.nan


@dataclass(frozen=True)
class PlausibilityConfig:
    """Sensor plausibility settings (see the module doc); SI units."""

    enabled: bool = True
    speed_tol_mps: float = 2.0
    speed_tol_rel: float = 0.15
    speed_persist_s: float = 0.2
    stuck_dv_mps: float = 1.5
    lock_speed_mps: float = 1.0
    recover_s: float = 0.5
    deflection_min_m: float = 0.0
    deflection_travel_m: float = 0.15
    mass_min_factor: float = 0.8
    mass_max_factor: float = 2.0
    mu_max: float = 1.5  # an ANN output outside [0, mu_max] is not accepted as an estimate

    def __post_init__(self) -> None:
        for name in (
            "speed_tol_mps",
            "speed_persist_s",
            "stuck_dv_mps",
            "recover_s",
            "deflection_travel_m",
            "mass_max_factor",
            "mu_max",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"PlausibilityConfig.{name} must be > 0, got {v!r}")
        if not 0 < self.mass_min_factor < self.mass_max_factor:
            raise ValueError("PlausibilityConfig: need 0 < mass_min_factor < mass_max_factor")


class WheelPlausibility:
    """The per-tick checks of the module doc; state per wheel, Python floats only."""

    __slots__ = (
        "cfg",
        "r_eff",
        "persist",
        "recover",
        "d_lo",
        "d_hi",
        "mass_lo",
        "mass_hi",
        "last",
        "ref_at",
        "bad_n",
        "good_n",
        "speed_bad",
        "defl_good_n",
        "defl_bad",
        "speed_mask",
        "defl_mask",
    )

    def __init__(
        self,
        vehicle: VehicleParams,
        dt: float,
        cfg: PlausibilityConfig | None = None,
        nominal_mass_kg: float | None = None,
    ) -> None:
        self.cfg = cfg = cfg or PlausibilityConfig()
        self.r_eff = vehicle.r_eff_m
        self.persist = max(1, int(round(cfg.speed_persist_s / dt)))
        self.recover = max(1, int(round(cfg.recover_s / dt)))
        s0 = [float(v) for v in vehicle.s0_m]
        self.d_lo = cfg.deflection_min_m
        self.d_hi = tuple(s + cfg.deflection_travel_m for s in s0)
        m = vehicle.m_empty_kg
        nominal = m if nominal_mass_kg is None else nominal_mass_kg
        self.mass_lo = min(cfg.mass_min_factor * m, nominal)
        self.mass_hi = max(cfg.mass_max_factor * m, nominal)
        self.last = [NAN] * 4
        self.ref_at = [0.0] * 4
        self.bad_n = [0] * 4
        self.good_n = [0] * 4
        self.speed_bad = [False] * 4
        self.defl_good_n = [0] * 4
        self.defl_bad = [False] * 4
        self.reset()

    def reset(self) -> None:
        for i in range(4):
            self.last[i] = NAN
            self.ref_at[i] = 0.0
            self.bad_n[i] = 0
            self.good_n[i] = 0
            self.speed_bad[i] = False
            self.defl_good_n[i] = 0
            self.defl_bad[i] = False
        self.speed_mask = 0
        self.defl_mask = 0

    def mass_ok(self, m: float) -> bool:
        """False for a raw mass outside the plausible range (NaN passes: the mass filter skips it
        itself)."""
        return not (m < self.mass_lo or m > self.mass_hi)

    def deflections(self, defl: list[float]) -> int:
        """Update the deflection check with this tick's four deflections [m]; returns the
        implausible mask."""
        lo = self.d_lo
        hi = self.d_hi
        bad = self.defl_bad
        good = self.defl_good_n
        mask = 0
        for i in range(4):
            s = defl[i]
            if s < lo or s > hi[i]:  # False for NaN
                bad[i] = True
                good[i] = 0
            elif bad[i] and s == s:
                good[i] += 1
                if good[i] >= self.recover:
                    bad[i] = False
                    good[i] = 0
            if bad[i]:
                mask |= 1 << i
        self.defl_mask = mask
        return mask

    def speeds(self, omega: list[float], v_wx: list[float], vx: float, braking: bool) -> int:
        """Update the wheel-speed checks (``omega`` [rad/s], ``v_wx`` eqs. 3-6 [m/s], finite);
        returns the implausible mask."""
        cfg = self.cfg
        r = self.r_eff
        vbar = 0.25 * (v_wx[0] + v_wx[1] + v_wx[2] + v_wx[3])
        a0 = r * omega[0] - (v_wx[0] - vbar)
        a1 = r * omega[1] - (v_wx[1] - vbar)
        a2 = r * omega[2] - (v_wx[2] - vbar)
        a3 = r * omega[3] - (v_wx[3] - vbar)
        a = (a0, a1, a2, a3)
        _, s1, second, hi = sort4(a0, a1, a2, a3)
        ref = 0.5 * (s1 + second)  # median of four
        tol = cfg.speed_tol_mps + cfg.speed_tol_rel * (ref if ref > 0.0 else -ref)
        last = self.last
        ref_at = self.ref_at
        bad_n = self.bad_n
        good_n = self.good_n
        sbad = self.speed_bad
        mask = 0
        for i in range(4):
            w = omega[i]
            ai = a[i]
            # stuck: frozen value while the reference speed moved
            if w != last[i]:
                last[i] = w
                ref_at[i] = ref
                stuck = False
            else:
                d = ref - ref_at[i]
                stuck = (d > cfg.stuck_dv_mps or d < -cfg.stuck_dv_mps) and not (
                    braking and r * w < cfg.lock_speed_mps
                )
            # far from the others
            if braking:
                others = second if ai == hi else hi  # the fastest of the other three
                far = ai - others > tol and r * w - v_wx[i] > tol
            else:
                dev = ai - ref
                far = dev > tol or dev < -tol
            if stuck or far:
                good_n[i] = 0
                bad_n[i] += 1
                if bad_n[i] >= self.persist:
                    sbad[i] = True
            else:
                bad_n[i] = 0
                if sbad[i] and not braking:
                    good_n[i] += 1
                    if good_n[i] >= self.recover:
                        sbad[i] = False
                        good_n[i] = 0
            if sbad[i]:
                mask |= 1 << i
        self.speed_mask = mask
        return mask
