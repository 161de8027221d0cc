"""Pure, deterministic estimation core (paper Secs. 3-7): kinematics, mass, friction, tire map,
brake force.

Nothing here does I/O on the tick path; files are read once when an :class:`Estimator` is built.
"""

from brakesense.errors import FrictionModelError, FrictionModelNotFound, TireMapError
from brakesense.estimation.brake_force import BrakeForceModel, brake_forces
from brakesense.estimation.friction import (
    DEFAULT_FEATURES,
    DEFAULT_MODEL_PATH,
    ConstantFriction,
    FrictionANN,
    FrictionFeatures,
    ann_inputs,
    reference_forward,
)
from brakesense.estimation.friction_window import BrakeWindowAverager, FrictionWindowConfig
from brakesense.estimation.kinematics import (
    WheelKinematics,
    slip_ratio,
    steer_angle,
    vertical_loads,
    wheel_axle_velocities,
)
from brakesense.estimation.mass import MassConfig, MassEstimator
from brakesense.estimation.pipeline import (
    Estimate,
    Estimator,
    EstimatorConfig,
    Mode,
    SensorSample,
    WheelFlag,
    extract_windows,
    run_offline,
)
from brakesense.estimation.tire_map import DEFAULT_MAP_PATH, TireMap, build_tire_map, main_build

__all__ = [
    "BrakeForceModel",
    "BrakeWindowAverager",
    "ConstantFriction",
    "DEFAULT_FEATURES",
    "DEFAULT_MAP_PATH",
    "DEFAULT_MODEL_PATH",
    "Estimate",
    "Estimator",
    "EstimatorConfig",
    "FrictionANN",
    "FrictionFeatures",
    "FrictionModelError",
    "FrictionModelNotFound",
    "FrictionWindowConfig",
    "MassConfig",
    "MassEstimator",
    "Mode",
    "SensorSample",
    "TireMap",
    "TireMapError",
    "WheelFlag",
    "WheelKinematics",
    "ann_inputs",
    "brake_forces",
    "build_tire_map",
    "extract_windows",
    "main_build",
    "reference_forward",
    "run_offline",
    "slip_ratio",
    "steer_angle",
    "vertical_loads",
    "wheel_axle_velocities",
]
