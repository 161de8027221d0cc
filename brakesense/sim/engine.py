"""Batch braking simulator: many runs integrated together, vectorised over runs with numpy.

Model per run (see docs in README "The simulator"):
- planar body: longitudinal, lateral and yaw motion; aerodynamic drag;
- sprung mass on four spring/damper struts: heave, pitch and roll (brakesense/sprung_body.py), so
  every corner's strut deflection responds to load, load transfer and payload; unsprung masses carry
  their own transfer;
- four wheels: spin dynamics (inertia, effective radius), brake torque = gain * wheel-cylinder
  pressure with a first-order hydraulic lag, drive torque from a speed controller (4 driven wheels,
  torque and power limited), rolling resistance;
- PAC2002 tires, combined slip, road friction per wheel through LMUX/LMUY (tire.py);
- ABS per wheel: slip-threshold dump/hold/build valve logic around the tire's peak slip, select-low
  on the rear axle (as production ABS does, so that split-mu braking stays controllable);
  thresholds, rates and select-low can be tuned per run (scenario ``[abs_tuning]``,
  :class:`~brakesense.sim.scenario.AbsTuning`);
- driver: speed controller, brake pressure ramps, a steering-wheel profile, and optionally
  counter-steer that holds the initial heading (a driver keeping the lane on split mu).

Integration: fixed step dt (1 ms by default). The wheel-spin equation is stiff at low speed (time
constant J*Vx/(Kx*r^2), about 1 ms at 10 m/s), so it is integrated semi-implicitly with the tire's
slip stiffness; everything else uses semi-implicit (symplectic) Euler. The car does not reverse: Vx
is clamped at zero.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from brakesense.progress import bar
from brakesense.sim.scenario import RunSpec
from brakesense.sim.sensors import apply_sensor_model
from brakesense.sprung_body import corner_matrix, sprung_body, static_ride
from brakesense.tire import Pac2002Tire
from brakesense.units import BAR, G
from brakesense.vehicle import VehicleParams

log = logging.getLogger(__name__)

V_LOW_MPS = 1.0  # slip denominators never below this (the tire file's VXLOW)
ABS_MIN_SPEED_MPS = 1.5  # ABS hands back to the driver below this speed, so the car can stop
# thresholds, rates and select-low per run: brakesense.sim.scenario.AbsTuning (its defaults are this
# ABS)
SPEED_KP = 1.2  # [1/s] speed controller, as requested acceleration per speed error
SPEED_KI = 0.3
HALT_SPEED_MPS = 0.02
HEADING_GAIN = 6.0  # [rad SWA / rad heading error] driver counter-steer when hold_heading is set
YAW_RATE_GAIN = 1.5  # [rad SWA / (rad/s)]
SWA_LIMIT_RAD = np.radians(180.0)
_AXLE = np.array([1.0, 1.0, -1.0, -1.0])  # sign of a corner's load gain under braking
_SIDE = np.array([1.0, -1.0, 1.0, -1.0])  # sign of a corner's load loss in a left turn


@dataclass
class RunResult:
    """One run's time series at the simulation rate: arrays [T] or [T, 4] (FL, FR, RL, RR)."""

    spec: RunSpec
    t_s: np.ndarray
    sensors: dict[str, np.ndarray]
    truth: dict[str, np.ndarray]
    meta: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.t_s)


def true_sensor_channels(
    d: dict[str, np.ndarray], ax_mps2: np.ndarray, ay_mps2: np.ndarray
) -> dict[str, np.ndarray]:
    """What the car's sensors would read without noise, from a plant's per-step channels (``vx``,
    ``yaw_rate``, ``swa``, ``omega``, ``p_cmd``, ``pw``, ``defl``); the accelerometers as the
    plant's body sees them (gravity along its tilted axes), given."""
    return {
        "vx_mps": d["vx"],
        "ax_mps2": ax_mps2,
        "ay_mps2": ay_mps2,
        "yaw_rate_radps": d["yaw_rate"],
        "swa_rad": d["swa"],
        "omega_radps": d["omega"],
        "p_master_Pa": d["p_cmd"],
        "p_wheel_Pa": d["pw"],
        "defl_m": d["defl"],
    }


