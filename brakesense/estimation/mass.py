"""Vehicle mass from static suspension deflections (paper Sec. 4, eqs. 11-14, Algorithm 1).

    dm_i  = k_i e_i (s_i - s0_i) / g                    (eq. 14, Algorithm 1 line 2)      [kg]
    m_raw = sum_i dm_i + m_u + m_s0                     (eqs. 11-13, line 3)              [kg]
    m_k   = alpha m_{k-1} + (1 - alpha) m_raw           (line 4, first-order low-pass)    [kg]

``k_i`` spring rate [N/m], ``e_i`` vertical projection of the strut force [-], ``s_i`` measured
spring deflection [m], ``s0_i`` the empty vehicle's static deflection (factory calibration), ``m_u``
total unsprung mass, ``m_s0`` empty sprung mass (``VehicleParams.m_sprung_empty_kg``), so ``s = s0``
gives the empty mass.

The filter is specified by its time constant ``tau`` rather than by alpha, so other sample rates
behave the same: ``alpha = exp(-dt / tau)``. With the default ``tau = 0.04 s`` a step settles to 1 %
in ``tau * ln(100) = 0.18 s`` (the paper reports convergence in under 0.3 s).

Per corner, the same filter runs on the corner masses ``m_i = m_empty,i + dm_i`` (``m_empty,i`` the
empty car's static corner load over g, eqs. 7-10 at rest): :attr:`MassEstimator.corner_share` ``m_i
/ sum m_i`` is where the payload put the load, which eqs. 7-10 with the empty car's ``l_f``/``l_r``
cannot know. Not in the paper (it uses the nominal geometry); the estimator uses it for the static
term of the loads. The load that the measured ``a_x``/``a_y`` move between the corners (eqs. 7-10's
transfer terms: a road grade reads as ``a_x``, a car still pitching after a stop too) is taken out
first, so that it does not pass for payload; each share is kept within [0, 1].

The estimator updates only while ``V_x < 10 km/h`` and ``|SWA| <= 20 deg`` (Algorithm 1 line 1; the
paper writes ``SWA <= 20 deg``, meaning its magnitude) and all four deflections are finite, and,
beyond the paper, while the car is quasi-static (``|a_x|``, ``|a_y|`` below ``accel_max_mps2``) with
its body at rest on the springs (``still_*``: no heave or pitch left from a stop); otherwise it
holds its value. It starts at the configured nominal mass (default: the empty mass). ``valid`` turns
true once the filter has been fed ``settle_taus * tau`` seconds of measurements since the last reset
(the value then reflects the deflections, not the nominal guess); it stays true while the value is
held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from brakesense.estimation.filters import exp_decay
from brakesense.estimation.kinematics import load_coefficients
from brakesense.units import KPH, G
from brakesense.vehicle import VehicleParams


@dataclass(frozen=True)
class MassConfig:
    """Algorithm 1 settings."""

    tau_s: float = 0.04  # low-pass time constant [s]
    v_max_mps: float = 10.0 * KPH  # active below this speed (strict, Algorithm 1 line 1) [m/s]
    swa_max_rad: float = math.radians(20.0)  # active while |SWA| <= this [rad]
    # Algorithm 1 reads *static* deflections; below 10 km/h a car pulling away at 0.5 g still
    # pitches and heaves (measured in the simulator: +-0.6 % of mass, frozen at 10 km/h). So also
    # require a quasi-static car: |ax| and |ay| below this [m/s^2]. Not in the paper's Algorithm 1;
    # inf restores it exactly.
    accel_max_mps2: float = 1.0
    # measured time (in tau) before the estimate counts as valid (5 tau: 99.3 %)
    settle_taus: float = 5.0
    # ... and a body at rest on its springs: after a stop the sprung mass heaves and pitches for a
    # second or more (the CommonRoad plant: +-4 % of mass in the deflections' sum at ~1.3 Hz) with
    # |ax| below accel_max. The raw mass must stay within still_dev_frac of the nominal mass of its
    # own running mean (over still_tau_s; the largest departure is held and decays over twice that,
    # longer than half a body cycle), and the car must have been quasi-static for still_after_s
    # since it last moved (the instant a braking ends the body still leans on its front springs,
    # steadily; 0.1 s later it swings, which the departures see). Parked since the reset: at once,
    # and the departures are the sensors' noise (~0.1 %). Not in the paper's Algorithm 1:
    # still_dev_frac = inf and still_after_s = 0 restore it.
    still_dev_frac: float = 0.01
    still_tau_s: float = 0.25
    still_after_s: float = 0.1
    nominal_kg: float | None = None  # initial / fallback value; None: VehicleParams.m_empty_kg

    def __post_init__(self) -> None:
        if not self.tau_s > 0:
            raise ValueError(f"MassConfig.tau_s must be > 0, got {self.tau_s}")
        if not self.still_tau_s > 0:
            raise ValueError(f"MassConfig.still_tau_s must be > 0, got {self.still_tau_s}")
        if not (self.still_dev_frac >= 0 and self.still_after_s >= 0):
            raise ValueError(
                f"MassConfig.still_dev_frac and still_after_s must be >= 0, got "
                f"{self.still_dev_frac}, {self.still_after_s}"
            )


@dataclass
class MassState:
    """What the mass estimator carries from tick to tick."""

    value_kg: float
    valid: bool = False
    active: bool = False
    measured_s: float = 0.0  # time the filter has been fed measurements since reset [s]


class MassEstimator:
    """Algorithm 1 as a small stateful filter; :meth:`update` once per tick."""

    __slots__ = (
        "dt",
        "config",
        "nominal_kg",
        "alpha",
        "_c",
        "_s0",
        "_base",
        "state",
        "_settle_s",
        "_m0",
        "_mc",
        "_k",
        "corner_share",
        "_still_a",
        "_still_hold",
        "_still_dev_max",
        "_raw_mean",
        "_raw_dev",
        "_quiet_s",
    )

    def __init__(self, vehicle: VehicleParams, dt: float, config: MassConfig | None = None) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.dt = float(dt)
        self.config = config or MassConfig()
        self.nominal_kg = float(
            self.config.nominal_kg if self.config.nominal_kg is not None else vehicle.m_empty_kg
        )
        self.alpha = exp_decay(self.dt, self.config.tau_s)
        # k_i e_i / g per corner [kg/m]
        self._c = tuple(k * e / G for k, e in zip(vehicle.k_spring_N_per_m, vehicle.e_projection))
        self._s0 = tuple(float(v) for v in vehicle.s0_m)
        self._base = vehicle.m_unsprung_total_kg + vehicle.m_sprung_empty_kg  # m_u + m_s0
        self._settle_s = self.config.settle_taus * self.config.tau_s
        c = load_coefficients(vehicle)
        f, r = vehicle.m_empty_kg * c["static_f"] / G, vehicle.m_empty_kg * c["static_r"] / G
        self._m0 = (f, f, r, r)  # empty corner masses [kg] (eqs. 7-10 at rest)
        self._mc = list(self._m0)  # filtered corner masses [kg]
        # eqs. 7-10 transfer per unit mass and acceleration, over g: [kg per kg per m/s^2]
        self._k = (c["long"] / G, c["lat_f"] / G, c["lat_r"] / G)
        # static load share per corner [-]
        self.corner_share = [m / vehicle.m_empty_kg for m in self._m0]
        self.state = MassState(value_kg=self.nominal_kg)
        self._still_a = exp_decay(self.dt, self.config.still_tau_s)
        self._still_hold = exp_decay(self.dt, 2.0 * self.config.still_tau_s)
        self._still_dev_max = self.config.still_dev_frac * self.nominal_kg
        self._reset_still()

    def _reset_still(self) -> None:
        self._raw_mean = math.nan  # running mean of the raw mass
        self._raw_dev = 0.0  # its largest departure, held
        self._quiet_s = math.inf  # quasi-static since [s]; inf: has not moved since the reset

    # --- read-outs ----------------------------------------------------------------------------
    @property
    def value(self) -> float:
        """Current (filtered) mass estimate [kg]."""
        return self.state.value_kg

    @property
    def valid(self) -> bool:
        return self.state.valid

    @property
    def active(self) -> bool:
        """Whether the last :meth:`update` fed the filter."""
        return self.state.active

    def raw_mass(self, deflection: list[float]) -> float:
        """Unfiltered m_raw [kg] from four deflections [m] (Algorithm 1 lines 2-3); NaN if any is
        NaN."""
        c, s0 = self._c, self._s0
        return (
            self._base
            + c[0] * (deflection[0] - s0[0])
            + c[1] * (deflection[1] - s0[1])
            + c[2] * (deflection[2] - s0[2])
            + c[3] * (deflection[3] - s0[3])
        )

    def reset(self) -> None:
        self.state = MassState(value_kg=self.nominal_kg)
        self._reset_still()
        self._mc[:] = self._m0
        tot = sum(self._m0)
        self.corner_share[:] = [m / tot for m in self._m0]

    def _update_corners(self, deflection: list[float], mass: float, ax: float, ay: float) -> None:
        a = self.alpha
        b = 1.0 - a
        c, s0, m0, mc = self._c, self._s0, self._m0, self._mc
        kx, kyf, kyr = self._k
        ax = ax if ax == ax else 0.0
        ay = ay if ay == ay else 0.0
        lon = mass * ax * kx
        t = (
            -lon - mass * ay * kyf,
            -lon + mass * ay * kyf,
            lon - mass * ay * kyr,
            lon + mass * ay * kyr,
        )
        for i in range(4):
            mc[i] = a * mc[i] + b * (m0[i] + c[i] * (deflection[i] - s0[i]) - t[i])
        tot = mc[0] + mc[1] + mc[2] + mc[3]
        if tot > 0.0:
            sh = self.corner_share
            for i in range(4):
                v = mc[i] / tot
                sh[i] = 0.0 if not v > 0.0 else (1.0 if v > 1.0 else v)

    def _at_rest(self, m: float, moving: bool) -> bool:
        """The body-at-rest check (``MassConfig.still_*``) fed this tick's raw mass ``m`` (NaN or
        infinite: left as it is) and whether the car is moving (speed or acceleration above the
        gates; unknown counts as not moving)."""
        self._quiet_s = 0.0 if moving else self._quiet_s + self.dt
        if m == m and not math.isinf(m):
            mean = self._raw_mean
            if mean != mean:  # the first deflections: nothing to compare with yet
                self._raw_mean = m
            else:
                d = m - mean
                self._raw_mean = mean + (1.0 - self._still_a) * d
                d = -d if d < 0.0 else d
                dev = self._raw_dev * self._still_hold
                self._raw_dev = dev if dev > d else d
        return (
            self._raw_dev <= self._still_dev_max
            and self._quiet_s >= self.config.still_after_s - 1e-12
        )

    def update(
        self,
        vx: float,
        swa: float,
        deflection: list[float],
        ax: float = 0.0,
        ay: float = 0.0,
    ) -> float:
        """One tick: ``vx`` [m/s], ``swa`` steering-wheel angle [rad], ``deflection`` s_i [m] (4
        values, NaN for a missing sensor), ``ax``/``ay`` [m/s^2]. Returns the current estimate
        [kg]."""
        st = self.state
        cfg = self.config
        a_max = cfg.accel_max_mps2
        m = self.raw_mass(deflection)
        at_rest = self._at_rest(m, vx >= cfg.v_max_mps or abs(ax) > a_max or abs(ay) > a_max)
        # NaN accelerations do not block it
        if (
            vx < cfg.v_max_mps
            and abs(swa) <= cfg.swa_max_rad  # False for NaN vx/swa
            and not abs(ax) > a_max
            and not abs(ay) > a_max
            and at_rest
        ):
            if m == m:  # finite check that is cheap and NaN-safe (inf deflections give inf/NaN too)
                if math.isinf(m):
                    st.active = False
                    return st.value_kg
                st.value_kg = self.alpha * st.value_kg + (1.0 - self.alpha) * m
                self._update_corners(deflection, m, ax, ay)
                st.measured_s += self.dt
                if not st.valid and st.measured_s >= self._settle_s - 1e-12:
                    st.valid = True
                st.active = True
                return st.value_kg
        st.active = False
        return st.value_kg
