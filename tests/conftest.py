import pytest

from brakesense.sim.engine import simulate
from brakesense.sim.scenario import scenario_runs


def straight_brake(mu=0.8, abs_=True, speed_kph=80.0, mass=1800.0, noise=False, seed=0, **extra):
    """A short straight-line full braking from speed_kph to a stop."""
    d = {"duration_s": 12.0, "stop_after_halt_s": 0.3, "initial_speed_kph": speed_kph, "mass_kg": mass,
         "abs": abs_,
         "driver": [{"t_s": 0.0, "action": "speed", "target_kph": speed_kph},
                    {"t_s": 0.3, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.15}],
         "road": {"mu": mu}, "sensors": {"noise": noise, "seed": seed}}
    d.update(extra)
    return d


@pytest.fixture(scope="session")
def sim_one():
    def _run(d):
        return simulate(scenario_runs(d))[0]
    return _run
