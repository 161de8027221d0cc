"""Where the estimator's input comes from: simulated sensor signals -> :class:`SensorSample` arrays.

:func:`samples_from_sim` maps a simulated run's sensors to what
:func:`brakesense.estimation.run_offline` takes (:class:`brakesense.estimation.SensorSample` field
names, arrays ``[T]``, ``[T, 4]`` for ``omega_radps`` and ``deflection_m``); the evaluation and the
training-data generator both use it. The CAN path (the same run encoded with the DBC and fed to the
service core) is :mod:`brakesense.evaluation.can_path`. The sensor -> sample mapping itself is the
one small function :func:`sensors_to_samples`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from brakesense.units import BAR

BRAKE_ON_THRESHOLD_PA = 1.0 * BAR  # brake switch: master-cylinder pressure above 1 bar


def sensors_to_samples(sensors: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Map simulator/CSV sensor signals (names of :mod:`brakesense.sim.io`) to SensorSample fields.

    ``brake_on`` = ``p_master_Pa > 1 bar``; ``brake_pressure_Pa`` = ``p_master_Pa``;
    ``deflection_m`` = ``defl_m`` (NaN when the recording has none). The wheel-cylinder pressures
    are not a bus signal and are not passed on (the baseline observer uses them separately).
    """
    p = np.asarray(sensors["p_master_Pa"], dtype=float)
    n = len(p)
    defl = sensors.get("defl_m")
    return {
        "vx_mps": np.asarray(sensors["vx_mps"], dtype=float),
        "ax_mps2": np.asarray(sensors["ax_mps2"], dtype=float),
        "ay_mps2": np.asarray(sensors["ay_mps2"], dtype=float),
        "yaw_rate_radps": np.asarray(sensors["yaw_rate_radps"], dtype=float),
        "swa_rad": np.asarray(sensors["swa_rad"], dtype=float),
        "omega_radps": np.asarray(sensors["omega_radps"], dtype=float),
        "brake_on": p > BRAKE_ON_THRESHOLD_PA,
        "brake_pressure_Pa": p,
        "deflection_m": np.full((n, 4), np.nan) if defl is None else np.asarray(defl, dtype=float),
    }


def samples_from_sim(result) -> dict[str, np.ndarray]:
    """Default sample source: a :class:`brakesense.sim.engine.RunResult`'s sensors, mapped
    directly."""
    return sensors_to_samples(result.sensors)
