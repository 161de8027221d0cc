"""The CommonRoad multi-body plant: a vehicle model nobody here wrote, to evaluate brakesense on.

brakesense's own simulator (:mod:`brakesense.sim.engine`) shares its tire file, its ABS and its
load-transfer structure with the estimator, so figures measured on it flatter the estimator. This
plant shares none of them. Its core is the multi-body model of the CommonRoad vehicle models (PyPI
``commonroad-vehicle-models``, TUM; 29 states: sprung mass in roll, pitch and heave, front and rear
unsprung masses with their own roll and heave, compliant joints, four wheel spins, its own Magic
Formula tire with combined slip and camber), integrated as the package ships it. It is wrapped with
what it lacks for braking studies, each part written for this plant and unlike the simulator's:

- **brakes**: per-wheel torque from wheel-cylinder pressure; the hydraulic line is a transport
  delay, a first-order lag and rate limits of the valves (:class:`Hydraulics`);
- **road friction per wheel** in time and by side: each wheel's tire gets its peak coefficients
  ``p_dx1`` and ``p_dy1`` set to the road mu (the Magic Formula's friction scaling: the slip
  stiffness stays);
- **ABS** as a production unit works (:class:`AbsParams`): it does not know the car's speed (a
  reference speed from the wheel speeds), it phases on wheel deceleration and slip thresholds
  (build, hold, dump, hold, stepped reapply), and every wheel is controlled on its own (no
  select-low);
- **strut deflections that grow with payload**: the multi-body model sets each spring's preload to
  the loaded car's static load, so its suspension travel is zero at rest whatever the load; the
  sensor here reads the spring's compression from its free length, the static load over the rate
  plus that travel;
- **ESC-like sensors** of its own (:class:`SensorParams`): wheel speeds averaged over a tooth-period
  window with pitch jitter, accelerometers and yaw rate with a per-run bias, quantised as an ESC
  puts them on the bus.

The package's model is in SAE axes (y right, z down, yaw clockwise positive); the plant converts to
brakesense's ISO axes (y left, yaw counter-clockwise positive) at its boundary. Its "left front"
wheel is brakesense's FL.

Manoeuvres are brakesense scenario runs (:class:`~brakesense.sim.scenario.RunSpec`): the driver,
steering, road and sensor options are taken as they are; the car is the plant's parameter set (1:
Ford Escort, 3: VW Vanagon), loaded with the run's payload. :func:`vehicle_file_text` and
:func:`tire_file_text` describe a parameter set as a brakesense vehicle file and PAC2002 tire file
from the parameter set alone (the shipped ``commonroad_*`` vehicles; regenerate with ``brakesense
commonroad-car N --out DIR``).

The plant is an evaluation tool: never trained on, nothing in the estimator is tuned to it.
"""

from __future__ import annotations

import logging
import math
import types
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from brakesense.errors import ConfigError
from brakesense.sim.engine import RunResult, true_sensor_channels, truth_channels
from brakesense.sim.scenario import AbsTuning, DriverSegment, RunSpec
from brakesense.units import BAR, G

log = logging.getLogger(__name__)

PARAMETER_SETS = {1: "Ford Escort", 3: "VW Vanagon"}
VEHICLE_NAMES = {1: "commonroad_ford_escort", 3: "commonroad_vw_vanagon"}
N_STATES = 29
I_VX, I_YAW_RATE, I_ROLL, I_PITCH, I_VY = 3, 5, 6, 8, 10
I_OMEGA = 23  # 23..26: LF, RF, LR, RR wheel spin
STOP_SPEED_MPS = 0.3


@dataclass(frozen=True)
class Hydraulics:
    """Brake line and calipers of the plant: delay, lag, valve rate limits, torque per pressure."""

    delay_s: float = 0.004  # pressure wave and valve response
    lag_front_s: float = 0.045
    lag_rear_s: float = 0.035
    build_rate_max_Pa_s: float = 1500.0 * BAR  # inlet valve open
    dump_rate_Pa_s: float = 1800.0 * BAR  # outlet valve open, pump running
    # the pressure at which the brakes give the parameter set's a_max
    full_pressure_Pa: float = 150.0 * BAR


@dataclass(frozen=True)
class AbsParams:
    """A per-wheel ABS in the way production units work (phases on wheel deceleration and slip)."""

    loop_s: float = 0.005  # control period of the ABS unit
    decel_threshold_mps2: float = 16.0  # -a: a wheel decelerating faster than this is about to lock
    accel_threshold_mps2: float = 6.0  # +a: a wheel re-accelerating faster than this is recovering
    slip_threshold: float = 0.09  # lambda_1: dump above this slip against the reference speed
    slip_min: float = 0.02  # below this slip a wheel is never held
    step_build_s: float = 0.005  # stepped reapply: inlet valve open this long ...
    step_hold_s: float = 0.015  # ... then closed this long
    step_rate_Pa_s: float = 800.0 * BAR
    dump_min_s: float = 0.005  # an outlet-valve opening lasts at least one loop
    recover_wait_s: float = 0.02  # a wheel that has not re-accelerated by then gets another dump
    min_speed_mps: float = 1.5  # below this the ABS hands the brakes back to the driver
    ref_decel_max_mps2: float = 12.0  # the reference speed never falls faster than this
    filter_s: float = 0.004  # wheel-acceleration filter time constant


@dataclass(frozen=True)
class SensorParams:
    """The plant's sensor set: (noise std, quantum) in SI units; biases drawn once per run."""

    # tooth-period measurement window (averages the wheel speed over it)
    wheel_window_s: float = 0.004
    wheel_noise_radps: float = 0.03
    wheel_jitter_rel: float = 0.002  # tooth-pitch error: noise proportional to speed
    wheel_quantum_radps: float = 0.02
    accel_noise_mps2: float = 0.06
    accel_bias_mps2: float = 0.04  # std of the per-run bias
    accel_quantum_mps2: float = 0.01
    yaw_noise_radps: float = 0.003
    yaw_bias_radps: float = 0.002
    yaw_quantum_radps: float = 0.001
    swa_noise_rad: float = math.radians(0.05)
    swa_quantum_rad: float = math.radians(0.1)
    vx_noise_mps: float = 0.04
    vx_quantum_mps: float = 0.01 / 3.6
    pressure_noise_Pa: float = 0.4 * BAR
    pressure_quantum_Pa: float = 0.2 * BAR
    defl_noise_m: float = 0.0003
    defl_quantum_m: float = 0.0001


