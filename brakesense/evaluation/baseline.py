"""Model-based baseline for the brake force: the wheel-dynamics observer (WDO).

Wheel spin balance (the simulator's own, less the small drive and rolling-resistance torques)::

    J domega/dt = -r F_x - K_b p     =>     F_x = -(K_b p + J domega/dt) / r      (F_x < 0 braking)

``K_b`` brake gain [N m/Pa] per wheel (front/rear), ``p`` wheel-cylinder pressure, ``J`` wheel spin
inertia, ``r`` effective radius, all from :class:`~brakesense.vehicle.VehicleParams`. ``omega`` and
``p`` go through the same causal 2nd-order Butterworth low-pass (default 20 Hz, bilinear transform
with pre-warping) before ``domega/dt`` is taken by backward difference, so both terms carry the same
phase lag.

Two pressure sources:

* ``wheel``: the wheel-cylinder pressures (an ESC knows them internally; not a standard bus signal).
  With them this observer is close to an oracle on our simulator, whose wheel equation it inverts;
* ``master``: the master-cylinder pressure through the first-order hydraulic lag model
  ``dp_w/dt = (p_m - p_w) / tau`` (``tau = brake_lag_s``), what a bus-only observer has. It cannot
  see the ABS modulation, so its force is wrong whenever ABS releases pressure.

A stopped (locked or standing) wheel breaks the observer: the brake then holds the wheel with
whatever torque balances the tire, not ``K_b p``. While the filtered wheel speed ``r omega`` is
below ``locked_mps`` (0.5 m/s) the observer holds its last value (0 if it never had one).
"""

from __future__ import annotations

import math

import numpy as np

from brakesense.vehicle import VehicleParams

DEFAULT_CUTOFF_HZ = 20.0
LOCKED_MPS = 0.5


def butter2_coeffs(fc_hz: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """2nd-order Butterworth low-pass, bilinear transform with pre-warping: ``(b[3], a[3])``, ``a[0]
    = 1``."""
    fs = 1.0 / dt_s
    if not 0 < fc_hz < 0.5 * fs:
        raise ValueError(f"cut-off {fc_hz} Hz must lie in (0, {0.5 * fs}) Hz")
    k = math.tan(math.pi * fc_hz / fs)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    b = np.array([b0, 2.0 * b0, b0])
    a = np.array([1.0, 2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm])
    return b, a


def lowpass(x: np.ndarray, fc_hz: float, dt_s: float) -> np.ndarray:
    """Causal biquad filter along axis 0 (columns independent), started in steady state at
    ``x[0]``."""
    x = np.asarray(x, dtype=float)
    b, a = butter2_coeffs(fc_hz, dt_s)
    y = np.empty_like(x)
    if len(x) == 0:
        return y
    x1 = x2 = x[0]
    y1 = y2 = x[0]
    b0, b1, b2 = b
    _, a1, a2 = a
    for k in range(len(x)):
        xk = x[k]
        yk = b0 * xk + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2
        y[k] = yk
        x2, x1 = x1, xk
        y2, y1 = y1, yk
    return y


def hydraulic_lag(p_master: np.ndarray, tau_s: float, dt_s: float) -> np.ndarray:
    """Wheel pressure [T, 4] from the master pressure [T] by the first-order lag (explicit Euler, as
    the simulator's hydraulics without ABS)."""
    p_master = np.asarray(p_master, dtype=float)
    out = np.empty((len(p_master), 4))
    pw = 0.0
    g = dt_s / tau_s
    for k, pm in enumerate(p_master.tolist()):
        pw = pw + g * (pm - pw)
        out[k] = pw
    return out


def wheel_dynamics_observer(
    vehicle: VehicleParams,
    omega_radps: np.ndarray,
    pressure_Pa: np.ndarray,
    dt_s: float,
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
    locked_mps: float = LOCKED_MPS,
) -> np.ndarray:
    """F_x [T, 4] (< 0 braking) from wheel speeds [T, 4] and brake pressures [T, 4] (or [T]: same on
    all)."""
    om = lowpass(np.asarray(omega_radps, dtype=float), cutoff_hz, dt_s)
    p = np.asarray(pressure_Pa, dtype=float)
    if p.ndim == 1:
        p = np.repeat(p[:, None], 4, axis=1)
    p = lowpass(p, cutoff_hz, dt_s)
    domega = np.zeros_like(om)
    domega[1:] = (om[1:] - om[:-1]) / dt_s
    kb = np.asarray(vehicle.brake_gain_Nm_per_Pa)
    fx = -(kb * p + vehicle.j_wheel_kgm2 * domega) / vehicle.r_eff_m
    stopped = om * vehicle.r_eff_m < locked_mps
    if stopped.any():  # hold the last value of a rotating wheel (forward fill per column)
        idx = np.where(~stopped, np.arange(len(fx))[:, None], -1)
        idx = np.maximum.accumulate(idx, axis=0)
        held = np.take_along_axis(fx, np.maximum(idx, 0), axis=0)
        fx = np.where(stopped, np.where(idx >= 0, held, 0.0), fx)
    return fx


def baseline_forces(
    vehicle: VehicleParams, sensors: dict, dt_s: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ
) -> dict[str, np.ndarray]:
    """Both observer variants of the module doc from a run's sensor signals: ``{"wheel": ..,
    "master": ..}`` (``wheel`` only if the recording has ``p_wheel_Pa``)."""
    out = {}
    om = sensors["omega_radps"]
    if sensors.get("p_wheel_Pa") is not None:
        out["wheel"] = wheel_dynamics_observer(vehicle, om, sensors["p_wheel_Pa"], dt_s, cutoff_hz)
    pw_model = hydraulic_lag(sensors["p_master_Pa"], vehicle.brake_lag_s, dt_s)
    out["master"] = wheel_dynamics_observer(vehicle, om, pw_model, dt_s, cutoff_hz)
    return out