def truth_channels(d: dict[str, np.ndarray], mass_kg: float) -> dict[str, np.ndarray]:
    """The ground truth every plant records (what evaluation scores against), from its per-step
    channels; one definition for both plants, so their runs are scored alike."""
    return {
        "vx_mps": d["vx"],
        "ax_mps2": d["ax"],
        "ay_mps2": d["ay"],
        "fx_N": d["fx"],
        "fy_N": d["fy"],
        "fz_N": d["fz"],
        "mu": d["mu"],
        "slip": d["slip"],
        "kappa": d["kappa"],
        "x_m": d["dist"],
        "abs_active": np.asarray(d["abs_active"], dtype=bool),
        "mass_kg": np.full(len(d["vx"]), mass_kg),
        # the driver's command: what the braking phase is
        "p_cmd_Pa": d["p_cmd"],
    }


def simulate(runs: list[RunSpec], progress: bool = False) -> list[RunResult]:
    """Simulate every run; runs that share a vehicle and time step are integrated as one batch."""
    results: list[RunResult | None] = [None] * len(runs)
    groups: dict[tuple, list[int]] = {}
    for i, r in enumerate(runs):
        groups.setdefault((r.vehicle, r.dt_s), []).append(i)
    for (vehicle, dt), idx in groups.items():
        batch = _Batch(vehicle, dt, [runs[i] for i in idx])
        for i, res in zip(idx, batch.run(progress)):
            res.sensors = apply_sensor_model(res.sensors, res.spec.sensors, i)
            results[i] = res
    return results  # type: ignore[return-value]


@dataclass
class _State:
    """What the batch carries from one step to the next: arrays [runs] or [runs, 4]."""

    vx: np.ndarray
    vy: np.ndarray
    yaw_rate: np.ndarray
    heading: np.ndarray  # for the counter-steer of hold_heading runs
    dist: np.ndarray
    omega: np.ndarray
    pw: np.ndarray  # wheel-cylinder pressure
    abs_active: np.ndarray
    q: np.ndarray  # [runs, 3] ride: heave, pitch, roll
    qd: np.ndarray
    ax: np.ndarray  # the last step's: the load transfer lags the forces by one step
    ay: np.ndarray
    integ: np.ndarray  # the speed controller's integral
    halted_at: np.ndarray
    t_end: np.ndarray  # shrinks when a run stops after its halt


@dataclass
class _Command:
    """The driver's inputs on one step, per run."""

    act: np.ndarray  # segment action: 0 speed, 1 brake, 2 coast
    target: np.ndarray  # the segment's speed target
    p_cmd: np.ndarray  # master-cylinder pressure
    swa: np.ndarray  # steering-wheel angle, counter-steer included


@dataclass
class _Wheels:
    """One step's corner kinematics, loads and tire forces, [runs, 4], in each wheel's frame."""

    cos_d: np.ndarray  # of the steer angle (1 at the rear)
    sin_d: np.ndarray
    vwx: np.ndarray  # ground speed along the wheel
    vden: np.ndarray  # slip denominator
    v_roll: np.ndarray
    kappa: np.ndarray
    u: np.ndarray  # strut travel
    f_susp: np.ndarray
    fz: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    dfx: np.ndarray  # slope of the pure-slip fx in kappa
    g_xa: np.ndarray  # combined-slip weight of fx


def _unsprung_transfer(p: VehicleParams, m_u: np.ndarray) -> tuple[float, np.ndarray]:
    """Load transfer of the unsprung masses per corner: (per unit ax, per unit ay)."""
    lf_h = m_u.sum() * p.h_unsprung_m / p.wheelbase_m / 2.0
    m_u_axle = np.array([m_u[0] + m_u[1]] * 2 + [m_u[2] + m_u[3]] * 2)
    t_axle = np.array([p.tf_m, p.tf_m, p.tr_m, p.tr_m])
    return lf_h, m_u_axle * p.h_unsprung_m / t_axle


def _pad(rows: list[list], fill: float) -> np.ndarray:
    width = max(1, max(len(r) for r in rows))
    return np.array([list(r) + [fill] * (width - len(r)) for r in rows], dtype=float)


