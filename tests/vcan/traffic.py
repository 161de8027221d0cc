"""The sensor traffic the vcan suite plays onto the bus: a stored candump log, so that the emulated
guest (20x slower than the host) does not simulate it first. The default tier checks that the stored
log is what the simulator makes today (tests/test_traffic.py), so it cannot go stale.

Regenerate it with:  .venv/bin/python tests/vcan/traffic.py
"""

from __future__ import annotations

import sys
from pathlib import Path

LOG = Path(__file__).resolve().parent.parent / "data" / "vcan" / "run.log"
# parked (mass), then a short braking from 30 km/h on mu 0.8: 2.5 s of traffic, short enough for a
# guest that takes 20-50 ms per frame when it records
RUN = {
    "duration_s": 2.5,
    "stop_after_halt_s": 0.3,
    "mass_kg": 1900.0,
    "initial_speed_kph": 0.0,
    "driver": [
        {"t_s": 0.0, "action": "coast"},
        {"t_s": 0.5, "action": "speed", "target_kph": 30.0},
        {"t_s": 1.7, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.15},
    ],
    "road": {"mu": 0.8},
    "sensors": {"noise": True, "seed": 9},
}


def write(path: Path = LOG) -> Path:
    from brakesense.sim.engine import simulate
    from brakesense.sim.scenario import scenario_runs
    from brakesense.sim.traffic import write_traffic

    path.parent.mkdir(parents=True, exist_ok=True)
    write_traffic(simulate(scenario_runs(RUN)), path)
    return path


if __name__ == "__main__":
    print(write(Path(sys.argv[1]) if len(sys.argv) > 1 else LOG))
