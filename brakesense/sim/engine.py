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
        p, dt, n = self.p, self.dt, len(self.runs)
        steps_max = int(round(self.t_end.max() / dt)) + 1
        swa_all = self._steer(steps_max)
        rows = np.arange(n)
        vx = np.array([r.initial_speed_mps for r in self.runs])
        vy = np.zeros(n)
        yaw_rate = np.zeros(n)
        heading = np.zeros(n)
        dist = np.zeros(n)
        omega = vx[:, None] / p.r_eff_m * np.ones(4)
        pw = np.zeros((n, 4))
        abs_active = np.zeros((n, 4), dtype=bool)
        q = self.q_static.copy()
        qd = np.zeros((n, 3))
        ax = np.zeros(n)
        ay = np.zeros(n)
        integ = np.zeros(n)
        halted_at = np.full(n, np.inf)
        t_end = self.t_end.copy()
        rec = _Recorder(n, steps_max)
        lf_h = self.m_u.sum() * p.h_unsprung_m / p.wheelbase_m / 2.0
        m_u_axle = np.array([self.m_u[0] + self.m_u[1]] * 2 + [self.m_u[2] + self.m_u[3]] * 2)
        t_axle = np.array([p.tf_m, p.tf_m, p.tr_m, p.tr_m])
        side = np.array([1.0, -1.0, 1.0, -1.0])
        axle = np.array([1.0, 1.0, -1.0, -1.0])
        bar = _progress(steps_max, progress)
        k = 0
        for k in range(steps_max):
            t = k * dt
            if t > t_end.max() + 1e-9:
                break
            mu = self._mu(t, dist)
            # Driver: current segment per run.
            seg = np.maximum((self.seg_t <= t).sum(axis=1) - 1, 0)
            act = self.seg_act[rows, seg]
            t0 = self.seg_t[rows, seg]
            ramp = self.seg_ramp[rows, seg]
            ramp_frac = np.where(
                ramp > 0, np.clip((t - t0) / np.where(ramp > 0, ramp, 1.0), 0.0, 1.0), 1.0
            )
            p_cmd = np.where(act == 1, self.seg_p[rows, seg] * ramp_frac, 0.0)
            swa = swa_all[:, k]
            correction = np.clip(
                -(HEADING_GAIN * heading + YAW_RATE_GAIN * yaw_rate), -SWA_LIMIT_RAD, SWA_LIMIT_RAD
            )
            swa = np.where(self.hold_heading, swa + correction, swa)
            delta = swa / p.steering_ratio
            cos_d = 1.0 - self.front * (1.0 - np.cos(delta))[:, None]
            sin_d = self.front * np.sin(delta)[:, None]
            # Corner kinematics in each wheel's frame.
            vxc = vx[:, None] - yaw_rate[:, None] * self.y_w
            vyc = vy[:, None] + yaw_rate[:, None] * self.x_w
            vwx = vxc * cos_d + vyc * sin_d
            vwy = -vxc * sin_d + vyc * cos_d
            # Vertical loads: struts plus the unsprung masses' own (rigid) load transfer.
            u = q @ self.a.T
            ud = qd @ self.a.T
            f_susp = self.k_w * u + self.c_w * ud
            fz = (
                self.m_u * G
                + f_susp
                - axle * (lf_h * ax)[:, None]
                - side * (m_u_axle * p.h_unsprung_m / t_axle) * ay[:, None]
            )
            fz = np.maximum(fz, 0.0)
            # Tire forces.
            vden = np.maximum(np.abs(vwx), V_LOW_MPS)
            v_roll = omega * p.r_eff_m
            kappa = (v_roll - vwx) / vden
            alpha = np.arctan2(-vwy, vden)
            fx0, dfx = self.tire.fx0_with_slope(kappa, fz, mu)
            g_xa, g_yk = self.tire.combined_weights(kappa, alpha)
            fx = fx0 * g_xa
            fy = self.tire.fy0(alpha, fz, mu) * g_yk
            # Drive torque: PI speed control, torque/power limits.
            speed_mode = act == 0
            err = np.where(speed_mode, self.seg_target[rows, seg] - vx, 0.0)
            t_req = self.m * p.r_eff_m * (SPEED_KP * err + SPEED_KI * integ)
            t_lim = np.minimum(
                p.drive_torque_max_Nm, p.drive_power_max_W / np.maximum(omega.mean(axis=1), 1.0)
            )
            t_lim = np.minimum(t_lim, 0.9 * p.r_eff_m * (fz * mu).sum(axis=1))
            t_drive = np.clip(t_req, 0.0, t_lim)
            integ = np.where(speed_mode & (t_req < t_lim) & (t_req > 0), integ + err * dt, integ)
            integ = np.where(speed_mode, integ, 0.0)
            # Hydraulics and ABS.
            pw, abs_active = self._hydraulics(pw, p_cmd, kappa, fz, mu, vx, abs_active)
            # Wheel spin, semi-implicit in the tire's slip stiffness; brakes hold a stopped wheel.
            t_brake = self.kb * pw
            t_rr = p.rolling_resistance * fz * p.r_eff_m * np.minimum(v_roll / 0.5, 1.0)
            # Traction control (ideal, per wheel, as ESC brake intervention does): no wheel gets
            # more drive torque than its road can take, so open differentials do not spin a wheel on
            # split mu.
            t_wheel = np.minimum(t_drive[:, None] * self.drive_split, 0.9 * p.r_eff_m * mu * fz)
            net = t_wheel - t_rr - p.r_eff_m * fx - t_brake
            stiff = np.maximum(dfx * g_xa, 0.0) * p.r_eff_m**2 / vden
            omega = np.maximum(
                omega + dt / p.j_wheel_kgm2 * net / (1.0 + dt / p.j_wheel_kgm2 * stiff), 0.0
            )
            # Body.
            fxb = fx * cos_d - fy * sin_d
            fyb = fx * sin_d + fy * cos_d
            drag = 0.5 * p.air_density_kg_m3 * p.cd_a_m2 * vx * vx
            ax = (fxb.sum(axis=1) - drag) / self.m
            ay = fyb.sum(axis=1) / self.m
            mz = (self.x_w * fyb - self.y_w * fxb).sum(axis=1)
            slip = _paper_slip(v_roll, vwx)
            rec.store(
                k,
                vx=vx,
                ax=ax,
                ay=ay,
                yaw_rate=yaw_rate,
                swa=swa,
                omega=omega,
                p_cmd=p_cmd,
                pw=pw,
                defl=self.e * u,
                fx=fx,
                fy=fy,
                fz=fz,
                mu=mu,
                slip=slip,
                kappa=kappa,
                dist=dist,
                q=q,
                abs_active=abs_active,
            )
            vx_new = np.maximum(vx + dt * (ax + yaw_rate * vy), 0.0)
            vy = vy + dt * (ay - yaw_rate * vx)
            yaw_rate = yaw_rate + dt * mz / self.iz
            heading = heading + dt * yaw_rate
            still = vx_new < 0.1  # a stopped car has no lateral/yaw motion left
            vy = np.where(still, 0.0, vy)
            yaw_rate = np.where(still, 0.0, yaw_rate)
            vx = vx_new
            dist = dist + vx * dt
            # Ride: heave, pitch, roll of the sprung mass.
            fs_sum = f_susp.sum(axis=1)
            gen = np.column_stack(
                [
                    self.m_s * G - fs_sum,
                    -(f_susp * self.x_w).sum(axis=1)
                    + self.m_s * G * self.x_s
                    - self.m_s * ax * self.h_s,
                    -(f_susp * self.y_w).sum(axis=1)
                    + self.m_s * G * self.y_s
                    - self.m_s * ay * self.h_s,
                ]
            )
            qd = qd + dt * gen / self.inertia_ride
            q = q + dt * qd
            # End runs that asked to stop once the car stands still after braking.
            newly = (vx < HALT_SPEED_MPS) & (act == 1) & ~np.isfinite(halted_at)
            halted_at = np.where(newly, t, halted_at)
            t_end = np.minimum(t_end, halted_at + self.stop_after)
            bar.update(1)
        if (
            bar.total and bar.n < bar.total
        ):  # the runs stopped early (standing still after braking): done all the same
            bar.total = bar.n
            if hasattr(bar, "refresh"):
                bar.refresh()
        bar.close()
        return self._results(rec, k + 1, t_end)

    def _hydraulics(self, pw, p_cmd, kappa, fz, mu, vx, abs_active):
        dt, tau = self.dt, self.p.brake_lag_s
        p_cmd4 = p_cmd[:, None]
        lagged = pw + dt / tau * (p_cmd4 - pw)
        peak = self.tire.peak_slip(np.maximum(fz, 1.0), mu)
        scale = np.where(
            self.abs_fixed, 1.0, peak
        )  # "fixed": absolute thresholds, blind to the tire
        slip_mag = -kappa
        engaged = self.abs_on & (p_cmd4 > 0) & (vx[:, None] > ABS_MIN_SPEED_MPS)
        dump = engaged & (slip_mag > self.abs_hi * scale)
        abs_active = (abs_active | dump) & engaged
        build = abs_active & ~dump & (slip_mag < self.abs_lo * scale)
        hold = abs_active & ~dump & ~build
        pw_new = np.where(dump, np.maximum(pw - self.abs_dump * dt, 0.0), lagged)
        pw_new = np.where(build, np.minimum(pw + self.abs_build * dt, lagged), pw_new)
        pw_new = np.where(hold, np.minimum(pw, p_cmd4), pw_new)
        if (
            self.abs_select_low.any()
        ):  # ABS drives both rear wheels with the lower pressure (AbsTuning)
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
            sensors = {
                "vx_mps": d["vx"],
                "ax_mps2": d["ax"] - G * np.sin(q[:, 1]),
                "ay_mps2": d["ay"] - G * np.sin(q[:, 2]),
                "yaw_rate_radps": d["yaw_rate"],
                "swa_rad": d["swa"],
                "omega_radps": d["omega"],
                "p_master_Pa": d["p_cmd"],
                "p_wheel_Pa": d["pw"],
                "defl_m": d["defl"],
            }
            truth = {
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
                "abs_active": d["abs_active"],
                "mass_kg": np.full(n_i, r.mass_kg),
                "p_cmd_Pa": d["p_cmd"],  # the driver's command: what the braking phase is
            }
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
    from brakesense.progress import bar

    return bar(total=total, unit="step", desc="simulate", enabled=enabled)
