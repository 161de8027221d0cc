import json

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from brakesense.sim.engine import simulate
from brakesense.sim.scenario import scenario_runs

# Property tests draw the same examples on every run and machine (derandomize), keep no example database
# between runs and have no per-example deadline: a loaded machine changes how long they take, never whether
# they pass. `--hypothesis-seed` or another profile still explores further by hand.
settings.register_profile("brakesense", derandomize=True, database=None, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("brakesense")


def straight_brake(mu=0.8, abs_=True, speed_kph=80.0, mass=1800.0, noise=False, seed=0, **extra):
    """A short straight-line full braking from speed_kph to a stop."""
    d = {"duration_s": 12.0, "stop_after_halt_s": 0.3, "initial_speed_kph": speed_kph, "mass_kg": mass,
         "abs": abs_,
         "driver": [{"t_s": 0.0, "action": "speed", "target_kph": speed_kph},
                    {"t_s": 0.3, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.15}],
         "road": {"mu": mu}, "sensors": {"noise": noise, "seed": seed}}
    d.update(extra)
    return d


_SIMULATED: dict[str, object] = {}


def _frozen(result):
    """The arrays of a shared run read-only: a test that changed them would change every later test's input."""
    for group in (result.sensors, result.truth):
        for v in group.values():
            if isinstance(v, np.ndarray):
                v.flags.writeable = False
    if isinstance(result.t_s, np.ndarray):
        result.t_s.flags.writeable = False
    return result


def simulated(d: dict):
    """The simulation of scenario dict ``d``, run once per test session and shared by every test module that
    asks for the same scenario (the simulator is deterministic: same dict, same run). Read-only arrays; a
    test that needs to alter a run copies it."""
    key = json.dumps(d, sort_keys=True)
    if key not in _SIMULATED:
        _SIMULATED[key] = _frozen(simulate(scenario_runs(d))[0])
    return _SIMULATED[key]


@pytest.fixture(scope="session")
def sim_one():
    return simulated