@dataclass(frozen=True)
class DriverParams:
    """The plant's driver: a speed controller, and a lane keeper for hold_heading runs."""

    speed_kp: float = 0.8  # [m/s^2 per m/s]
    speed_ki: float = 0.15
    drive_accel_max_mps2: float = 3.5
    drive_power_max_W: float = 80.0e3
    heading_gain: float = 5.0  # [rad SWA / rad heading]
    yaw_rate_gain: float = 1.0  # [rad SWA / (rad/s)]
    swa_limit_rad: float = math.radians(200.0)
    steering_ratio: float = 16.0


@dataclass(frozen=True)
class PlantOptions:
    parameter_set: int = 1
    dt_s: float = 0.001
    hydraulics: Hydraulics = field(default_factory=Hydraulics)
    abs: AbsParams = field(default_factory=AbsParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    driver: DriverParams = field(default_factory=DriverParams)


def _require_package():
    try:
        from vehiclemodels import vehicle_dynamics_mb
        from vehiclemodels.vehicle_parameters import setup_vehicle_parameters
    except ImportError as exc:  # an optional extra: the daemon never needs it
        raise ConfigError(
            "the CommonRoad plant needs the package commonroad-vehicle-models: "
            "pip install 'brakesense[plant]' (tools/setup.sh installs it)"
        ) from exc
    return vehicle_dynamics_mb, setup_vehicle_parameters


def parameters(parameter_set: int):
    """The package's parameter set (1: Ford Escort, 3: VW Vanagon)."""
    if parameter_set not in PARAMETER_SETS:
        raise ConfigError(
            f"CommonRoad parameter set {parameter_set}: use one of "
            + ", ".join(f"{k} ({v})" for k, v in PARAMETER_SETS.items())
        )
    _, setup = _require_package()
    return setup(vehicle_id=parameter_set)


# --- the car as brakesense describes it
# ----------------------------------------------------------------
def brake_gains_Nm_per_Pa(p, hyd: Hydraulics = Hydraulics()) -> tuple[float, float]:
    """(front, rear) brake torque per wheel and wheel-cylinder pressure: the parameter set's
    deceleration limit ``a_max`` at ``full_pressure_Pa``, split front/rear by its brake split
    ``T_sb``."""
    total = p.m * p.R_w * p.longitudinal.a_max / hyd.full_pressure_Pa
    return p.T_sb * total / 2.0, (1.0 - p.T_sb) * total / 2.0


def _cg_offset_m(p) -> float:
    """x of the whole car's CG ahead of the sprung CG (the unsprung masses sit at the axles)."""
    return (p.m_uf * p.a - p.m_ur * p.b) / p.m


def vehicle_file_text(parameter_set: int, options: PlantOptions | None = None) -> str:
    """A brakesense vehicle file for the parameter set, from its parameters (and the plant's brakes,
    drive and steering ratio, which the parameter set does not hold) alone; ``s0_mm`` is left to
    ``calibrate``."""
    o = options or PlantOptions(parameter_set=parameter_set)
    p = parameters(parameter_set)
    x_cg = _cg_offset_m(p)
    gf, gr = brake_gains_Nm_per_Pa(p, o.hydraulics)
    lag = 0.5 * (o.hydraulics.lag_front_s + o.hydraulics.lag_rear_s) + o.hydraulics.delay_s
    name = VEHICLE_NAMES[parameter_set]
    h_u = p.R_w  # unsprung CG at the wheel centre
    iy_total = p.I_y_s  # the sprung pitch inertia about its own CG, as the vehicle file wants it

    def f(v: float, nd: int = 4) -> str:
        return f"{round(float(v), nd)!r}"

    rows = [
        f"# CommonRoad parameter set {parameter_set} ({PARAMETER_SETS[parameter_set]}) as "
        "brakesense sees it.",
        "# Written from the parameter set alone by `brakesense commonroad-car "
        f"{parameter_set} --out DIR` (brakesense.sim.commonroad.vehicle_file_text).",
        "# The set has no brakes, drive or steering ratio: those are the CommonRoad plant's (its "
        "Hydraulics,",
        "# DriverParams). It has no rolling resistance or drag either. Its strut rates act at the "
        "wheel (e = 1).",
        "# s0_mm is computed by `brakesense calibrate` (or `brakesense vehicle-calibrate`).",
        "[vehicle]",
        f'name = "{name}"',
        f"m_empty_kg = {f(p.m, 2)}",
        f"m_unsprung_kg = [{f(p.m_uf / 2)}, {f(p.m_uf / 2)}, {f(p.m_ur / 2)}, {f(p.m_ur / 2)}]",
        f"lf_m = {f(p.a - x_cg)}",
        f"lr_m = {f(p.b + x_cg)}",
        f"hc_m = {f(p.h_cg)}",
        f"h_unsprung_m = {f(h_u)}",
        f"tf_m = {f(p.T_f)}",
        f"tr_m = {f(p.T_r)}",
        f"iz_kgm2 = {f(p.I_z, 1)}",
        f"ix_sprung_kgm2 = {f(p.I_Phi_s, 1)}",
        f"iy_sprung_kgm2 = {f(iy_total, 1)}",
        f"k_spring_N_per_m = [{f(p.K_sf, 1)}, {f(p.K_sf, 1)}, {f(p.K_sr, 1)}, {f(p.K_sr, 1)}]",
        "e_projection = [1.0, 1.0, 1.0, 1.0]",
        "s0_mm = [0.0, 0.0, 0.0, 0.0]  # brakesense vehicle-calibrate --write THIS_FILE",
        f"c_damper_Ns_per_m = [{f(p.K_sdf, 1)}, {f(p.K_sdf, 1)}, {f(p.K_sdr, 1)}, {f(p.K_sdr, 1)}]",
        f"r_eff_m = {f(p.R_w)}",
        f"j_wheel_kgm2 = {f(p.I_y_w)}",
        f"brake_gain_front_Nm_per_bar = {f(gf * BAR)}",
        f"brake_gain_rear_Nm_per_bar = {f(gr * BAR)}",
        f"brake_lag_s = {f(lag)}",
        f"drive_torque_max_Nm = {f(p.m * p.R_w * o.driver.drive_accel_max_mps2, 1)}",
        f"drive_power_max_W = {f(o.driver.drive_power_max_W, 1)}",
        f"drive_front_share = {f(p.T_se)}",
        f"steering_ratio = {f(o.driver.steering_ratio)}",
        "rolling_resistance = 0.0",
        "cd_a_m2 = 0.0",
        "air_density_kg_m3 = 1.2",
        f'tire_file = "{name}.tir"',
    ]
    return "\n".join(rows) + "\n"


def tire_file_text(parameter_set: int) -> str:
    """The parameter set's tire as a PAC2002 ``.tir`` file. The set's formulas have no load
    dependence (no ``*2``/``*3`` terms) and a cornering stiffness linear in Fz, which PAC2002 writes
    as ``PKY1 Fz0 sin(2 atan(Fz / (PKY2 Fz0)))``: ``PKY2 = 10`` makes that linear to 1 % up to
    Fz0."""
    p = parameters(parameter_set).tire
    fz0 = 4000.0
    pky2 = 10.0
    entries = {
        "FNOMIN": fz0,
        "LFZO": 1.0,
        "UNLOADED_RADIUS": parameters(parameter_set).R_w,
        "PCX1": p.p_cx1,
        "PDX1": p.p_dx1,
        "PDX2": 0.0,
        "PEX1": p.p_ex1,
        "PEX2": 0.0,
        "PEX3": 0.0,
        "PEX4": 0.0,
        "PKX1": p.p_kx1,
        "PKX2": 0.0,
        "PKX3": 0.0,
        "PHX1": p.p_hx1,
        "PVX1": p.p_vx1,
        "PCY1": p.p_cy1,
        "PDY1": abs(p.p_dy1),
        "PDY2": 0.0,
        "PEY1": p.p_ey1,
        "PEY2": 0.0,
        "PEY3": 0.0,
        "PKY1": abs(p.p_ky1) * pky2 / 2.0,
        "PKY2": pky2,
    }
    lines = [
        "[MDI_HEADER]",
        "FILE_TYPE = 'tir'",
        "FILE_VERSION = 3.0",
        "FILE_FORMAT = 'ASCII'",
        f"$ CommonRoad parameter set {parameter_set} tire (vehiclemodels parameters_tire), as "
        "PAC2002",
        "[UNITS]",
        "LENGTH = 'meter'",
        "FORCE = 'newton'",
        "ANGLE = 'radian'",
        "MASS = 'kg'",
        "TIME = 'second'",
        "[MODEL]",
        "PROPERTY_FILE_FORMAT = 'PAC2002'",
        "[COEFFICIENTS]",
    ]
    lines += [f"{k:<24} = {v!r}" for k, v in entries.items()]
    return "\n".join(lines) + "\n"


# --- the multi-body model with per-wheel friction
# ------------------------------------------------------
class _WheelTires:
    """The tire module as one evaluation of the multi-body right-hand side sees it.

    The package's model calls each tire formula once per wheel in a fixed order (LF, RF, LR, RR)
    with one shared parameter object; this stand-in answers the k-th call of each formula with wheel
    k's parameters (its road friction) and remembers the forces, so the plant's truth is the forces
    that moved the car."""

    def __init__(self, module, tire) -> None:
        self._m = module
        self._base = tire
        self._wheel: list = [tire] * 4
        self._mu: tuple = ()
        self.record = False
        self.fz = [0.0] * 4
        self.fx = [0.0] * 4
        self.fy = [0.0] * 4
        self._n = [0, 0, 0, 0]

    def set_mu(self, mu: tuple[float, float, float, float]) -> None:
        if mu != self._mu:
            sign_y = 1.0 if self._base.p_dy1 >= 0 else -1.0
            self._wheel = [replace(self._base, p_dx1=float(m), p_dy1=sign_y * float(m)) for m in mu]
            self._mu = mu

    def begin(self, record: bool) -> None:
        self._n = [0, 0, 0, 0]
        self.record = record

    def _next(self, j: int) -> int:
        k = self._n[j]
        self._n[j] = k + 1
        return k & 3

    def formula_longitudinal(self, kappa, gamma, F_z, _p):
        k = self._next(0)
        if self.record:
            self.fz[k] = F_z
        return self._m.formula_longitudinal(kappa, gamma, F_z, self._wheel[k])

    def formula_lateral(self, alpha, gamma, F_z, _p):
        return self._m.formula_lateral(alpha, gamma, F_z, self._wheel[self._next(1)])

    def formula_longitudinal_comb(self, kappa, alpha, F0_x, _p):
        k = self._next(2)
        fx = self._m.formula_longitudinal_comb(kappa, alpha, F0_x, self._wheel[k])
        if self.record:
            self.fx[k] = fx
        return fx

    def formula_lateral_comb(self, kappa, alpha, gamma, mu_y, F_z, F0_y, _p):
        k = self._next(3)
        fy = self._m.formula_lateral_comb(kappa, alpha, gamma, mu_y, F_z, F0_y, self._wheel[k])
        if self.record:
            self.fy[k] = fy
        return fy


def multibody_rhs(tires: _WheelTires) -> Callable:
    """The package's ``vehicle_dynamics_mb`` bound to ``tires`` instead of its tire module (a new
    function object over the same code: the package itself is left as it is)."""
    mod, _ = _require_package()
    fn = mod.vehicle_dynamics_mb
    return types.FunctionType(
        fn.__code__,
        {**fn.__globals__, "tireModel": tires},
        fn.__name__,
        fn.__defaults__,
        fn.__closure__,
    )


@dataclass
class LoadedCar:
    """The parameter set with a payload: the package's parameter object plus what the plant
    derives."""

    p: object
    payload_kg: float
    preload_N: tuple[float, float, float, float]  # static spring force per corner
    x_wheel_m: tuple[float, float, float, float]  # wheel x from the loaded sprung CG


def load_car(
    parameter_set: int, payload_kg: float, payload_xyz_m: tuple[float, float, float]
) -> LoadedCar:
    """The parameter set carrying a point payload at (x from the empty car's CG, y, height above
    ground). The multi-body model is symmetric left/right, so a lateral payload offset is not
    represented."""
    base = parameters(parameter_set)
    x_cg = _cg_offset_m(base)
    px, _, pz = payload_xyz_m
    m_s0, pl = base.m_s, float(payload_kg)
    m_s = m_s0 + pl
    xp = px + x_cg  # payload x from the empty sprung CG
    dx = pl * xp / m_s  # the sprung CG moves forward by dx
    h_s = (m_s0 * base.h_s + pl * pz) / m_s
    p = replace(
        base,
        m=base.m + pl,
        m_s=m_s,
        a=base.a - dx,
        b=base.b + dx,
        h_s=h_s,
        h_cg=(base.m * base.h_cg + pl * pz) / (base.m + pl),
        I_y_s=base.I_y_s
        + m_s0 * (dx**2 + (base.h_s - h_s) ** 2)
        + pl * ((xp - dx) ** 2 + (pz - h_s) ** 2),
        I_Phi_s=base.I_Phi_s + m_s0 * (base.h_s - h_s) ** 2 + pl * (pz - h_s) ** 2,
        I_z=base.I_z + m_s0 * dx**2 + pl * (xp - dx) ** 2,
    )

    def corners(q) -> tuple[float, float, float, float]:
        f = q.m_s * G * q.b / (2.0 * (q.a + q.b))
        r = q.m_s * G * q.a / (2.0 * (q.a + q.b))
        return (f, f, r, r)

    return LoadedCar(p, pl, corners(p), (p.a, p.a, -p.b, -p.b))


def static_deflections_m(car: LoadedCar) -> np.ndarray:
    """Spring compression from free length at rest [m], per corner: static load over the spring
    rate."""
    p = car.p
    k = np.array([p.K_sf, p.K_sf, p.K_sr, p.K_sr])
    return np.asarray(car.preload_N) / k


def strut_travel_m(x: list[float], p) -> tuple[float, float, float, float]:
    """The model's suspension travel per corner (its z_S; spring force = preload - K z_S):
    compression positive. The same expressions as the package's ``z_S*`` terms."""
    c = (p.h_s - p.R_w + x[16] - x[11]) / math.cos(x[6]) - p.h_s + p.R_w + p.a * x[8]
    r = (p.h_s - p.R_w + x[21] - x[11]) / math.cos(x[6]) - p.h_s + p.R_w - p.b * x[8]
    rf, rr = 0.5 * (x[6] - x[13]) * p.T_f, 0.5 * (x[6] - x[18]) * p.T_r
    return (-(c + rf), -(c - rf), -(r + rr), -(r - rr))


def wheel_ground_speeds(x: list[float], p) -> tuple[float, float, float, float]:
    """Each wheel's ground speed along its heading, as the package's model computes it."""
    vx, r, vy, d = x[3], x[5], x[10], x[2]
    return (
        (vx + 0.5 * p.T_f * r) * math.cos(d) + (vy + p.a * r) * math.sin(d),
        (vx - 0.5 * p.T_f * r) * math.cos(d) + (vy + p.a * r) * math.sin(d),
        vx + 0.5 * p.T_r * r,
        vx - 0.5 * p.T_r * r,
    )


def equilibrium_state(p, vx_mps: float, init_mb: Callable) -> list[float]:
    """The package's initial state with the sprung mass at its static equilibrium: ``init_mb`` puts
    the unsprung masses where the tires carry the static load but leaves the sprung mass at zero
    height, so every spring starts 2 cm off its preload and the car would drop onto its springs in
    the first second."""
    x = [float(v) for v in init_mb([0.0, 0.0, 0.0, vx_mps, 0.0, 0.0, 0.0], p)]
    z_f, z_r = x[16], x[21]
    # SAE pitch (nose up positive) that levels both axles' springs
    pitch = (z_r - z_f) / (p.a + p.b)
    x[8] = pitch
    x[11] = z_f + p.a * pitch
    return x


# --- ABS
# -------------------------------------------------------------------------------------------------
BUILD, HOLD_DECEL, DUMP, HOLD_RECOVER, STEP = 0, 1, 2, 3, 4


class Abs:
    """Four independent wheel controllers of one ABS unit, run every ``loop_s``."""

    def __init__(self, prm: AbsParams, r_w: float) -> None:
        self.prm, self.r_w = prm, r_w
        self.phase = [BUILD] * 4
        self.v_ref = 0.0
        self.v_prev: list[float] | None = None
        self.a_w = [0.0] * 4
        self.step_t = [0.0] * 4

    def update(self, omega: list[float], braking: bool, dt: float) -> list[str]:
        """Valve command per wheel: ``"follow"`` (the driver's pressure), ``"hold"``, ``"dump"``,
        ``"step"``."""
        prm = self.prm
        v = [self.r_w * w for w in omega]
        if self.v_prev is None:
            self.v_prev = v
        k = dt / (prm.filter_s + dt)
        self.a_w = [a + k * ((vi - vp) / dt - a) for a, vi, vp in zip(self.a_w, v, self.v_prev)]
        self.v_prev = v
        self.v_ref = max(max(v), self.v_ref - prm.ref_decel_max_mps2 * dt)
        if not braking or self.v_ref < prm.min_speed_mps:
            self.phase = [BUILD] * 4
            self.v_ref = max(v)
            return ["follow"] * 4
        out = []
        for i in range(4):
            slip = (self.v_ref - v[i]) / max(self.v_ref, 0.1)
            out.append(self._wheel(i, slip, self.a_w[i], dt))
        return out

    def _wheel(self, i: int, slip: float, a_w: float, dt: float) -> str:
        """One wheel's phase: build while stable; hold when it decelerates past -a; dump once its
        slip passes lambda_1; hold while it recovers (dump again if it does not re-accelerate past
        +a and its slip stays high); then reapply in steps until it decelerates past -a again."""
        prm, ph = self.prm, self.phase[i]
        self.step_t[i] += dt
        unstable = a_w < -prm.decel_threshold_mps2 and slip > prm.slip_min
        if ph in (BUILD, STEP) and unstable:
            ph, self.step_t[i] = HOLD_DECEL, 0.0
        elif ph in (BUILD, STEP) and slip > prm.slip_threshold:
            ph, self.step_t[i] = DUMP, 0.0
        elif ph == HOLD_DECEL:
            if slip > prm.slip_threshold:
                ph, self.step_t[i] = DUMP, 0.0
            elif a_w > -prm.decel_threshold_mps2:
                ph, self.step_t[i] = STEP, 0.0
        # until the wheel re-accelerates, or has stopped decelerating at a small slip
        elif ph == DUMP:
            recovering = a_w > prm.accel_threshold_mps2 or (
                a_w > -prm.decel_threshold_mps2 and slip < prm.slip_threshold
            )
            if recovering and self.step_t[i] >= prm.dump_min_s:
                ph, self.step_t[i] = HOLD_RECOVER, 0.0
        elif ph == HOLD_RECOVER:
            if a_w < prm.accel_threshold_mps2 and slip < prm.slip_threshold:
                ph, self.step_t[i] = STEP, 0.0
            elif (
                a_w < prm.accel_threshold_mps2
                and slip > prm.slip_threshold
                and self.step_t[i] >= prm.recover_wait_s
            ):
                ph, self.step_t[i] = DUMP, 0.0
        self.phase[i] = ph
        if ph == DUMP:
            return "dump"
        if ph == STEP:
            period = prm.step_build_s + prm.step_hold_s
            return "step" if (self.step_t[i] % period) < prm.step_build_s else "hold"
        return "hold" if ph in (HOLD_DECEL, HOLD_RECOVER) else "follow"


# --- one run
# -----------------------------------------------------------------------------------------------
def _mu_at(
    spec: RunSpec, t: float, dist: float, x_wheel: tuple
) -> tuple[float, float, float, float]:
    mu = list(spec.mu0)
    for c in spec.mu_changes:
        if t >= c.t_s:
            mu = [c.mu[i] if c.mask[i] else mu[i] for i in range(4)]
    for pa in spec.mu_patches:
        for i in range(4):
            if pa.mask[i] and pa.start_m <= dist + x_wheel[i] < pa.end_m:
                mu[i] = pa.mu
    return (mu[0], mu[1], mu[2], mu[3])


_RECORDED = (
    "vx",
    "ax",
    "ay",
    "yaw_rate",
    "swa",
    "omega",
    "p_cmd",
    "pw",
    "defl",
    "fx",
    "fy",
    "fz",
    "mu",
    "slip",
    "kappa",
    "dist",
    "abs_active",
    "attitude",
)


@dataclass
class _Carry:
    """What a run carries from one tick to the next besides the model's state."""

    p_hist: list[float]  # master pressures on their way down the brake line, oldest first
    pw: list[float] = field(default_factory=lambda: [0.0] * 4)  # wheel-cylinder pressures
    abs_cmd: list[str] = field(default_factory=lambda: ["follow"] * 4)  # held between ABS loops
    integ: float = 0.0  # the speed controller's integral
    heading: float = 0.0  # ISO, for the lane keeper
    dist: float = 0.0
    halted_at: float = math.inf  # when the car first stood still under braking


def _brake_command(s: DriverSegment, t: float) -> float:
    """The driver's master-cylinder pressure: a brake segment's pressure reached over its ramp."""
    if s.action != "brake":
        return 0.0
    frac = 1.0 if s.ramp_s <= 0 else min(max((t - s.t_s) / s.ramp_s, 0.0), 1.0)
    return s.pressure_Pa * frac


def _substeps(vx: float) -> int:
    """RK4 substeps per tick: the wheel-spin time constant I v / (Kx R^2) shrinks with speed."""
    return 1 if vx > 10.0 else 2 if vx > 4.0 else 4 if vx > 1.5 else 8 if vx > 0.5 else 16


class _Run:
    def __init__(self, spec: RunSpec, o: PlantOptions) -> None:
        _require_package()  # the one-line error naming the extra, before any import below can fail
        self.spec, self.o = spec, o
        payload = spec.mass_kg - parameters(o.parameter_set).m
        if payload < -1.0:
            raise ConfigError(
                f"{spec.name}: mass {spec.mass_kg:.1f} kg is below the empty "
                f"{PARAMETER_SETS[o.parameter_set]} ({parameters(o.parameter_set).m:.1f} kg); "
                f"run scenarios retargeted to the plant's car (brakesense.sim.scenario.for_vehicle)"
            )
        self.car = load_car(o.parameter_set, max(payload, 0.0), spec.payload_position_m)
        p = self.car.p
        self.p = p
        import vehiclemodels.utils.tire_model as tire_module
        from vehiclemodels.init_mb import init_mb

        self.tires = _WheelTires(tire_module, p.tire)
        self.rhs = multibody_rhs(self.tires)
        self.x = equilibrium_state(p, spec.initial_speed_mps, init_mb)
        self.pitch0 = equilibrium_state(
            load_car(o.parameter_set, 0.0, (0.0, 0.0, 0.0)).p, 0.0, init_mb
        )[I_PITCH]
        gf, gr = brake_gains_Nm_per_Pa(parameters(o.parameter_set), o.hydraulics)
        self.gain = (gf, gf, gr, gr)
        self.abs = Abs(o.abs, p.R_w)
        # ticks on which a car sliding at walking pace was taken as stopped
        self.stopped_sliding = 0
        hyd = o.hydraulics
        self.lags = (hyd.lag_front_s, hyd.lag_front_s, hyd.lag_rear_s, hyd.lag_rear_s)
        self.abs_every = max(1, int(round(o.abs.loop_s / o.dt_s)))  # ticks per ABS loop
        self.preload_defl = static_deflections_m(self.car)

    def _traction_share(self, x: list[float]) -> float:
        """Traction control: the share of the requested drive the driven wheels get, falling from 1
        at 5 % drive slip to 0 at 10 % (the package's model spins an open-differential wheel up
        without it)."""
        p = self.p
        driven = (0, 1) if p.T_se >= 0.5 else (2, 3)
        v = max(x[I_VX], 1.0)
        slip = max((p.R_w * x[I_OMEGA + i] - x[I_VX]) / v for i in driven)
        return min(max(1.0 - (slip - 0.05) / 0.05, 0.0), 1.0)

    def _deriv(self, x: list[float], u: list[float], t_brake: tuple, record: bool) -> list[float]:
        self.tires.begin(record)
        f = self.rhs(list(x), u, self.p)
        iw = 1.0 / self.p.I_y_w
        for i in range(4):
            w = x[I_OMEGA + i]
            # brake torque opposes the spin; a stopped wheel is held (the package zeroes negative
            # spin)
            f[I_OMEGA + i] -= t_brake[i] * iw if w > 0.0 else 0.0
        return f

    def _step(self, u: list[float], t_brake: tuple, dt: float) -> None:
        x = self.x
        n = _substeps(x[I_VX])
        h = dt / n
        for s in range(n):
            k1 = self._deriv(x, u, t_brake, record=s == 0)
            x2 = [a + 0.5 * h * b for a, b in zip(x, k1)]
            k2 = self._deriv(x2, u, t_brake, False)
            x3 = [a + 0.5 * h * b for a, b in zip(x, k2)]
            k3 = self._deriv(x3, u, t_brake, False)
            x4 = [a + h * b for a, b in zip(x, k3)]
            k4 = self._deriv(x4, u, t_brake, False)
            x = [
                a + h / 6.0 * (b + 2.0 * c + 2.0 * d + e)
                for a, b, c, d, e in zip(x, k1, k2, k3, k4)
            ]
            for i in range(I_OMEGA, I_OMEGA + 4):
                x[i] = max(x[i], 0.0)
        self.x = x

    # one loop over time, in the order the car's systems act
    def run(self) -> RunResult:
        spec, dt = self.spec, self.o.dt_s
        steps = int(round(spec.duration_s / dt)) + 1
        st = _Carry(p_hist=[0.0] * max(1, int(round(self.o.hydraulics.delay_s / dt))))
        rec: dict[str, list] = {k: [] for k in _RECORDED}
        k_end = steps
        for k in range(steps):
            t = k * dt
            x = self.x
            s = self._segment(t)
            p_cmd = _brake_command(s, t)
            a_drive, st.integ = self._drive(s, x, st.integ)
            yaw_iso = -x[I_YAW_RATE]  # this tick's, before a stopped car's yaw rate is zeroed
            swa, steer_rate = self._steering(t, st.heading, yaw_iso)
            mu = _mu_at(spec, t, st.dist, self.car.x_wheel_m)
            self.tires.set_mu(mu)
            t_brake = self._brakes(k, p_cmd, st)
            kinematic = self._walking_pace(s, x[I_VX])
            x0 = self._advance([steer_rate, a_drive], t_brake)
            self._record(rec, x0, kinematic, swa, p_cmd, mu, st)
            st.heading += dt * yaw_iso
            st.dist += max(x0[I_VX], 0.0) * dt
            if self.x[I_VX] < 0.0:
                self.x[I_VX] = 0.0
            if self._run_ends(s, t, st):
                k_end = k + 1
                break
        return self._result(rec, k_end)

    def _segment(self, t: float) -> DriverSegment:
        """The driver segment in force at t (the first one before it starts)."""
        driver = self.spec.driver
        seg = (
            max(i for i, s in enumerate(driver) if s.t_s <= t + 1e-12) if driver[0].t_s <= t else 0
        )
        return driver[seg]

    def _drive(self, s: DriverSegment, x: list[float], integ: float) -> tuple[float, float]:
        """(drive acceleration, speed controller's integral): PI on the segment's target speed,
        within the acceleration and power limits and traction control; no drive outside "speed"
        segments."""
        drv, p = self.o.driver, self.p
        if s.action != "speed":
            return 0.0, 0.0
        vx = x[I_VX]
        err = s.target_mps - vx
        a_req = drv.speed_kp * err + drv.speed_ki * integ
        a_lim = min(drv.drive_accel_max_mps2, drv.drive_power_max_W / (p.m * max(vx, 1.0)))
        a_drive = min(max(a_req, 0.0), a_lim) * self._traction_share(x)
        if 0.0 < a_req < a_lim:  # anti-windup: integrate only inside the limits
            integ += err * self.o.dt_s
        return a_drive, integ

    def _steering(self, t: float, heading: float, yaw_iso: float) -> tuple[float, float]:
        """(steering-wheel angle, ISO: left positive; the model's steer-rate input, SAE): the
        run's profile plus, on hold_heading runs, the lane keeper's counter-steer."""
        drv = self.o.driver
        swa = float(np.interp(t, self.spec.steer_t_s, self.spec.steer_swa_rad))
        if self.spec.hold_heading:
            corr = -(drv.heading_gain * heading + drv.yaw_rate_gain * yaw_iso)
            swa += min(max(corr, -drv.swa_limit_rad), drv.swa_limit_rad)
        delta_cr = -swa / drv.steering_ratio  # SAE: right positive
        return swa, (delta_cr - self.x[2]) / self.o.dt_s

    def _brakes(self, k: int, p_cmd: float, st: _Carry) -> tuple[float, ...]:
        """Brake torque per wheel: the ABS's valve commands (once per ABS loop) applied to the
        delayed, lagged and rate-limited line pressure; updates st.pw and st.abs_cmd."""
        hyd, dt, pw = self.o.hydraulics, self.o.dt_s, st.pw
        if k % self.abs_every == 0:
            st.abs_cmd = self.abs.update(
                self.x[I_OMEGA : I_OMEGA + 4],
                p_cmd > 0.0 and self.spec.abs_enabled,
                self.abs_every * dt,
            )
        st.p_hist.append(p_cmd)
        p_line = st.p_hist.pop(0)
        for i in range(4):
            lagged = pw[i] + dt / self.lags[i] * (p_line - pw[i])
            lagged = min(
                max(lagged, pw[i] - hyd.dump_rate_Pa_s * dt),
                pw[i] + hyd.build_rate_max_Pa_s * dt,
            )
            c = st.abs_cmd[i]
            if c == "dump":
                pw[i] = max(pw[i] - hyd.dump_rate_Pa_s * dt, 0.0)
            elif c == "hold":
                pw[i] = min(pw[i], lagged)
            elif c == "step":
                pw[i] = min(pw[i] + self.o.abs.step_rate_Pa_s * dt, max(lagged, pw[i]), p_line)
            else:
                pw[i] = max(lagged, 0.0)
        return tuple(self.gain[i] * pw[i] for i in range(4))

    def _walking_pace(self, s: DriverSegment, vx: float) -> bool:
        """Whether the car is at walking pace, where the package's model is not used as it is
        (then a car braking or coasting is put at rest, and the wheels roll with the car)."""
        # at walking pace the package switches to a kinematic model driven by the acceleration
        # input: a braked car below it has stopped
        # the package's slips divide by each wheel's ground speed, zero for a wheel of a car
        # that yaws at walking pace; a car braking or coasting that slowly is taken as stopped
        kinematic = abs(vx) < 0.1 or (s.action != "speed" and vx < STOP_SPEED_MPS)
        if kinematic and (s.action != "speed"):
            self.x[I_VX] = 0.0
            self.x[I_VY] = 0.0
            self.x[I_YAW_RATE] = 0.0
        if kinematic:  # no tire forces there: the wheels roll with the car, not spin up freely
            for i in range(4):
                self.x[I_OMEGA + i] = max(self.x[I_VX], 0.0) / self.p.R_w
        return kinematic

    def _advance(self, u: list[float], t_brake: tuple) -> list[float]:
        """One tick of the model; returns the state it started from."""
        x0 = list(self.x)
        try:
            self._step(u, t_brake, self.o.dt_s)
        except ZeroDivisionError:
            # a wheel's ground speed reached zero while the car still moves: the package's slip
            # is undefined there (a car sliding sideways at walking pace); it is taken as
            # stopped
            self.x = list(x0)
            for i in (I_VX, I_VY, I_YAW_RATE, *range(I_OMEGA, I_OMEGA + 4)):
                self.x[i] = 0.0
            self.stopped_sliding += 1
        return x0

    def _body_accel(self, x0: list[float], kinematic: bool) -> tuple[float, float]:
        """(ax, ay ISO) of the tick from the tire forces recorded at its start (at walking pace:
        the speed change, the model having no tire forces there)."""
        p, fx, fy, d = self.p, self.tires.fx, self.tires.fy, x0[2]
        sum_x = fx[2] + fx[3] + (fx[0] + fx[1]) * math.cos(d) - (fy[0] + fy[1]) * math.sin(d)
        sum_y = fy[2] + fy[3] + (fy[0] + fy[1]) * math.cos(d) + (fx[0] + fx[1]) * math.sin(d)
        if kinematic:
            sum_x, sum_y = p.m * (self.x[I_VX] - x0[I_VX]) / self.o.dt_s, 0.0
        return sum_x / p.m, -sum_y / p.m

    def _record(
        self,
        rec: dict[str, list],
        x0: list[float],
        kinematic: bool,
        swa: float,
        p_cmd: float,
        mu: tuple[float, float, float, float],
        st: _Carry,
    ) -> None:
        """What the car did this tick (its state at the start, the forces recorded there)."""
        p, tr = self.p, self.tires
        ax, ay_iso = self._body_accel(x0, kinematic)
        vw = wheel_ground_speeds(x0, p)
        omega = x0[I_OMEGA : I_OMEGA + 4]
        v_roll = [p.R_w * w for w in omega]
        travel = strut_travel_m(x0, p)
        rec["vx"].append(x0[I_VX])
        rec["ax"].append(ax)
        rec["ay"].append(ay_iso)
        rec["yaw_rate"].append(-x0[I_YAW_RATE])
        rec["swa"].append(swa)
        rec["omega"].append(omega)
        rec["p_cmd"].append(p_cmd)
        rec["pw"].append(list(st.pw))
        rec["defl"].append([self.preload_defl[i] + travel[i] for i in range(4)])
        rec["fx"].append(list(tr.fx) if not kinematic else [0.0] * 4)
        rec["fy"].append([-v for v in tr.fy] if not kinematic else [0.0] * 4)
        rec["fz"].append(list(tr.fz))
        rec["mu"].append(list(mu))
        rec["kappa"].append([(v_roll[i] - vw[i]) / max(abs(vw[i]), 1.0) for i in range(4)])
        rec["slip"].append(
            [
                (v_roll[i] - vw[i]) / max(v_roll[i], vw[i], 0.1)
                if max(v_roll[i], vw[i]) > 0.1
                else 0.0
                for i in range(4)
            ]
        )
        rec["dist"].append(st.dist)
        rec["abs_active"].append([c != "follow" for c in st.abs_cmd])
        rec["attitude"].append([x0[I_PITCH], x0[I_ROLL]])

    def _run_ends(self, s: DriverSegment, t: float, st: _Carry) -> bool:
        """Notes when the car first stands still under braking; true once the run has asked to
        stop that long after."""
        if s.action == "brake" and self.x[I_VX] < 0.02 and not math.isfinite(st.halted_at):
            st.halted_at = t
        stop_after = self.spec.stop_after_halt_s
        return stop_after is not None and t >= st.halted_at + stop_after

    def _result(self, rec: dict[str, list], n: int) -> RunResult:
        spec, dt = self.spec, self.o.dt_s
        d = {k: np.asarray(v[:n], dtype=float) for k, v in rec.items()}
        pitch, roll = d["attitude"][:, 0], d["attitude"][:, 1]
        # accelerometers on the sprung mass, zeroed on the empty car at rest (as the simulator's and
        # a car's factory calibration are): gravity along the tilted axes, SAE pitch nose up and
        # roll right side down positive
        true_sensors = true_sensor_channels(
            d, d["ax"] + G * np.sin(pitch - self.pitch0), d["ay"] + G * np.sin(roll)
        )
        truth = truth_channels(d, spec.mass_kg) | {"pitch_rad": pitch, "roll_rad": roll}
        return RunResult(
            spec,
            np.arange(n) * dt,
            true_sensors,
            truth,
            {
                "name": spec.name,
                "mass_kg": spec.mass_kg,
                "dt_s": dt,
                "plant": "commonroad",
                "parameter_set": self.o.parameter_set,
                "stopped_sliding_ticks": self.stopped_sliding,
            },
        )


# --- sensors
# -----------------------------------------------------------------------------------------------
def apply_sensors(
    true: dict[str, np.ndarray], spec: RunSpec, prm: SensorParams, dt: float, run_index: int
) -> dict[str, np.ndarray]:
    """The plant's sensor view of the true signals (exact copies when the run has noise off)."""
    if not spec.sensors.noise:
        return {k: np.array(v, dtype=float) for k, v in true.items()}
    # another stream than the simulator's
    rng = np.random.default_rng([spec.sensors.seed, run_index, 0xC0])

    def q(x: np.ndarray, quantum: float) -> np.ndarray:
        return np.round(x / quantum) * quantum

    n_win = max(1, int(round(prm.wheel_window_s / dt)))
    om = np.asarray(true["omega_radps"], dtype=float)
    c = np.cumsum(np.vstack([np.zeros((1, 4)), om]), axis=0)
    idx = np.arange(1, len(om) + 1)
    lo = np.maximum(idx - n_win, 0)
    om_avg = (c[idx] - c[lo]) / (idx - lo)[:, None]
    om_meas = om_avg + rng.normal(0.0, 1.0, om.shape) * (
        prm.wheel_noise_radps + prm.wheel_jitter_rel * om_avg
    )
    out = {
        "omega_radps": np.maximum(q(om_meas, prm.wheel_quantum_radps), 0.0),
        "vx_mps": np.maximum(
            q(true["vx_mps"] + rng.normal(0.0, prm.vx_noise_mps, len(om)), prm.vx_quantum_mps), 0.0
        ),
        "swa_rad": q(
            true["swa_rad"] + rng.normal(0.0, prm.swa_noise_rad, len(om)), prm.swa_quantum_rad
        ),
    }
    for name in ("ax_mps2", "ay_mps2"):
        bias = rng.normal(0.0, prm.accel_bias_mps2)
        out[name] = q(
            true[name] + bias + rng.normal(0.0, prm.accel_noise_mps2, len(om)),
            prm.accel_quantum_mps2,
        )
    bias = rng.normal(0.0, prm.yaw_bias_radps)
    out["yaw_rate_radps"] = q(
        true["yaw_rate_radps"] + bias + rng.normal(0.0, prm.yaw_noise_radps, len(om)),
        prm.yaw_quantum_radps,
    )
    for name in ("p_master_Pa", "p_wheel_Pa"):
        x = np.asarray(true[name], dtype=float)
        out[name] = np.maximum(
            q(x + rng.normal(0.0, prm.pressure_noise_Pa, x.shape), prm.pressure_quantum_Pa), 0.0
        )
    x = np.asarray(true["defl_m"], dtype=float)
    out["defl_m"] = q(x + rng.normal(0.0, prm.defl_noise_m, x.shape), prm.defl_quantum_m)
    return out


def simulate(
    runs: list[RunSpec], options: PlantOptions | None = None, progress: bool = False
) -> list[RunResult]:
    """Run every scenario run on the plant; same result type as
    :func:`brakesense.sim.engine.simulate`."""
    o = options or PlantOptions()
    out = []
    for i, spec in enumerate(runs):
        if spec.abs_tuning != AbsTuning():
            log.warning(
                "%s: [abs_tuning] tunes brakesense's simulator; the CommonRoad plant brakes with "
                "its own ABS (brakesense.sim.commonroad.AbsParams)",
                spec.name,
            )
        if abs(spec.dt_s - o.dt_s) > 1e-12:
            spec = replace(spec, dt_s=o.dt_s)
        if progress:
            log.info("CommonRoad plant: %s (%.0f s of data)", spec.name, spec.duration_s)
        res = _Run(spec, o).run()
        res.sensors = apply_sensors(res.sensors, spec, o.sensors, o.dt_s, i)
        out.append(res)
    return out
