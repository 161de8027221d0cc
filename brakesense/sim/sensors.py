"""ESC-like sensor models: the simulator's true signals with optional noise, bias and quantisation.

Noise is white Gaussian per sample, drawn from a generator seeded by (scenario seed, run index), so
a run's sensors do not depend on which other runs share its batch. Quantisation rounds to the
resolution an ESC would put on the bus. Defaults are typical of production ESC/IMU/strut-position
sensors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from brakesense.units import BAR, KPH


@dataclass(frozen=True)
class SensorOptions:
    noise: bool = False
    seed: int = 0
    noise_std: dict[str, float] = field(default_factory=dict)
    bias: dict[str, float] = field(default_factory=dict)
    quantum: dict[str, float] = field(default_factory=dict)


# Sensor signal -> (noise std, quantum), SI units. Wheel signals apply per wheel.
DEFAULTS: dict[str, tuple[float, float]] = {
    "vx_mps": (0.03, 0.01 * KPH),
    "ax_mps2": (0.05, 0.01),
    "ay_mps2": (0.05, 0.01),
    "yaw_rate_radps": (0.002, 0.0005),
    "swa_rad": (0.002, np.radians(0.1)),
    "omega_radps": (0.05, 0.025),  # ~0.03 km/h of wheel speed
    "p_master_Pa": (0.2 * BAR, 0.1 * BAR),
    "p_wheel_Pa": (0.3 * BAR, 0.1 * BAR),
    "defl_m": (0.0002, 0.0001),
}
SIGNALS = tuple(DEFAULTS)


def apply_sensor_model(
    true: dict[str, np.ndarray], opts: SensorOptions, run_index: int
) -> dict[str, np.ndarray]:
    """Return the sensor view of ``true`` (arrays [T] or [T, 4]); exact copies when noise is off."""
    rng = np.random.default_rng([opts.seed, run_index])
    out: dict[str, np.ndarray] = {}
    for name in SIGNALS:
        x = np.array(true[name], dtype=float)
        std0, q0 = DEFAULTS[name] if opts.noise else (0.0, 0.0)
        std = opts.noise_std.get(name, std0)
        bias = opts.bias.get(name, 0.0)
        quantum = opts.quantum.get(name, q0)
        if std > 0:
            x = x + rng.normal(0.0, std, size=x.shape)
        x = x + bias
        if quantum > 0:
            x = np.round(x / quantum) * quantum
        if name in ("vx_mps", "omega_radps", "p_master_Pa", "p_wheel_Pa"):
            x = np.maximum(x, 0.0)  # these sensors report magnitudes
        out[name] = x
    return out
