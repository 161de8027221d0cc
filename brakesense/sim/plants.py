"""The plants an evaluation runs the scenarios on: brakesense's simulator, or the CommonRoad
multi-body model.

A plant turns scenario runs into :class:`~brakesense.sim.engine.RunResult` (sensors and truth at 1
kHz). ``--plant sim`` is brakesense's own simulator (:mod:`brakesense.sim.engine`); ``--plant
commonroad:N`` the CommonRoad multi-body model with parameter set N
(:mod:`brakesense.sim.commonroad`), a stand-in for a real car: never trained on. The shipped
scenarios were written for the paper's C-class; on another car their masses are scaled by the ratio
of the empty masses (:func:`brakesense.sim.scenario.for_vehicle`), so a scenario keeps its share of
payload; speeds, friction and the driver stay as written.

Each CommonRoad car ships a calibration made by ``brakesense calibrate`` from its vehicle file alone
(``brakesense/data/calibrations/<car>/brakesense.toml``); it is the configuration an evaluation on
that plant uses unless ``--config`` names another.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from brakesense.errors import ConfigError
from brakesense.sim import commonroad, engine
from brakesense.vehicle import VEHICLE_DIR

CALIBRATION_DIR = Path(__file__).resolve().parent.parent / "data" / "calibrations"
PLANT_NAMES = ("sim", "commonroad", "commonroad:1", "commonroad:3")


@dataclass(frozen=True)
class Plant:
    name: str  # "sim" or "commonroad:N"
    description: str
    simulate: Callable  # (runs, progress) -> list[RunResult]
    # the car the shipped scenarios are retargeted to (None: the car they name)
    vehicle_file: Path | None
    calibration: Path | None  # the shipped service configuration calibrated for this plant's car


def _sim_plant(vehicle_file: Path | None) -> Plant:
    return Plant(
        "sim",
        "brakesense's simulator",
        lambda runs, progress=False: engine.simulate(runs, progress=progress),
        vehicle_file,
        None,
    )


def commonroad_plant(parameter_set: int) -> Plant:
    if parameter_set not in commonroad.PARAMETER_SETS:
        raise ConfigError(
            f"--plant commonroad:{parameter_set}: parameter sets are "
            + ", ".join(f"{k} ({v})" for k, v in commonroad.PARAMETER_SETS.items())
        )
    opts = commonroad.PlantOptions(parameter_set=parameter_set)
    name = commonroad.VEHICLE_NAMES[parameter_set]
    return Plant(
        f"commonroad:{parameter_set}",
        f"CommonRoad multi-body model, parameter set {parameter_set} "
        f"({commonroad.PARAMETER_SETS[parameter_set]})",
        lambda runs, progress=False: commonroad.simulate(runs, opts, progress=progress),
        VEHICLE_DIR / f"{name}.toml",
        CALIBRATION_DIR / name / "brakesense.toml",
    )


def resolve_plants(spec: str, config_vehicle_name: str | None = None) -> list[Plant]:
    """Plants for ``--plant SPEC``. ``commonroad`` alone: the parameter set whose car the
    configuration describes, or both when no configuration is given."""
    if spec == "sim":
        return [_sim_plant(None)]
    kind, _, n = spec.partition(":")
    if kind != "commonroad":
        raise ConfigError(f"--plant {spec}: choose one of {', '.join(PLANT_NAMES)}")
    if n:
        if not n.isdigit():
            raise ConfigError(
                f"--plant {spec}: expected commonroad:N with N a parameter set, e.g. commonroad:1"
            )
        return [commonroad_plant(int(n))]
    if config_vehicle_name is None:
        return [commonroad_plant(k) for k in sorted(commonroad.VEHICLE_NAMES)]
    for k, name in commonroad.VEHICLE_NAMES.items():
        if name == config_vehicle_name:
            return [commonroad_plant(k)]
    raise ConfigError(
        f"--plant commonroad: the configuration's vehicle '{config_vehicle_name}' is not a "
        f"CommonRoad car ({', '.join(commonroad.VEHICLE_NAMES.values())}); name the parameter "
        "set, e.g. --plant commonroad:1"
    )
