"""Simulations shared by the test modules: each scenario dict is simulated once per test session
(per xdist worker), however many modules use it."""

import json

import numpy as np

from brakesense.sim.engine import simulate
from brakesense.sim.scenario import scenario_runs


def straight_brake(mu=0.8, abs_=True, speed_kph=80.0, mass=1800.0, noise=False, seed=0, **extra):
    """A short straight-line full braking from speed_kph to a stop."""
    d = {
        "duration_s": 12.0,
        "stop_after_halt_s": 0.3,
        "initial_speed_kph": speed_kph,
        "mass_kg": mass,
        "abs": abs_,
        "driver": [
            {"t_s": 0.0, "action": "speed", "target_kph": speed_kph},
            {"t_s": 0.3, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.15},
        ],
        "road": {"mu": mu},
        "sensors": {"noise": noise, "seed": seed},
    }
    d.update(extra)
    return d


_SIMULATED: dict[str, object] = {}


def _frozen(result):
    """The arrays of a shared run read-only: a test that changed them would change every later
    test's input."""
    for group in (result.sensors, result.truth):
        for v in group.values():
            if isinstance(v, np.ndarray):
                v.flags.writeable = False
    if isinstance(result.t_s, np.ndarray):
        result.t_s.flags.writeable = False
    return result


def simulated(d: dict):
    """The simulation of scenario dict ``d``, run once per test session and shared by every test
    module that asks for the same scenario (the simulator is deterministic: same dict, same run).
    Read-only arrays; a test that needs to alter a run copies it."""
    key = json.dumps(d, sort_keys=True)
    if key not in _SIMULATED:
        _SIMULATED[key] = _frozen(simulate(scenario_runs(d))[0])
    return _SIMULATED[key]