class _Batch:
    def __init__(self, vehicle: VehicleParams, dt: float, runs: list[RunSpec]) -> None:
        self.p, self.dt, self.runs = vehicle, dt, runs
        self.tire = Pac2002Tire.from_file(vehicle.tire_path())
        n = len(runs)
        p = vehicle
        bodies = [sprung_body(p, r.payload_kg, r.payload_position_m) for r in runs]
        self.m = np.array([r.mass_kg for r in runs])
        self.m_s = np.array([b.m_s for b in bodies])
        self.x_s = np.array([b.x_s for b in bodies])
        self.y_s = np.array([b.y_s for b in bodies])
        self.h_s = np.array([b.h_s for b in bodies])
        self.inertia_ride = np.column_stack(
            [self.m_s, [b.i_y for b in bodies], [b.i_x for b in bodies]]
        )
        self.iz = np.array(
            [
                p.iz_kgm2
                + r.payload_kg * (r.payload_position_m[0] ** 2 + r.payload_position_m[1] ** 2)
                for r in runs
            ]
        )
        self.q_static = np.array([static_ride(p, b) for b in bodies])
        self.q_empty = static_ride(p, sprung_body(p, 0.0, (0.0, 0.0, 0.0)))
        self.a = corner_matrix(p)  # u = q @ a.T
        self.x_w, self.y_w = p.x_wheel_m, p.y_wheel_m
        e = np.asarray(p.e_projection)
        self.e = e
        self.k_w = np.asarray(p.k_spring_N_per_m) * e**2
        self.c_w = np.asarray(p.c_damper_Ns_per_m) * e**2
        self.m_u = np.asarray(p.m_unsprung_kg)
        self.kb = p.brake_gain_Nm_per_Pa
        self.front = np.array([1.0, 1.0, 0.0, 0.0])
        self.drive_split = np.array(
            [p.drive_front_share / 2] * 2 + [(1 - p.drive_front_share) / 2] * 2
        )
        # Driver segments and road events, padded to common widths (padding never activates).
        self.seg_t = _pad([[s.t_s for s in r.driver] for r in runs], np.inf)
        self.seg_act = _pad(
            [[("speed", "brake", "coast").index(s.action) for s in r.driver] for r in runs], 2
        )
        self.seg_target = _pad([[s.target_mps for s in r.driver] for r in runs], 0.0)
        self.seg_p = _pad([[s.pressure_Pa for s in r.driver] for r in runs], 0.0)
        self.seg_ramp = _pad([[s.ramp_s for s in r.driver] for r in runs], 0.0)
        self.mu0 = np.array([r.mu0 for r in runs])
        n_c = max(1, max(len(r.mu_changes) for r in runs))
        self.ch_t = np.full((n, n_c), np.inf)
        self.ch_mu = np.ones((n, n_c, 4))
        self.ch_mask = np.zeros((n, n_c, 4), dtype=bool)
        n_p = max(1, max(len(r.mu_patches) for r in runs))
        self.pa_lo = np.full((n, n_p), np.inf)
        self.pa_hi = np.full((n, n_p), -np.inf)
        self.pa_mu = np.ones((n, n_p))
        self.pa_mask = np.zeros((n, n_p, 4), dtype=bool)
        for i, r in enumerate(runs):
            for j, c in enumerate(r.mu_changes):
                self.ch_t[i, j], self.ch_mu[i, j], self.ch_mask[i, j] = c.t_s, c.mu, c.mask
            for j, pa in enumerate(r.mu_patches):
                self.pa_lo[i, j], self.pa_hi[i, j], self.pa_mu[i, j] = pa.start_m, pa.end_m, pa.mu
                self.pa_mask[i, j] = pa.mask
        self.abs_on = np.array([r.abs_enabled for r in runs])[:, None]
        tun = [r.abs_tuning for r in runs]
        self.abs_fixed = np.array([t.strategy == "fixed" for t in tun])[:, None]
        self.abs_hi = np.array([t.slip_dump for t in tun])[:, None]
        self.abs_lo = np.array([t.slip_build for t in tun])[:, None]
        self.abs_dump = np.array([t.dump_rate_bar_s * BAR for t in tun])[:, None]
        self.abs_build = np.array([t.build_rate_bar_s * BAR for t in tun])[:, None]
        self.abs_select_low = np.array([t.select_low for t in tun])[:, None]
        self.hold_heading = np.array([r.hold_heading for r in runs])
        self.t_end = np.array([r.duration_s for r in runs])
        self.stop_after = np.array(
            [np.inf if r.stop_after_halt_s is None else r.stop_after_halt_s for r in runs]
        )
        self.rows = np.arange(n)
        self.lf_h, self.roll_u = _unsprung_transfer(p, self.m_u)

    # --- schedules ----------------------------------------------------------------------------
    def _mu(self, t: float, dist: np.ndarray) -> np.ndarray:
        mu = self.mu0.copy()
        for j in range(self.ch_t.shape[1]):
            hit = (t >= self.ch_t[:, j])[:, None] & self.ch_mask[:, j]
            mu = np.where(hit, self.ch_mu[:, j], mu)
        pos = dist[:, None] + self.x_w[None, :]  # each wheel's position along the road
        for j in range(self.pa_lo.shape[1]):
            inside = (
                (pos >= self.pa_lo[:, j, None])
                & (pos < self.pa_hi[:, j, None])
                & self.pa_mask[:, j]
            )
            mu = np.where(inside, self.pa_mu[:, j, None], mu)
        return mu

    def _steer(self, steps: int) -> np.ndarray:
        t = np.arange(steps) * self.dt
        return np.array([np.interp(t, r.steer_t_s, r.steer_swa_rad) for r in self.runs])

    # --- integration --------------------------------------------------------------------------
    def run(self, progress: bool) -> list[RunResult]:
        steps_max = int(round(self.t_end.max() / self.dt)) + 1
        swa_all = self._steer(steps_max)
        s = self._initial_state()
        rec = _Recorder(len(self.runs), steps_max)
        bar = _progress(steps_max, progress)
        k = 0
        for k in range(steps_max):
            t = k * self.dt
            if t > s.t_end.max() + 1e-9:
                break
            self._step(k, t, swa_all[:, k], s, rec)
            bar.update(1)
        _close_progress(bar)
        return self._results(rec, k + 1, s.t_end)

    def _initial_state(self) -> _State:
        n = len(self.runs)
        vx = np.array([r.initial_speed_mps for r in self.runs])
        return _State(
            vx=vx,
            vy=np.zeros(n),
            yaw_rate=np.zeros(n),
            heading=np.zeros(n),
            dist=np.zeros(n),
            omega=vx[:, None] / self.p.r_eff_m * np.ones(4),
            pw=np.zeros((n, 4)),
            abs_active=np.zeros((n, 4), dtype=bool),
            q=self.q_static.copy(),
            qd=np.zeros((n, 3)),
            ax=np.zeros(n),
            ay=np.zeros(n),
            integ=np.zeros(n),
            halted_at=np.full(n, np.inf),
            t_end=self.t_end.copy(),
        )

    def _step(self, k: int, t: float, swa_sched: np.ndarray, s: _State, rec: _Recorder) -> None:
        """One step, in the order the car's systems act. The loads use the previous step's
        accelerations, and the records are taken before the body and ride are integrated."""
        mu = self._mu(t, s.dist)
        cmd = self._driver(t, swa_sched, s)
        w = self._wheels(s, cmd.swa, mu)
        t_drive = self._drive_torque(s, cmd, w.fz, mu)
        s.pw, s.abs_active = self._hydraulics(
            s.pw, cmd.p_cmd, w.kappa, w.fz, mu, s.vx, s.abs_active
        )
        s.omega = self._wheel_spin(s, w, t_drive, mu)
        s.ax, s.ay, mz = self._body_forces(s.vx, w)
        self._record(rec, k, s, cmd, w, mu)
        self._integrate_body(s, mz)
        self._integrate_ride(s, w.f_susp)
        self._end_halted(s, cmd.act, t)

    def _driver(self, t: float, swa_sched: np.ndarray, s: _State) -> _Command:
        """Each run's current driver segment: brake-pressure ramp, speed target, steering."""
        rows = self.rows
        seg = np.maximum((self.seg_t <= t).sum(axis=1) - 1, 0)
        act = self.seg_act[rows, seg]
        t0 = self.seg_t[rows, seg]
        ramp = self.seg_ramp[rows, seg]
        ramp_frac = np.where(
            ramp > 0, np.clip((t - t0) / np.where(ramp > 0, ramp, 1.0), 0.0, 1.0), 1.0
        )
        p_cmd = np.where(act == 1, self.seg_p[rows, seg] * ramp_frac, 0.0)
        correction = np.clip(
            -(HEADING_GAIN * s.heading + YAW_RATE_GAIN * s.yaw_rate), -SWA_LIMIT_RAD, SWA_LIMIT_RAD
        )
        swa = np.where(self.hold_heading, swa_sched + correction, swa_sched)
        return _Command(act=act, target=self.seg_target[rows, seg], p_cmd=p_cmd, swa=swa)

    def _vertical_loads(self, s: _State) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(strut travel u, strut forces, wheel loads): the struts plus the unsprung masses' own
        (rigid) load transfer, which no strut carries."""
        u = s.q @ self.a.T
        ud = s.qd @ self.a.T
        f_susp = self.k_w * u + self.c_w * ud
        fz = (
            self.m_u * G
            + f_susp
            - _AXLE * (self.lf_h * s.ax)[:, None]
            - _SIDE * self.roll_u * s.ay[:, None]
        )
        return u, f_susp, np.maximum(fz, 0.0)

    def _wheels(self, s: _State, swa: np.ndarray, mu: np.ndarray) -> _Wheels:
        """Corner kinematics in each wheel's frame, loads, and the tires' combined-slip forces."""
        p = self.p
        delta = swa / p.steering_ratio
        cos_d = 1.0 - self.front * (1.0 - np.cos(delta))[:, None]
        sin_d = self.front * np.sin(delta)[:, None]
        vxc = s.vx[:, None] - s.yaw_rate[:, None] * self.y_w
        vyc = s.vy[:, None] + s.yaw_rate[:, None] * self.x_w
        vwx = vxc * cos_d + vyc * sin_d
        vwy = -vxc * sin_d + vyc * cos_d
        u, f_susp, fz = self._vertical_loads(s)
        vden = np.maximum(np.abs(vwx), V_LOW_MPS)
        v_roll = s.omega * p.r_eff_m
        kappa = (v_roll - vwx) / vden
        alpha = np.arctan2(-vwy, vden)
        fx0, dfx = self.tire.fx0_with_slope(kappa, fz, mu)
        g_xa, g_yk = self.tire.combined_weights(kappa, alpha)
        fx = fx0 * g_xa
        fy = self.tire.fy0(alpha, fz, mu) * g_yk
        return _Wheels(
            cos_d=cos_d,
            sin_d=sin_d,
            vwx=vwx,
            vden=vden,
            v_roll=v_roll,
            kappa=kappa,
            u=u,
            f_susp=f_susp,
            fz=fz,
            fx=fx,
            fy=fy,
            dfx=dfx,
            g_xa=g_xa,
        )

    def _drive_torque(self, s: _State, cmd: _Command, fz: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """PI speed control within the drive's torque, power and grip limits; updates s.integ."""
        p = self.p
        speed_mode = cmd.act == 0
        err = np.where(speed_mode, cmd.target - s.vx, 0.0)
        t_req = self.m * p.r_eff_m * (SPEED_KP * err + SPEED_KI * s.integ)
        t_lim = np.minimum(
            p.drive_torque_max_Nm, p.drive_power_max_W / np.maximum(s.omega.mean(axis=1), 1.0)
        )
        t_lim = np.minimum(t_lim, 0.9 * p.r_eff_m * (fz * mu).sum(axis=1))
        t_drive = np.clip(t_req, 0.0, t_lim)
        # anti-windup: the integral only runs while the request is inside the limits
        integ = np.where(
            speed_mode & (t_req < t_lim) & (t_req > 0), s.integ + err * self.dt, s.integ
        )
        s.integ = np.where(speed_mode, integ, 0.0)
        return t_drive

    def _wheel_spin(self, s: _State, w: _Wheels, t_drive: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """The new wheel speeds: semi-implicit in the tire's slip stiffness (the spin equation is
        stiff at low speed); brakes hold a stopped wheel."""
        p, dt = self.p, self.dt
        t_brake = self.kb * s.pw
        t_rr = p.rolling_resistance * w.fz * p.r_eff_m * np.minimum(w.v_roll / 0.5, 1.0)
        # Traction control (ideal, per wheel, as ESC brake intervention does): no wheel gets more
        # drive torque than its road can take, so open differentials do not spin a wheel on split
        # mu.
        t_wheel = np.minimum(t_drive[:, None] * self.drive_split, 0.9 * p.r_eff_m * mu * w.fz)
        net = t_wheel - t_rr - p.r_eff_m * w.fx - t_brake
        stiff = np.maximum(w.dfx * w.g_xa, 0.0) * p.r_eff_m**2 / w.vden
        return np.maximum(
            s.omega + dt / p.j_wheel_kgm2 * net / (1.0 + dt / p.j_wheel_kgm2 * stiff), 0.0
        )

    def _body_forces(self, vx: np.ndarray, w: _Wheels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ax, ay, yaw moment) of the body from the tire forces turned into the car's frame."""
        p = self.p
        fxb = w.fx * w.cos_d - w.fy * w.sin_d
        fyb = w.fx * w.sin_d + w.fy * w.cos_d
        drag = 0.5 * p.air_density_kg_m3 * p.cd_a_m2 * vx * vx
        ax = (fxb.sum(axis=1) - drag) / self.m
        ay = fyb.sum(axis=1) / self.m
        mz = (self.x_w * fyb - self.y_w * fxb).sum(axis=1)
        return ax, ay, mz

    def _record(
        self, rec: _Recorder, k: int, s: _State, cmd: _Command, w: _Wheels, mu: np.ndarray
    ) -> None:
        rec.store(
            k,
            vx=s.vx,
            ax=s.ax,
            ay=s.ay,
            yaw_rate=s.yaw_rate,
            swa=cmd.swa,
            omega=s.omega,
            p_cmd=cmd.p_cmd,
            pw=s.pw,
            defl=self.e * w.u,
            fx=w.fx,
            fy=w.fy,
            fz=w.fz,
            mu=mu,
            slip=_paper_slip(w.v_roll, w.vwx),
            kappa=w.kappa,
            dist=s.dist,
            q=s.q,
            abs_active=s.abs_active,
        )

    def _integrate_body(self, s: _State, mz: np.ndarray) -> None:
        """Planar motion, semi-implicit Euler; the car does not reverse."""
        dt = self.dt
        vx_new = np.maximum(s.vx + dt * (s.ax + s.yaw_rate * s.vy), 0.0)
        s.vy = s.vy + dt * (s.ay - s.yaw_rate * s.vx)
        s.yaw_rate = s.yaw_rate + dt * mz / self.iz
        s.heading = s.heading + dt * s.yaw_rate
        still = vx_new < 0.1  # a stopped car has no lateral/yaw motion left
        s.vy = np.where(still, 0.0, s.vy)
        s.yaw_rate = np.where(still, 0.0, s.yaw_rate)
        s.vx = vx_new
        s.dist = s.dist + s.vx * dt

    def _integrate_ride(self, s: _State, f_susp: np.ndarray) -> None:
        """Heave, pitch and roll of the sprung mass under the strut forces and this step's
        accelerations."""
        fs_sum = f_susp.sum(axis=1)
        gen = np.column_stack(
            [
                self.m_s * G - fs_sum,
                -(f_susp * self.x_w).sum(axis=1)
                + self.m_s * G * self.x_s
                - self.m_s * s.ax * self.h_s,
                -(f_susp * self.y_w).sum(axis=1)
                + self.m_s * G * self.y_s
                - self.m_s * s.ay * self.h_s,
            ]
        )
        s.qd = s.qd + self.dt * gen / self.inertia_ride
        s.q = s.q + self.dt * s.qd

    def _end_halted(self, s: _State, act: np.ndarray, t: float) -> None:
        """Ends the runs that asked to stop once the car stands still after braking."""
        newly = (s.vx < HALT_SPEED_MPS) & (act == 1) & ~np.isfinite(s.halted_at)
        s.halted_at = np.where(newly, t, s.halted_at)
        s.t_end = np.minimum(s.t_end, s.halted_at + self.stop_after)

    def _hydraulics(self, pw, p_cmd, kappa, fz, mu, vx, abs_active):
        dt, tau = self.dt, self.p.brake_lag_s
        p_cmd4 = p_cmd[:, None]
        lagged = pw + dt / tau * (p_cmd4 - pw)
        peak = self.tire.peak_slip(np.maximum(fz, 1.0), mu)
        # "fixed": absolute thresholds, blind to the tire
        scale = np.where(self.abs_fixed, 1.0, peak)
        slip_mag = -kappa
        engaged = self.abs_on & (p_cmd4 > 0) & (vx[:, None] > ABS_MIN_SPEED_MPS)
        dump = engaged & (slip_mag > self.abs_hi * scale)
        abs_active = (abs_active | dump) & engaged
        build = abs_active & ~dump & (slip_mag < self.abs_lo * scale)
        hold = abs_active & ~dump & ~build
        pw_new = np.where(dump, np.maximum(pw - self.abs_dump * dt, 0.0), lagged)
        pw_new = np.where(build, np.minimum(pw + self.abs_build * dt, lagged), pw_new)
        pw_new = np.where(hold, np.minimum(pw, p_cmd4), pw_new)
        # ABS drives both rear wheels with the lower pressure (AbsTuning)
        if self.abs_select_low.any():
            rear_active = abs_active[:, 2:].any(axis=1, keepdims=True) & self.abs_select_low
            low = pw_new[:, 2:].min(axis=1, keepdims=True)
            pw_new[:, 2:] = np.where(rear_active, low, pw_new[:, 2:])
            abs_active[:, 2:] |= rear_active
        return pw_new, abs_active

    def _results(self, rec: _Recorder, steps: int, t_end: np.ndarray) -> list[RunResult]:
        out = []
        data = rec.data
        for i, r in enumerate(self.runs):
            n_i = min(steps, int(round(t_end[i] / self.dt)) + 1)
            d = {k: v[i, :n_i] for k, v in data.items()}
            q = d["q"].astype(float) - self.q_empty  # IMU calibrated on the empty car at rest
            sensors = true_sensor_channels(
                d, d["ax"] - G * np.sin(q[:, 1]), d["ay"] - G * np.sin(q[:, 2])
            )
            truth = truth_channels(d, r.mass_kg)
            out.append(
                RunResult(
                    r,
                    np.arange(n_i) * self.dt,
                    sensors,
                    truth,
                    {"name": r.name, "mass_kg": r.mass_kg, "dt_s": self.dt},
                )
            )
        return out


def _paper_slip(v_roll: np.ndarray, vwx: np.ndarray) -> np.ndarray:
    """Slip ratio as the paper's eq. 2 defines it (what the estimator computes), 0 at standstill."""
    den = np.maximum(v_roll, vwx)
    return np.where(den > 0.1, (v_roll - vwx) / np.maximum(den, 0.1), 0.0)


class _Recorder:
    """[runs, steps] buffers grown in chunks, so memory follows the steps actually simulated
    (float32: 7 significant digits is ample for recorded signals; distance stays float64)."""

    CHUNK = 4096

    def __init__(self, n: int, steps: int) -> None:
        self.n, self.steps = n, steps
        self.chunks: dict[str, list[np.ndarray]] = {}

    def store(self, k: int, **values: np.ndarray) -> None:
        j = k % self.CHUNK
        for name, v in values.items():
            bufs = self.chunks.setdefault(name, [])
            if j == 0:
                shape = (self.n, min(self.CHUNK, self.steps - k)) + np.shape(v)[1:]
                dtype = (
                    bool if name == "abs_active" else (np.float64 if name == "dist" else np.float32)
                )
                bufs.append(np.zeros(shape, dtype=dtype))
            bufs[-1][:, j] = v

    @property
    def data(self) -> dict[str, np.ndarray]:
        return {name: np.concatenate(b, axis=1) for name, b in self.chunks.items()}


def _progress(total: int, enabled: bool):
    return bar(total=total, unit="step", desc="simulate", enabled=enabled)


def _close_progress(bar) -> None:
    if bar.total and bar.n < bar.total:
        # the runs stopped early (standing still after braking): done all the same
        bar.total = bar.n
        if hasattr(bar, "refresh"):
            bar.refresh()
    bar.close()
