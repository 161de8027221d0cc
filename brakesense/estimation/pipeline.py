"""The integrated estimator (paper Sec. 7, Fig. 1): mass -> per-wheel friction -> per-wheel brake
force.

One :meth:`Estimator.step` per sensor sample at a fixed rate (``EstimatorConfig.dt_s``, default 1
kHz). Pure and deterministic: no I/O, clock or logging on the tick path; the same input sequence
gives bit-identical outputs (double-precision arithmetic, compiled or not; the friction networks in
the same arithmetic, :mod:`.friction_net`, or a single-threaded onnxruntime session). The friction
network runs only on ticks where an averaging window completes (every 20 ms while estimating).

Per tick:

1. Brake applied = ``brake_on`` or ``brake_pressure_Pa > brake_pressure_threshold_Pa`` (NaN
   pressure: car with only a brake switch). Input valid = vx, ax, ay, yaw rate, SWA and the four
   wheel speeds finite.
2. Mass (Algorithm 1, :mod:`.mass`): updated while V_x < 10 km/h and |SWA| <= 20 deg with finite
   deflections, held otherwise.
3. Wheel-axle speeds, slip (eqs. 2-6) and loads with the estimated mass (eqs. 7-10),
   :mod:`.kinematics`, the load transfer passed through the sprung mass's pitch and roll
   (:mod:`.load_transfer`).
4. Friction (Algorithm 2, :mod:`.friction`): brake-window averaging; when a window completes with a
   non-zero mean deceleration, the ANN gives a new mu for each wheel. By default these are one
   measurement of a Kalman filter on each wheel's friction (the friction observer,
   :mod:`.friction_filter`, ``mu_observer_*``), whose others are the force balance (the four forces
   of step 5 must add up to what the accelerometer says) and the yaw moment of the brake forces from
   the car's yaw and counter-steer (:mod:`.yaw_moment`, ``mu_yaw_*``): Newton instead of one ABS's
   signature; and each rear wheel is measured by its side's front wheel a wheelbase of travel
   earlier (``mu_track_rel_sigma``: it runs in that track). With the observer off, the ANN's
   outputs are low-passed over the windows of the braking (``mu_filter_tau_s``).
5. Brake force (eq. 26, Algorithm 3, :mod:`.brake_force`) with the map FX0 (:mod:`.tire_map`) and
   the filtered slip (``slip_filter_q_per_s``) while the brake is applied; 0 when it is not. Then
   the force balance (:mod:`.force_balance`): the four forces corrected so that they add up to ``m
   a_x + F_aero``, each by how sensitive it is to the friction, load and slip errors.

Steps 3-5 go beyond the paper in these places, each a config field that
:meth:`EstimatorConfig.paper` turns off: the V_x filter, the load-transfer dynamics and measured
corner loads, the slip filter, the friction filter and observer, the force balance, and Algorithm
2's trigger (``0.99 V0`` instead of ``0.97 V0``) and last window speed (7 instead of 5 km/h;
:class:`.FrictionWindowConfig`). What that method keeps is in its docstring. ``brakesense evaluate
--paper`` scores the estimator without them, for comparison with the defaults.

Friction between windows, and before the first window of a braking: the estimate is held (with the
observer, corrected by the force balance and the yaw moment while braking) and reported with the age
of its last ANN output (``mu_age_s``); it counts as valid while that is younger than
``mu_valid_max_age_s``. The brake force uses it while valid, otherwise a bound from what the car is
doing: ``max(|ax|/g, |sigma_i|/p_peak)`` within ``[mu_min, mu_prior]`` (``mu_prior`` default 1.0 =
mu0; ``|sigma_i|`` low-passed over ``prior_slip_tau_s``, 20 ms, so that the first ABS cycle's
overshoot past the peak does not read as friction). With the
similarity method ``F = mu FX0(sigma/mu)`` is independent of mu while ``sigma/mu`` is in the linear
part of the curve, so a mu above the true one is exact at small slip and over-estimates once the
real tire saturates (mu0 itself doubled the force of an ice braking until the first window); a mu
below the true one caps the force at ``mu * Fz``. The car cannot decelerate harder than its mean
friction allows (|ax|/g) and an ABS-controlled wheel sits near its peak slip, which scales with mu
(|sigma|/p_peak): the larger of the two is a lower bound that keeps the linear range exact. Those
ticks carry ``WheelFlag.MU_PRIOR``. The second holds only for an ABS that keeps the wheel near its
peak; with the observer on, the force balance scales the bound of those wheels by one common factor
during the braking (a production ABS that lets the slip run to 15 % on ice would otherwise read mu ~
1 there).

Modes (:class:`Mode`, one per tick, first match wins):

* ``INVALID_INPUT``: a required signal is not finite. Slip, loads and forces are NaN, the partial
  friction window is dropped; mass and the held mu carry on.
* ``INACTIVE_STEERING``: |SWA| > 20 deg. No friction sampling; if braking the force is still
  computed (best effort) but ``fx_valid`` is False.
* ``BRAKE_LOW_SPEED``: braking at V_x <= ``v_emit_mps`` (10 km/h; no new friction windows; slip
  guard below 0.5 m/s).
* ``BRAKE_ESTIMATING``: braking, V_x < trigger_ratio V0 reached (0.99; paper 0.97): windows
  accumulate, mu updates every window.
* ``BRAKE_WAIT_TRIGGER``: braking, V0 latched, V_x still >= trigger_ratio V0 (force uses held/prior
  mu).
* ``STANDSTILL_MASS``: not braking, the mass estimator is updating.
* ``DRIVING``: none of the above.

``INVALID_INPUT`` also when ``SensorSample.brake_valid`` is False (the service's brake inputs are
all stale: whether the driver brakes is unknown, so no force or friction can be claimed).

Sensor plausibility (:mod:`.plausibility`, ``EstimatorConfig.plausibility``): a stuck wheel speed, a
wheel speed far from the other three, or a deflection outside the suspension travel makes *that
wheel's* estimates invalid (``mu_valid``/``fx_valid`` False, ``WheelFlag.WHEEL_SPEED_IMPLAUSIBLE`` /
``DEFLECTION_IMPLAUSIBLE``) while the other wheels carry on; implausible deflections (and raw masses
outside the plausible range) are not fed to the mass estimator. ANN outputs outside ``[0, mu_max]``
are not accepted as estimates. :attr:`Estimator.implausible_wheels` /
:attr:`Estimator.implausible_deflections` are the current bitmasks (bit i = wheel i).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Final

import numpy as np

from brakesense.errors import FrictionModelError
from brakesense.estimation.brake_force import MU_MIN, P_MAX, BrakeForceModel
from brakesense.estimation.force_balance import ForceBalance, ForceBalanceConfig
from brakesense.estimation.friction import (
    DEFAULT_FEATURES,
    DEFAULT_MODEL_PATH,
    ConstantFriction,
    FrictionANN,
    FrictionModel,
    ann_inputs,
)
from brakesense.estimation.friction_filter import OBSERVE_EVERY, FrictionFilter, FrictionPrior
from brakesense.estimation.friction_window import BrakeWindowAverager, FrictionWindowConfig
from brakesense.estimation.kinematics import SLIP_V_MIN_MPS, WheelKinematics
from brakesense.estimation.load_transfer import LoadTransfer
from brakesense.estimation.mass import MassConfig, MassEstimator
from brakesense.estimation.modes import Mode, WheelFlag, select_mode
from brakesense.estimation.native import finite
from brakesense.estimation.plausibility import PlausibilityConfig, WheelPlausibility
from brakesense.estimation.signal_checks import VEHICLE_FAULTS, SignalCheckConfig, SignalChecks
from brakesense.estimation.slip_filter import SlipFilter
from brakesense.estimation.speed_filter import SpeedFilter
from brakesense.estimation.tire_map import DEFAULT_MAP_PATH, TireMap
from brakesense.estimation.yaw_moment import YawMoment
from brakesense.tire import R_BY1, Pac2002Tire
from brakesense.units import BAR, KPH, G
from brakesense.vehicle import VehicleParams

log = logging.getLogger(__name__)
NAN: Final = math.nan
INF: Final = math.inf
_INV_G: Final = 1.0 / G


@dataclass(frozen=True)
class EstimatorConfig:
    """Integrated-estimator settings; SI units."""

    dt_s: float = 0.001  # fixed sample period [s]
    swa_max_rad: float = math.radians(20.0)  # friction/brake estimation active while |SWA| <= this
    # "brake applied" from pressure (or brake_on); 1 bar: well above a production sensor's ~0.2 bar
    # noise
    brake_pressure_threshold_Pa: float = 1.0 * BAR
    mu0: float = 1.0  # reference friction of the tire map
    mu_prior: float = 1.0  # mu for the brake force when no valid estimate exists (module doc)
    mu_valid_max_age_s: float = 10.0  # a held ANN output stays valid this long [s]
    slip_v_min_mps: float = SLIP_V_MIN_MPS  # eq. 2 guard
    # Complementary filter on V_x for the slip ratios (eq. 2) and the braking windows: integrate the
    # accelerometer, pull towards the bus speed with this time constant. An ESC's speed on CAN (10
    # ms cycle, ~0.03 m/s noise) differenced against wheel speeds gives ~1 % slip noise at 10 km/h,
    # i.e. +-0.7 kN of force noise in the tire's linear range; filtered it is ~10x less. It is fed
    # the accelerometer with the load transfer's pitch taken out (Estimator._level_ax): the
    # pitch's ~0.2 m/s^2 in hard braking, times tau, was 0.07-0.24 % of slip bias on the two
    # plants (README). 0 disables the filter.
    vx_filter_tau_s: float = 0.05
    # The V_x filter's accelerometer error (road grade, a pitch the load transfer does not model, a
    # sensor offset) learnt over this time (0: not learnt; speed_filter). Off: neutral on both
    # plants (neither has a grade), and with networks retrained on it the CommonRoad Escort's worst
    # wheel lost 0.026 (README, "Two plants"). Not for the force balance: the accelerometer's
    # specific force is the tires' (a grade is gravity, not a tire force).
    vx_filter_bias_tau_s: float = 0.0
    # Per-wheel Kalman filter on the slip that goes into the brake force (Algorithm 3), not into the
    # friction windows (the ANN was trained on eq. 2 slip). The slip is modelled as a random walk
    # whose variance grows by slip_filter_q_per_s per second; each new wheel-speed sample measures
    # it with the noise wheel_speed_noise_mps / V (~0.05 rad/s of wheel speed: 0.05 % of slip at 100
    # km/h, 1 % at 5 km/h, where it makes the force of a wheel in the tire's linear range mostly
    # noise). The gain follows: ~1 at speed, small near standstill, and it adapts to the sample
    # rate: a wheel speed held between bus frames (SensorSample.omega_age_s) updates the filter
    # once, when it arrives. q: the best of 3e-5..1e-3 on the paper's split-mu runs fed both 1 kHz
    # signals and 10 ms CAN frames. 0 for either disables the filter.
    slip_filter_q_per_s: float = 3e-4
    wheel_speed_noise_mps: float = 0.015
    # A new sample further than this many standard deviations from the prediction is a real change
    # (an ABS release, a wheel starting to lock), not noise: the filter's variance is raised so that
    # it takes it at that many sigmas, i.e. mostly at once. Near standstill, where the noise model
    # asks for heavy filtering, this is what keeps a lock-up from lagging. Any value of 4-12 does
    # the same on the paper's runs; 0: off.
    slip_filter_jump_sigma: float = 6.0
    # With the friction observer off (mu_observer_q_per_s = 0, and the paper's method): a low-pass
    # on the ANN's friction, over the windows of one braking. Under ABS a 20 ms window sees a
    # different part of the pressure cycle each time, and the network's answer jitters with it
    # (+-0.05-0.1 under the simulator's ~70 ms cycle, 0.1-0.2 under the CommonRoad plant's 2-6 Hz
    # production-like ABS); F = mu FX0(sigma/mu) near the peak is proportional to that mu. The first
    # window of a braking (or after a gap of more than 2.5 windows) is taken as it is. 0 disables
    # the filter (Algorithm 2 as printed). The lag it adds at a road change is mostly taken out by
    # the force balance. 0.15 s (was 0.08): one value for both plants (`tools/config_sweep.py
    # mu_filter_tau_s=...`): split mu on the CommonRoad cars +0.03-0.09, every paper wheel on the
    # simulator within 0.003 of 0.08's, mu MAE on the simulator's mu steps 0.043 -> 0.058; longer
    # time constants lag the mu steps more than they smooth (0.3: Fig. 13 rear wheels -0.04 on the
    # Escort).
    mu_filter_tau_s: float = 0.15
    # Friction observer (friction_filter module): the ANN's outputs, the force balance and the brake
    # forces' yaw moment as measurements of a Kalman filter on each wheel's ln mu. q: the random
    # walk of ln mu per second between measurements (how fast a road may change against how much one
    # window's output is believed; 0.05: sigma 0.22 over 1 s); ann_sigma: the ANN's error per
    # output, relative (its validation RMSE is 0.045-0.07 over mu 0.1-1, and it jitters with the ABS
    # cycle); corr_s: how long the balance's errors stay the same errors. 0 for q: off, the ANN
    # alone through the low-pass above. The settings were compared on both plants
    # (tools/config_sweep.py mu_observer_q_per_s=0.02 ...) and are one value for every car: README,
    # Two plants.
    mu_observer_q_per_s: float = 0.05
    mu_observer_corr_s: float = 0.02
    mu_observer_ann_sigma: float = 0.15  # > 0
    # An ANN output from a window whose slip |s| mu0 / mu is below this (the tire's linear range)
    # counts for less (friction_filter.FrictionFilter._linear_weight); 0: every output alike. Off:
    # at 0.04 the CommonRoad Escort's Fig. 16 RL gained 0.033, but our simulator's Fig. 16 RR lost
    # 0.051 through the CAN frames (README, "Two plants").
    mu_observer_ann_linear_slip: float = 0.0
    # The yaw moment of the brake forces from the car's yaw and steering (yaw_moment module) as a
    # second measurement for the observer: what tells the two sides of a split-mu road apart.
    # Relative standard deviation of its lateral term: what the linear single-track model leaves
    # unexplained (tires near saturation on a strongly split road: 0.15 raises the paper's split-mu
    # brakings on both plants but costs the unseen 0.8/0.2 road's FR 0.80 -> 0.60, README); 0: off.
    mu_yaw_rel_sigma: float = 0.4
    # the yaw moment's cornering stiffness while braking at each wheel's load and slip (the tire's
    # combined-slip weight), not the free-rolling tire's at the static loads
    mu_yaw_braked_stiffness: bool = True
    # how long its errors stay the same errors (the inputs' low-pass, an ABS phase)
    mu_yaw_corr_s: float = 0.05
    # Each rear wheel's friction also measured by its side's front wheel a wheelbase of travel
    # earlier (friction_filter module doc: going forwards the rear runs in the front's track).
    # Relative standard deviation of two tires' friction on one road, beyond the front's own
    # uncertainty; 0: off.
    mu_track_rel_sigma: float = 0.1
    # The part of one window's four ANN errors that the wheels share (their common input, the
    # window's deceleration, which a production ABS cycles), relative; 0: each output an
    # independent measurement. 0.1 / 0.2 / 0.3 compared on our simulator and the Escort
    # (tools/config_sweep.py), 0.1 evaluated on both plants (README, Two plants).
    mu_observer_ann_common_sigma: float = 0.1
    # Low-pass on |slip| for the friction bound before the first window (module doc): under ABS a
    # wheel's slip overshoots its peak by ~1.5x on the first cycle, and |slip|/p_peak with it; the
    # cycle's mean sits at the peak. 0: the instantaneous slip.
    prior_slip_tau_s: float = 0.02
    # Loads (eqs. 7-10) with the load transfer passed through the sprung mass's pitch and roll
    # (load_transfer module): the tire loads lag and overshoot a brake application like the car's
    # do. False: quasi-static.
    load_dynamics: bool = True
    # Static term of the loads from the measured corner masses (mass module: Algorithm 1 per corner)
    # instead of the empty car's l_f/l_r: a payload in the boot moves load to the rear axle.
    corner_loads: bool = True
    p_max: float = P_MAX  # Alg. 3 line 7 slip clamp
    mu_min: float = MU_MIN  # floor for mu in eq. 26
    mass: MassConfig = field(default_factory=MassConfig)
    friction: FrictionWindowConfig = field(default_factory=FrictionWindowConfig)
    plausibility: PlausibilityConfig = field(default_factory=PlausibilityConfig)
    # rates and cross-checks
    signal_checks: SignalCheckConfig = field(default_factory=SignalCheckConfig)
    force_balance: ForceBalanceConfig = field(default_factory=ForceBalanceConfig)

    @classmethod
    def paper(cls, **overrides) -> EstimatorConfig:
        """The paper's estimators without brakesense's additions to them: no speed, slip or friction
        filter, no load-transfer dynamics or measured corner loads, no force balance, mass updated
        at any acceleration below 10 km/h, Algorithm 2's windows from 0.97 V0 down to 5 km/h. For
        comparisons and for checking the equations. The shipped model was trained on windows from
        0.99 V0 down to 10 km/h, which contain the paper's except those between 5 and 10 km/h. What
        stays: the window deceleration from the accelerometer
        (``FrictionWindowConfig.decel_source``, which the shipped model was trained with), the
        friction bound before the first window, the plausibility checks and ``Fx <= 0`` while
        braking."""
        kw: dict[str, Any] = dict(
            vx_filter_tau_s=0.0,
            slip_filter_q_per_s=0.0,
            mu_filter_tau_s=0.0,
            mu_observer_q_per_s=0.0,
            prior_slip_tau_s=0.0,
            load_dynamics=False,
            corner_loads=False,
            force_balance=ForceBalanceConfig(enabled=False),
            friction=FrictionWindowConfig.paper(),
            mass=MassConfig(accel_max_mps2=INF, still_dev_frac=INF, still_after_s=0.0),
        )
        kw.update(overrides)
        return cls(**kw)

    def __post_init__(self) -> None:
        for name in (
            "vx_filter_tau_s",
            "vx_filter_bias_tau_s",
            "slip_filter_q_per_s",
            "wheel_speed_noise_mps",
            "slip_filter_jump_sigma",
            "mu_filter_tau_s",
            "prior_slip_tau_s",
            "mu_observer_q_per_s",
            "mu_observer_corr_s",
            "mu_observer_ann_linear_slip",
            "mu_yaw_rel_sigma",
            "mu_yaw_corr_s",
            "mu_track_rel_sigma",
            "mu_observer_ann_common_sigma",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0):
                raise ValueError(
                    f"EstimatorConfig.{name} must be >= 0 (0 disables the filter), got {v!r}"
                )
        tau, t_b = self.vx_filter_tau_s, self.vx_filter_bias_tau_s
        if t_b > 0 and not (tau > 0 and t_b >= 4 * tau):
            # s^2 + s/tau + 1/(tau T_b): damping (T_b / tau)^0.5 / 2, under 1 below 4 tau
            raise ValueError(
                f"EstimatorConfig.vx_filter_bias_tau_s must be 0 or >= 4 vx_filter_tau_s (the "
                f"filter learns nothing without vx_filter_tau_s > 0 and rings below 4 of it), "
                f"got {t_b!r} with vx_filter_tau_s {tau!r}"
            )
        for name in (
            "dt_s",
            "mu0",
            "mu_prior",
            "mu_valid_max_age_s",
            "p_max",
            "mu_min",
            "mu_observer_ann_sigma",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"EstimatorConfig.{name} must be > 0, got {v!r}")


@dataclass(slots=True)
class SensorSample:
    """One tick of bus signals, SI units. ``omega_radps`` and ``deflection_m``: 4 values FL, FR, RL,
    RR."""

    vx_mps: float  # vehicle longitudinal speed [m/s]
    ax_mps2: float  # longitudinal acceleration, > 0 forward [m/s^2]
    ay_mps2: float  # lateral acceleration, > 0 left [m/s^2]
    yaw_rate_radps: float  # > 0 turning left [rad/s]
    swa_rad: float  # steering-wheel angle [rad]
    omega_radps: np.ndarray  # wheel spin speeds [rad/s]
    brake_on: bool = False  # brake switch / brake-light signal
    brake_pressure_Pa: float = NAN  # master-cylinder pressure; NaN when the car only has a switch
    # spring deflections; NaN: none
    deflection_m: np.ndarray = field(default_factory=lambda: np.full(4, NAN))
    # False: the brake signals are unknown (stale): the tick is INVALID_INPUT
    brake_valid: bool = True
    # How long ago the held values were sampled [s] (a bus message arrives every 10-20 ms and is
    # held until the next one; the service knows when each arrived): the slip compares a wheel speed
    # with the vehicle speed at that wheel speed's own instant. 0: sampled this tick (1 kHz
    # signals).
    vx_age_s: float = 0.0
    omega_age_s: np.ndarray = field(default_factory=lambda: np.zeros(4))


SAMPLE_FIELDS = tuple(f.name for f in fields(SensorSample))
# [4] per sample, [T, 4] in run_offline
SAMPLE_WHEEL_FIELDS = (
    "omega_radps",
    "deflection_m",
    "omega_age_s",
)
SAMPLE_FLAG_FIELDS = ("brake_on", "brake_valid")  # booleans
_OPTIONAL_FIELDS = (
    "brake_on",
    "brake_pressure_Pa",
    "deflection_m",
    "brake_valid",
    "vx_age_s",
    "omega_age_s",
)


@dataclass(slots=True)
class Estimate:
    """One tick of estimates. :meth:`Estimator.step` updates one instance in place: ``copy()`` to
    keep it."""

    t_s: float = 0.0  # data time of the tick [s] (tick index * dt, or the caller's time stamp)
    state: Mode = Mode.INVALID_INPUT
    mass_kg: float = NAN
    mass_valid: bool = False  # the mass comes from deflection measurements (not the nominal value)
    mass_active: bool = False  # the mass estimator updated on this tick
    brake_active: bool = False  # brake applied (switch or pressure)
    window_ready: bool = False  # a friction window completed (and the ANN ran) on this tick
    v0_mps: float = NAN  # speed latched at brake onset (NaN when not braking)
    input_faults: int = 0  # InputFault bits (signal_checks): inputs no car produces; 0: none
    # friction per wheel (friction_filter); NaN: never
    mu: np.ndarray = field(default_factory=lambda: np.full(4, NAN))
    mu_valid: np.ndarray = field(default_factory=lambda: np.zeros(4, bool))
    # since the last ANN update [s]
    mu_age_s: np.ndarray = field(default_factory=lambda: np.full(4, INF))
    mu_used: np.ndarray = field(default_factory=lambda: np.full(4, NAN))  # mu the brake force used
    # brake force, < 0 braking [N]
    fx_N: np.ndarray = field(default_factory=lambda: np.full(4, NAN))
    fx_valid: np.ndarray = field(default_factory=lambda: np.zeros(4, bool))
    fz_N: np.ndarray = field(default_factory=lambda: np.full(4, NAN))  # vertical loads [N]
    slip: np.ndarray = field(default_factory=lambda: np.full(4, NAN))  # eq. 2 slip ratio [-]
    wheel_flags: np.ndarray = field(default_factory=lambda: np.zeros(4, np.uint8))  # WheelFlag bits

    def copy(self) -> Estimate:
        kw: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.copy() if isinstance(v, np.ndarray) else v
        return Estimate(**kw)

    def as_dict(self) -> dict:
        """Plain Python values (floats, bools, lists; ``state`` as its name) for JSON/logging
        callers."""
        d = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                d[f.name] = v.tolist()
            elif isinstance(v, Mode):
                d[f.name] = v.name
            else:
                d[f.name] = v
        return d


# plain ints for the tick path (IntFlag arithmetic is slow)
_F_MU_PRIOR: Final = int(WheelFlag.MU_PRIOR)
_F_MU_UPDATED: Final = int(WheelFlag.MU_UPDATED)
_F_SLIP_CLAMPED: Final = int(WheelFlag.SLIP_CLAMPED)
_F_FZ_EXTRAPOLATED: Final = int(WheelFlag.FZ_EXTRAPOLATED)
_F_LOW_SPEED: Final = int(WheelFlag.LOW_SPEED)
_F_SPEED_BAD: Final = int(WheelFlag.WHEEL_SPEED_IMPLAUSIBLE)
_F_DEFL_BAD: Final = int(WheelFlag.DEFLECTION_IMPLAUSIBLE)
_F_BALANCED: Final = int(WheelFlag.FORCE_BALANCED)

ESTIMATE_FIELDS = tuple(f.name for f in fields(Estimate))
_WHEEL_FIELDS = (
    "mu",
    "mu_valid",
    "mu_age_s",
    "mu_used",
    "fx_N",
    "fx_valid",
    "fz_N",
    "slip",
    "wheel_flags",
)


def _inputs_usable(
    vx: float,
    ax: float,
    ay: float,
    yaw: float,
    swa: float,
    om: list[float],
    vx_age: float,
    ages: list[float],
    brake_valid: bool,
) -> bool:
    """One finiteness test for all required signals (and the ages: an unknown sample time is as bad
    as an unknown value): a NaN or inf anywhere makes the sum non-finite."""
    if len(om) != 4 or len(ages) != 4 or not brake_valid:
        return False
    total = vx + ax + ay + yaw + swa + om[0] + om[1] + om[2] + om[3]
    return finite(total + vx_age + ages[0] + ages[1] + ages[2] + ages[3])


class _EstimateViews:
    """Memoryviews of one :class:`Estimate`'s per-wheel arrays: the tick writes its four values
    through them (an element store into a memoryview costs a few tens of ns; numpy's ``a[:] =
    list`` discovers the list's dtype and shape first and costs ~20x that). The arrays stay the
    :class:`Estimate`'s numpy arrays for every reader."""

    def __init__(self, e: Estimate) -> None:
        # through bytes to the arrays' own formats: typed views (float, bool, int), no copy
        self.mu = e.mu.data.cast("B").cast("d")
        self.mu_valid = e.mu_valid.data.cast("B").cast("?")
        self.mu_age_s = e.mu_age_s.data.cast("B").cast("d")
        self.mu_used = e.mu_used.data.cast("B").cast("d")
        self.fx_N = e.fx_N.data.cast("B").cast("d")
        self.fx_valid = e.fx_valid.data.cast("B").cast("?")
        self.fz_N = e.fz_N.data.cast("B").cast("d")
        self.slip = e.slip.data.cast("B").cast("d")
        self.wheel_flags = e.wheel_flags.data.cast("B")

    def friction(self, fr: FrictionFilter) -> None:
        """The friction filter's estimate, validity and age per wheel."""
        _put4(self.mu, fr.mu)
        _put4(self.mu_valid, fr.valid)
        _put4(self.mu_age_s, fr.age)


def _put4(view: memoryview[Any], values: list[Any]) -> None:
    """The four values of ``values`` into ``view`` (one per wheel)."""
    view[0] = values[0]
    view[1] = values[1]
    view[2] = values[2]
    view[3] = values[3]


def _fill4(view: memoryview[Any], value: Any) -> None:
    """``value`` into the four wheels of ``view``."""
    view[0] = value
    view[1] = value
    view[2] = value
    view[3] = value


def _drop_absurd_forces(v: _EstimateViews) -> None:
    """Inputs finite but absurd (overflow): such a force is never valid."""
    fx = v.fx_N
    for i in range(4):
        if not finite(fx[i]):
            fx[i] = NAN
            v.fx_valid[i] = False


class Estimator:
    """Integrated mass / friction / brake-force estimator for one vehicle.

    ``model_path``: friction ONNX model (default
    ``brakesense/data/models/friction_ann_c_class.onnx``); ``tire_map_path``: FX0 map (default
    ``brakesense/data/models/tire_map_c_class.npz``). Already-loaded objects can be passed instead
    as ``ann=`` (any :class:`~.friction.FrictionModel`, e.g.
    :class:`~.friction.ConstantFriction`) and ``tire_map=``.
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        config: EstimatorConfig | None = None,
        model_path: str | Path | None = None,
        tire_map_path: str | Path | None = None,
        *,
        ann: FrictionModel | None = None,
        tire_map: TireMap | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.config = cfg = config or EstimatorConfig()
        self.dt = float(cfg.dt_s)
        self.tire_map = (
            tire_map if tire_map is not None else TireMap.load(tire_map_path or DEFAULT_MAP_PATH)
        )
        self.ann = ann if ann is not None else FrictionANN(model_path or DEFAULT_MODEL_PATH)
        self._check_model(self.ann)
        self.mass = MassEstimator(vehicle, self.dt, cfg.mass)
        self._mass_v_max = cfg.mass.v_max_mps
        self.kin = WheelKinematics(vehicle, cfg.slip_v_min_mps)
        self.averager = BrakeWindowAverager(self.dt, cfg.friction)
        self.brake_model = BrakeForceModel(self.tire_map, cfg.mu0, cfg.p_max, cfg.mu_min)
        self._fz_lo, self._fz_hi = self.tire_map.fz_range
        self.speed_filter = SpeedFilter(self.dt, cfg.vx_filter_tau_s, cfg.vx_filter_bias_tau_s)
        self.slip_filter = SlipFilter(
            self.dt,
            cfg.slip_filter_q_per_s,
            cfg.wheel_speed_noise_mps,
            cfg.slip_filter_jump_sigma,
            self.kin.v_min,
        )
        pc = cfg.plausibility
        # the observer measures with the force balance: without it there is nothing to observe
        q_obs = cfg.mu_observer_q_per_s if cfg.force_balance.enabled else 0.0
        self.friction_filter = FrictionFilter(
            self.dt,
            cfg.friction.window_s,
            cfg.mu_filter_tau_s,
            pc.mu_max,
            cfg.mu_valid_max_age_s,
            q_obs,
            cfg.mu_observer_corr_s,
            cfg.mu_observer_ann_sigma,
            cfg.mu_yaw_corr_s,
            linear_slip=cfg.mu_observer_ann_linear_slip,
            track_m=vehicle.lf_m + vehicle.lr_m if cfg.mu_track_rel_sigma > 0 else 0.0,
            track_rel_sigma=cfg.mu_track_rel_sigma,
            ann_common_sigma=cfg.mu_observer_ann_common_sigma,
        )
        # not below Algorithm 2's last window speed, where the slip is mostly wheel-speed noise (and
        # a wheel near lock reads any mu); not while the totals are too small to divide (the
        # balance's own rule)
        self._observe_v_min = cfg.friction.v_emit_mps
        self._observe_total_min = -cfg.force_balance.min_total_N
        self.yaw = (
            _yaw_moment(vehicle, self.dt, cfg.mu_yaw_rel_sigma, cfg.mu_yaw_braked_stiffness)
            if self.friction_filter.observer and cfg.mu_yaw_rel_sigma > 0
            else None
        )
        self.prior = FrictionPrior(
            self.dt, cfg.prior_slip_tau_s, self.tire_map.peak_slip(), cfg.mu_prior, cfg.mu_min
        )
        self._hc = vehicle.hc_m
        self.balance = (
            ForceBalance(vehicle, self.dt, cfg.force_balance) if cfg.force_balance.enabled else None
        )
        self.load_transfer = LoadTransfer(vehicle, self.dt) if cfg.load_dynamics else None
        self.plaus = (
            WheelPlausibility(vehicle, self.dt, pc, self.mass.nominal_kg) if pc.enabled else None
        )
        self.implausible_wheels = 0  # bitmask: wheel speeds found implausible (bit i = wheel i)
        self.implausible_deflections = 0  # bitmask: deflections outside the suspension travel
        sc = cfg.signal_checks
        self.checks = SignalChecks(self.dt, vehicle.r_eff_m, sc) if sc.enabled else None
        self.input_faults = 0  # InputFault bits of the last tick
        self.estimate = Estimate()
        self._views = _EstimateViews(self.estimate)
        self.reset()

    def place_wheel_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Keep the estimate's per-wheel arrays (``_WHEEL_FIELDS``) in the caller's ``arrays`` from
        now on, their values copied in: a recorder lays them out in its message's bytes, so that
        encoding an estimate copies one buffer instead of converting every value. Each must have
        the field's shape and dtype."""
        e = self.estimate
        for name, a in arrays.items():  # every one checked before any is placed
            if name not in _WHEEL_FIELDS:
                raise ValueError(f"{name!r} is not a per-wheel Estimate field ({_WHEEL_FIELDS})")
            old = getattr(e, name)
            if a.shape != old.shape or a.dtype != old.dtype:
                raise ValueError(
                    f"Estimate.{name}: an array of shape {old.shape} and dtype {old.dtype} "
                    f"needed, got {a.shape} {a.dtype}"
                )
        for name, a in arrays.items():
            a[:] = getattr(e, name)
            setattr(e, name, a)
        self._views = _EstimateViews(e)

    @property
    def slip_force(self) -> tuple[float, float, float, float]:
        """The filtered slip per wheel that the last tick's brake force used (``Estimate.slip`` is
        eq. 2's)."""
        sf = self.slip_filter.slip
        return (sf[0], sf[1], sf[2], sf[3])

    def _check_model(self, ann: object) -> None:
        cfg = self.config.friction
        w = getattr(ann, "window_s", None)
        if w is not None and abs(w - cfg.window_s) > 1e-9:
            raise FrictionModelError(
                f"friction model was trained on {w * 1e3:g} ms averaging windows but the estimator "
                f"is configured for {cfg.window_s * 1e3:g} ms; set "
                f"EstimatorConfig.friction.window_s={w} or retrain with `brakesense train`"
            )
        src = getattr(ann, "decel_source", None)
        if src is not None and src != cfg.decel_source:
            raise FrictionModelError(
                f"friction model was trained with window deceleration from '{src}' but the "
                f"estimator uses '{cfg.decel_source}'; set "
                f"EstimatorConfig.friction.decel_source='{src}' or retrain with `brakesense train`"
            )
        mode = getattr(ann, "v0_mode", None)
        if mode is not None and mode != cfg.v0_mode:
            raise FrictionModelError(
                f"friction model was trained with V0 mode '{mode}' but the estimator uses "
                f"'{cfg.v0_mode}' (FrictionWindowConfig.relatch_v0_each_window); make them agree "
                "or retrain with `brakesense train`"
            )
        # Other window limits still give windows the network can read (EstimatorConfig.paper() runs
        # the paper's on the shipped model, for comparison), so a mismatch is said, not refused.
        trig, v_emit = getattr(ann, "trigger_ratio", None), getattr(ann, "v_emit_mps", None)
        if (trig is not None and abs(trig - cfg.trigger_ratio) > 1e-9) or (
            v_emit is not None and abs(v_emit - cfg.v_emit_mps) > 1e-9
        ):
            log.warning(
                "friction model was trained on windows from %s V0 down to %s km/h, the estimator "
                "takes them from %g V0 down to %.3g km/h: its friction comes from windows it was "
                "not trained on (retrain with `brakesense train` for this configuration)",
                "?" if trig is None else f"{trig:g}",
                "?" if v_emit is None else f"{v_emit / KPH:.3g}",
                cfg.trigger_ratio,
                cfg.v_emit_mps / KPH,
            )

    def reset(self) -> None:
        """Forget everything (mass back to nominal, no friction estimate, tick counter 0)."""
        self._tick = 0
        self._first_tick = 0  # the first tick that can run: skipped ticks before it never ran
        self._restart_filters()
        self.mass.reset()
        self.averager.reset()
        self.friction_filter.reset()
        self._mu_used = [0.0, 0.0, 0.0, 0.0]
        self._flags = [0, 0, 0, 0]
        self._no_deflections = [NAN, NAN, NAN, NAN]  # what the mass filter holds on (read only)
        if self.plaus is not None:
            self.plaus.reset()
        self.implausible_wheels = 0
        self.implausible_deflections = 0
        if self.checks is not None:
            self.checks.reset()
        self.input_faults = 0
        e = self.estimate
        fresh = Estimate()
        for name in ESTIMATE_FIELDS:
            v = getattr(fresh, name)
            if isinstance(v, np.ndarray):
                getattr(e, name)[:] = v
            else:
                setattr(e, name, v)

    def skip(self, n_ticks: int) -> None:
        """``n_ticks`` of data time passed without inputs (a link outage): the friction window and
        every filter start again from the next sample; mass and friction are kept and age by that
        time."""
        if self._tick == self._first_tick:  # nothing ran yet: the estimate is still the reset one
            self._first_tick += int(n_ticks)
        self._tick += int(n_ticks)
        self.averager.interrupt()
        self._restart_filters()
        if self.checks is not None:
            self.checks.forget()
            self.checks.idle(int(n_ticks))

    @property
    def stepped(self) -> bool:
        """A tick ran since the last reset (the estimate describes data; skipped ticks do not
        count)."""
        return self._tick > self._first_tick

    # --- the tick --------------------------------------------------------------------------------
    def step(self, sample: SensorSample, t_s: float | None = None) -> Estimate:
        """Process one sample; returns the (reused) :class:`Estimate`. ``t_s`` overrides the data
        time.

        The tick in the order the paper's algorithms need it: the mass (Algorithm 1), then with
        valid inputs the speed filter, the wheel kinematics (eqs. 2-6) and the input checks, the
        loads (eqs. 7-10), the slip filter, the friction (Algorithm 2 and its filter, or the prior
        bound), the brake forces (Algorithm 3, eqs. 26-28) and the mode."""
        cfg = self.config
        k = self._tick
        self._tick = k + 1
        e = self.estimate
        e.t_s = k * self.dt if t_s is None else t_s

        vx = sample.vx_mps
        ax = sample.ax_mps2
        ay = sample.ay_mps2
        yaw = sample.yaw_rate_radps
        swa = sample.swa_rad
        om = sample.omega_radps
        # the service's samples hold lists (read as they are: nothing keeps them past the tick)
        if not isinstance(om, list):
            om = om.tolist() if isinstance(om, np.ndarray) else list(om)
        brake = bool(sample.brake_on) or sample.brake_pressure_Pa > cfg.brake_pressure_threshold_Pa
        mass, dbad = self._mass_tick(e, sample, vx, swa, ax, ay)
        e.brake_active = brake

        ages = sample.omega_age_s
        if isinstance(ages, np.ndarray):
            ages = ages.tolist()
        if not _inputs_usable(vx, ax, ay, yaw, swa, om, sample.vx_age_s, ages, sample.brake_valid):
            return self._invalid(e, k)

        steering_ok = abs(swa) <= cfg.swa_max_rad
        kin = self.kin
        vx_bus = vx
        # the last tick's pitch (the force balance has this tick's): the load transfer runs after
        # the input checks, which need this speed, so that a faulted tick restarts it; one tick of
        # a ~1.5 Hz pitch mode is nothing
        vx = self.speed_filter.update(vx, self._level_ax(ax), sample.vx_age_s)
        kin.update(vx, yaw, swa, om, 0.0, ax, ages)
        wbad, faults = self._check_inputs(e, sample, vx_bus, vx, ax, ay, yaw, swa, om, ages, brake)
        bad = wbad | dbad
        if faults & VEHICLE_FAULTS:
            bad = 15  # every wheel: no new friction, no force balance
            # and no filter keeps what no car produced: they start again from the values after the
            # fault
            self._restart_filters()
        slip = kin.slip
        fz = self._loads(mass, ax, ay)
        sf = self.slip_filter.update(slip, ages, kin.v_wx, kin.low_speed)
        if self.yaw is not None:
            self.yaw.update(yaw, ay, swa, vx, mass, brake, fz, sf)
        self._balance_tick(ax)
        flags = self._flags
        flags[0] = flags[1] = flags[2] = flags[3] = 0
        used = self._friction(e, k, vx, slip, sf, brake, steering_ok, ax, mass, bad)
        fxv = self._brake_forces(e, fz, sf, used, mass, vx, brake, steering_ok, bad)
        self._publish(e, fz, slip, fxv)
        e.state = select_mode(
            steering_ok,
            brake,
            vx,
            cfg.friction.v_emit_mps,
            self.averager.triggered,
            self.mass.state.active,
        )
        if bad:
            self._implausible(e, wbad, dbad)
            if faults & VEHICLE_FAULTS:
                # inputs every wheel depends on: values kept (best effort), not valid
                _fill4(self._views.mu_valid, False)
                _fill4(self._views.fx_valid, False)
        if fxv:
            fx = self._views.fx_N
            if not finite(fx[0] + fx[1] + fx[2] + fx[3]):
                _drop_absurd_forces(self._views)
        return e

    def _level_ax(self, ax: float) -> float:
        """The accelerometer's reading with the body's pitch taken out. It pitches with the body:
        nose down in braking it reads g sin(pitch) of extra deceleration (~4 % at 0.4 g), which
        would all land on the forces and, integrated by the speed filter, bias the speed low by
        ~0.01 m/s: 0.1 % of slip at 10 m/s, where the force is steep in slip."""
        lt = self.load_transfer
        if lt is None:  # load_dynamics off: no pitch to take out (README says what that costs)
            return ax
        pitch = lt.pitch_rad
        # (False for NaN/absurd)
        return ax + G * math.sin(pitch) if -0.5 < pitch < 0.5 else ax

    def _balance_tick(self, ax: float) -> None:
        balance = self.balance
        if balance is not None:
            balance.update(self._level_ax(ax))

    def _mass_tick(
        self, e: Estimate, sample: SensorSample, vx: float, swa: float, ax: float, ay: float
    ) -> tuple[float, int]:
        """Algorithm 1 on this tick's deflections, those found implausible (returned as a wheel
        mask) or of a tick after inputs no car produces held out; the mass fields of ``e``."""
        d = sample.deflection_m
        if isinstance(d, list):
            defl: list[float] = d
        else:
            defl = d.tolist() if isinstance(d, np.ndarray) else list(d)
        plaus = self.plaus
        dbad = 0
        if self.input_faults & VEHICLE_FAULTS:  # last tick's inputs were no car's: the mass holds
            defl = self._no_deflections
        elif plaus is not None:
            dbad = self.implausible_deflections = plaus.deflections(defl)
            # the raw mass is only checked where the mass filter would take it (Algorithm 1's speed
            # gate)
            if dbad or (vx < self._mass_v_max and not plaus.mass_ok(self.mass.raw_mass(defl))):
                defl = self._no_deflections  # not fed to the mass filter: it holds its value
        mass = self.mass.update(vx, swa, defl, ax, ay)
        st = self.mass.state
        e.mass_kg = mass
        e.mass_valid = st.valid
        e.mass_active = st.active
        return mass, dbad

    def _check_inputs(
        self,
        e: Estimate,
        sample: SensorSample,
        vx_bus: float,
        vx: float,
        ax: float,
        ay: float,
        yaw: float,
        swa: float,
        om: list[float],
        ages: list[float],
        brake: bool,
    ) -> tuple[int, int]:
        """The wheel plausibility and the signal checks; returns (implausible wheel mask, InputFault
        bits)."""
        kin = self.kin
        plaus = self.plaus
        wbad = plaus.speeds(om, kin.v_wx, vx, brake) if plaus is not None else 0
        checks = self.checks
        faults = 0
        if checks is not None:
            faults = checks.update(
                e.t_s,
                vx_bus,
                sample.vx_age_s,
                ax,
                ay,
                yaw,
                swa,
                om,
                ages,
                kin.v_wx,
                brake,
                bool(sample.brake_on),
                sample.brake_pressure_Pa,
            )
            wbad |= checks.wheel_mask
        # a wheel just found implausible: its force fed the others' friction
        if wbad & ~self.implausible_wheels:
            self.friction_filter.distrust()
        self.implausible_wheels = wbad
        self.input_faults = e.input_faults = faults
        return wbad, faults

    def _loads(self, mass: float, ax: float, ay: float) -> list[float]:
        """Wheel loads (eqs. 7-10): dynamic load transfer, or quasi-static with the measured static
        shares, or the paper's quasi-static form."""
        kin = self.kin
        lt = self.load_transfer
        share = self.mass.corner_share if self.config.corner_loads else None
        if lt is not None:
            mx, my = lt.update(mass, ax, ay)
            return kin.loads_from_moments(mass, mx, my, share)
        if share is not None:  # quasi-static transfer, measured static shares
            mhc = mass * self._hc
            return kin.loads_from_moments(mass, mhc * ax, mhc * ay, share)
        return kin.loads(mass, ax, ay)

    def _friction(
        self,
        e: Estimate,
        k: int,
        vx: float,
        slip: list[float],
        sf: list[float],
        brake: bool,
        steering_ok: bool,
        ax: float,
        mass: float,
        bad: int,
    ) -> list[float]:
        """The friction window (Algorithm 2), the ANN on a completed one, its filter, and per wheel
        the friction the brake force uses: the estimate while valid, else the prior bound; flags
        MU_UPDATED / MU_PRIOR."""
        avg = self.averager
        ready = avg.update(vx, slip, brake, steering_ok, ax)
        fr = self.friction_filter
        fr.travel(vx)
        flags = self._flags
        # Alg. 2 ANN lines 2, 7-8: no estimate from a zero deceleration
        if ready and avg.out_decel != 0.0:
            mu_new = self.ann.predict_features(avg.out_v0, avg.out_decel, avg.out_slip, mass)
            # (a model that answers a tuple or an array instead of the protocol's list still works)
            updated = fr.update(
                k, mu_new if isinstance(mu_new, list) else list(mu_new), bad, avg.out_slip
            )
            for i in range(4):
                if updated >> i & 1:
                    flags[i] = _F_MU_UPDATED
        else:
            ready = False
        e.window_ready = ready
        e.v0_mps = avg.v0
        fr.refresh(k)
        used = self._mu_used
        prior = self.prior
        prior.update(sf)
        # the mean friction the car's deceleration needs bounds the prior; the slip bound, which
        # holds for an ABS that keeps its wheels near their peak only, as the friction observer has
        # scaled it during this braking
        c = 1.0
        if fr.observer:
            if brake:
                c = fr.prior_factor()
            else:
                fr.end_braking()
        on_prior = prior.fill(used, fr.mu, fr.valid, abs(ax) * _INV_G, c)
        if on_prior:
            for i in range(4):
                if on_prior >> i & 1:
                    flags[i] |= _F_MU_PRIOR
        return used

    def _brake_forces(
        self,
        e: Estimate,
        fz: list[float],
        sf: list[float],
        used: list[float],
        mass: float,
        vx: float,
        brake: bool,
        steering_ok: bool,
        bad: int,
    ) -> bool:
        """Algorithm 3 (eqs. 26-28) while braking, scaled to the accelerometer's total where every
        wheel is believable; 0 otherwise. Returns whether the forces are valid."""
        flags = self._flags
        if not brake:
            _fill4(self._views.fx_N, 0.0)
            return True
        bm = self.brake_model
        fx = bm.update(fz, sf, used)
        clamped = bm.clamped
        for i in range(4):
            if clamped[i]:
                flags[i] |= _F_SLIP_CLAMPED
            # a braked wheel (no drive torque) cannot push: positive slip here is noise
            if fx[i] > 0.0:
                fx[i] = 0.0
                bm.dmu[i] = bm.dslip[i] = 0.0  # and takes no share of the force balance
        # the total is attributable only when every wheel's share is believable
        balance = self.balance
        if balance is not None and steering_ok and not bad:
            fr = self.friction_filter
            # the balance's residual before it is shared out corrects the friction
            if fr.observer and vx > self._observe_v_min and (self._tick - 1) % OBSERVE_EVERY == 0:
                want = balance.total(mass, vx)
                m = self._observe_total_min
                if want < m and fx[0] + fx[1] + fx[2] + fx[3] < m:
                    k = self._tick - 1
                    free = self.prior.free
                    v_fz, v_sl = balance.fz_var, balance.slip_var(vx)
                    fr.observe(k, fx, bm.dmu, bm.dslip, want, v_fz, v_sl, free)
                    yaw = self.yaw
                    if yaw is not None and yaw.ok:
                        fr.observe_yaw(
                            k,
                            fx,
                            bm.dmu,
                            bm.dslip,
                            yaw.half_t,
                            yaw.value,
                            yaw.var,
                            v_fz,
                            v_sl,
                            free,
                        )
            if balance.scale(fx, mass, vx, bm.dmu, bm.dslip) != 1.0:
                for i in range(4):
                    flags[i] |= _F_BALANCED
        _put4(self._views.fx_N, fx)
        return steering_ok

    def _publish(self, e: Estimate, fz: list[float], slip: list[float], fxv: bool) -> None:
        """The per-wheel estimates and flags of this tick into ``e``."""
        flags = self._flags
        lo, hi = self._fz_lo, self._fz_hi
        low = self.kin.low_speed
        for i in range(4):
            f = fz[i]
            if f < lo or f > hi:
                flags[i] |= _F_FZ_EXTRAPOLATED
            if low[i]:
                flags[i] |= _F_LOW_SPEED
        v = self._views
        v.friction(self.friction_filter)
        _put4(v.mu_used, self._mu_used)
        _fill4(v.fx_valid, fxv)
        _put4(v.fz_N, fz)
        _put4(v.slip, slip)
        _put4(v.wheel_flags, flags)

    def _implausible(self, e: Estimate, wbad: int, dbad: int) -> None:
        """That wheel's estimates invalid (see the module doc); the other wheels are untouched."""
        v = self._views
        flags = self._flags
        for i in range(4):
            if wbad >> i & 1:
                # what the balance taught it before the fault was found
                self.friction_filter.forget(i)
                v.fx_N[i] = NAN
                v.slip[i] = NAN
                v.mu_used[i] = NAN
                flags[i] |= _F_SPEED_BAD
            elif dbad >> i & 1:
                flags[i] |= _F_DEFL_BAD
            else:
                continue
            v.wheel_flags[i] = flags[i]
            v.fx_valid[i] = False
            v.mu_valid[i] = False

    def _restart_filters(self) -> None:
        """Speed, slip, accelerometer and load-transfer filters start again from the next sample."""
        self.speed_filter.reset()
        self.slip_filter.reset()
        self.prior.reset()
        self.friction_filter.end_braking()
        # ticks not run or a faulted speed: the distance to the fronts' kept states is not known
        self.friction_filter.lose_track()
        if self.yaw is not None:
            self.yaw.reset()
        if self.balance is not None:
            self.balance.reset()
        if self.load_transfer is not None:
            self.load_transfer.reset()

    def _invalid(self, e: Estimate, k: int) -> Estimate:
        self.averager.interrupt()
        self._restart_filters()  # from the bus values when the inputs return
        if self.checks is not None:
            self.checks.forget()  # the returning values are a new baseline, not a jump
            self.checks.idle(1)  # and this tick counts towards a fault's clean time
        self.input_faults = e.input_faults = 0  # the state says it: INVALID_INPUT
        e.state = Mode.INVALID_INPUT
        e.window_ready = False
        e.v0_mps = self.averager.v0
        fr = self.friction_filter
        fr.refresh(k)
        v = self._views
        v.friction(fr)
        _fill4(v.mu_used, NAN)
        _fill4(v.fx_N, NAN)
        _fill4(v.fx_valid, False)
        _fill4(v.fz_N, NAN)
        _fill4(v.slip, NAN)
        _fill4(v.wheel_flags, 0)
        return e


# the yaw moment's inputs low-passed over this (tire relaxation, ABS cycle)
_YAW_TAU_S: Final = 0.05


def _yaw_moment(
    vehicle: VehicleParams, dt: float, rel_sigma: float, braked_stiffness: bool
) -> YawMoment | None:
    """The yaw-moment measurement with the vehicle's tire file's cornering stiffness at the static
    axle loads, or None (logged) without a readable tire file."""
    fix = (
        "give the vehicle file's tire_file with PKY1/PKY2, or set mu_yaw_rel_sigma = 0 to run "
        "without it"
    )
    L = vehicle.lf_m + vehicle.lr_m
    w = vehicle.m_empty_kg * G
    try:
        tire = Pac2002Tire.from_file(vehicle.tire_path())
        cf = 2.0 * tire.cornering_stiffness(0.5 * w * vehicle.lr_m / L)
        cr = 2.0 * tire.cornering_stiffness(0.5 * w * vehicle.lf_m / L)
    except (OSError, ValueError, ZeroDivisionError) as exc:
        log.warning(
            "no yaw-moment measurement for the friction observer: tire file %s: %s (%s)",
            vehicle.tire_path(),
            exc,
            fix,
        )
        return None
    if not (cf > 0 and cr > 0):
        log.warning(
            "no yaw-moment measurement for the friction observer: %s gives no cornering stiffness "
            "(%s)",
            vehicle.tire_path(),
            fix,
        )
        return None
    return YawMoment(
        dt,
        _YAW_TAU_S,
        cf,
        cr,
        vehicle.lf_m,
        vehicle.lr_m,
        vehicle.iz_kgm2,
        vehicle.steering_ratio,
        vehicle.tf_m,
        vehicle.tr_m,
        rel_sigma,
        ky=tire.cornering_stiffness_curve() + (R_BY1,) if braked_stiffness else None,
    )


# --- offline helpers
# --------------------------------------------------------------------------------
def _columns(samples: Mapping[str, np.ndarray]) -> tuple[int, dict[str, list]]:
    unknown = sorted(set(samples) - set(SAMPLE_FIELDS))
    if unknown:
        raise ValueError(
            f"unknown sample keys {unknown}; keys are the SensorSample fields {list(SAMPLE_FIELDS)}"
        )
    missing = [k for k in SAMPLE_FIELDS if k not in samples and k not in _OPTIONAL_FIELDS]
    if missing:
        raise ValueError(
            f"missing sample keys {missing} (required: "
            f"{[k for k in SAMPLE_FIELDS if k not in _OPTIONAL_FIELDS]})"
        )
    n = len(np.asarray(samples["vx_mps"]))
    cols: dict[str, list] = {}
    for name in SAMPLE_FIELDS:
        wheel = name in SAMPLE_WHEEL_FIELDS
        flag = name in SAMPLE_FLAG_FIELDS
        if name in samples:
            a = np.asarray(samples[name], dtype=bool if flag else float)
        elif flag:
            a = np.full(n, name == "brake_valid", bool)
        elif name in ("vx_age_s", "omega_age_s"):
            a = np.zeros((n, 4) if wheel else n)
        else:
            a = np.full((n, 4) if wheel else n, NAN)
        expect = (n, 4) if wheel else (n,)
        if a.shape != expect:
            raise ValueError(f"sample '{name}' has shape {a.shape}, expected {expect}")
        cols[name] = a.tolist()
    return n, cols


def _iter_samples(n: int, cols: dict[str, list]):
    # every field is replaced by the first row
    s = SensorSample(0.0, 0.0, 0.0, 0.0, 0.0, np.zeros(4))
    c = [cols[name] for name in SAMPLE_FIELDS]
    for k in range(n):
        (
            s.vx_mps,
            s.ax_mps2,
            s.ay_mps2,
            s.yaw_rate_radps,
            s.swa_rad,
            s.omega_radps,
            s.brake_on,
            s.brake_pressure_Pa,
            s.deflection_m,
            s.brake_valid,
            s.vx_age_s,
            s.omega_age_s,
        ) = (
            c[0][k],
            c[1][k],
            c[2][k],
            c[3][k],
            c[4][k],
            c[5][k],
            c[6][k],
            c[7][k],
            c[8][k],
            c[9][k],
            c[10][k],
            c[11][k],
        )
        yield s


def run_offline(estimator: Estimator, samples: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Loop :meth:`Estimator.step` over time series (replay, evaluation).

    ``samples``: keys = :class:`SensorSample` field names, arrays ``[T]`` (``[T, 4]`` for
    ``omega_radps``, ``deflection_m`` and ``omega_age_s``); ``brake_on``, ``brake_pressure_Pa``,
    ``deflection_m``, ``brake_valid`` and the ages may be left out (off, NaN, NaN, valid, 0: every
    value sampled on its tick). Continues from the estimator's current state (call ``reset()`` first
    for a fresh run). Returns one array per :class:`Estimate` field: ``[T]`` or ``[T, 4]``;
    ``state`` as int8 :class:`Mode` values.
    """
    n, cols = _columns(samples)
    proto = Estimate()
    out: dict[str, np.ndarray] = {}
    for name in ESTIMATE_FIELDS:
        v = getattr(proto, name)
        if isinstance(v, np.ndarray):
            out[name] = np.empty((n, 4), dtype=v.dtype)
        elif name == "state":
            out[name] = np.empty(n, dtype=np.int8)
        else:
            out[name] = np.empty(
                n,
                dtype=bool if isinstance(v, bool) else (np.int32 if isinstance(v, int) else float),
            )
    scalars = [(name, out[name]) for name in ESTIMATE_FIELDS if name not in _WHEEL_FIELDS]
    wheels = [(name, out[name]) for name in _WHEEL_FIELDS]
    step = estimator.step
    for k, s in enumerate(_iter_samples(n, cols)):
        e = step(s)
        for name, arr in scalars:
            arr[k] = getattr(e, name)
        for name, arr in wheels:
            arr[k] = getattr(e, name)
    return out


def extract_windows(
    vehicle: VehicleParams,
    samples: Mapping[str, np.ndarray],
    config: EstimatorConfig | None = None,
    mass_kg: float | None = None,
    tire_map: TireMap | None = None,
) -> dict[str, Any]:
    """ANN training features from one simulated run, produced exactly as the live estimator produces
    them.

    Runs a fresh :class:`Estimator` (friction stand-in: the windows do not depend on the ANN) over
    ``samples`` (as in :func:`run_offline`) and collects every completed window with a non-zero mean
    deceleration. ``mass_kg`` replaces the estimated mass in the features (e.g. the true mass of the
    run). Returns ``index [W]`` (tick index of the window's last sample, to look up labels in the
    run's arrays), ``t_s [W]`` (its data time), ``n_samples`` (samples per window, scalar), ``v0_mps
    [W]``, ``decel_mps2 [W]``, ``slip [W, 4]``, ``mass_kg [W]`` and ``x [W, 4, 4]`` (float32,
    normalised with ``DEFAULT_FEATURES``).
    """
    est = Estimator(vehicle, config, ann=ConstantFriction(1.0), tire_map=tire_map)
    n, cols = _columns(samples)
    rows_k, rows_t, rows_v0, rows_dv, rows_s, rows_m = [], [], [], [], [], []
    avg = est.averager
    for k, s in enumerate(_iter_samples(n, cols)):
        e = est.step(s)
        if e.window_ready:
            rows_k.append(k)
            rows_t.append(e.t_s)
            rows_v0.append(avg.out_v0)
            rows_dv.append(avg.out_decel)
            rows_s.append(list(avg.out_slip))
            rows_m.append(e.mass_kg if mass_kg is None else float(mass_kg))
    v0 = np.array(rows_v0, dtype=float)
    dv = np.array(rows_dv, dtype=float)
    slip = np.array(rows_s, dtype=float).reshape(-1, 4)
    m = np.array(rows_m, dtype=float)
    return {
        "index": np.array(rows_k, dtype=np.int64),
        "t_s": np.array(rows_t, dtype=float),
        "n_samples": np.int64(avg.n),
        "v0_mps": v0,
        "decel_mps2": dv,
        "slip": slip,
        "mass_kg": m,
        "x": ann_inputs(v0, dv, slip, m, DEFAULT_FEATURES),
    }
