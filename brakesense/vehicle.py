"""Vehicle parameters: one dataclass shared by the simulator and the estimators, loaded from TOML.

Wheel order everywhere is FL, FR, RL, RR. Geometry is measured from the *empty* vehicle's centre of
gravity (CG), x forward, y left, z up. SI units inside; the TOML file names carry their units
(``_bar``, ``_kph``).
"""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from brakesense.errors import ConfigError
from brakesense.filekind import wrong_kind
from brakesense.units import BAR

VEHICLE_DIR = Path(__file__).parent / "data" / "vehicles"
TIRE_DIR = Path(__file__).parent / "data" / "tires"
DEFAULT_VEHICLE = "c_class"


@dataclass(frozen=True)
class VehicleParams:
    """A passenger car as the simulator and the estimators see it (defaults: the paper's Table 1
    C-class)."""

    name: str = "c_class"
    m_empty_kg: float = 1642.0  # total mass of the empty vehicle (Table 1)
    m_unsprung_kg: tuple[float, float, float, float] = (42.0, 42.0, 38.0, 38.0)  # per corner
    lf_m: float = 1.12  # empty CG to front axle
    lr_m: float = 1.58  # empty CG to rear axle
    hc_m: float = 0.55  # empty CG height above ground
    h_unsprung_m: float = 0.32  # unsprung CG height (about the wheel centre)
    tf_m: float = 1.58  # front track width
    tr_m: float = 1.55  # rear track width
    iz_kgm2: float = 2900.0  # yaw inertia of the whole car
    ix_sprung_kgm2: float = 540.0  # roll inertia of the sprung mass
    iy_sprung_kgm2: float = 2500.0  # pitch inertia of the sprung mass
    # Suspension, per corner. The spring compresses by s (the deflection sensor reads s); its force
    # k*s acts on the body along the strut, whose vertical projection is e: vertical force k*e*s
    # (paper eq. 14). Geometry ties strut compression to wheel travel u by s = e*u, so the vertical
    # wheel rate is k*e^2.
    k_spring_N_per_m: tuple[float, float, float, float] = (38000.0, 38000.0, 36000.0, 36000.0)
    e_projection: tuple[float, float, float, float] = (0.92, 0.92, 0.88, 0.88)
    c_damper_Ns_per_m: tuple[float, float, float, float] = (4200.0, 4200.0, 3800.0, 3800.0)
    # Empty-vehicle static spring deflections (the calibration the mass estimator subtracts,
    # Algorithm 1's s0). Regenerate with `brakesense vehicle-calibrate` after changing mass,
    # geometry or springs.
    s0_m: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    # Wheels, brakes, drive.
    r_eff_m: float = 0.334  # effective rolling radius
    j_wheel_kgm2: float = 1.1  # wheel + brake + half-shaft spin inertia
    brake_gain_front_Nm_per_Pa: float = 24.0 / BAR  # brake torque per wheel-cylinder pressure
    brake_gain_rear_Nm_per_Pa: float = 12.0 / BAR
    brake_lag_s: float = 0.03  # first-order hydraulic lag, master -> wheel cylinder
    drive_torque_max_Nm: float = 4200.0  # total at the wheels (150 kW, 6 speeds: 1st gear)
    drive_power_max_W: float = 150.0e3
    drive_front_share: float = 0.5  # 4 driven wheels
    steering_ratio: float = 15.5  # steering-wheel angle / road-wheel angle
    rolling_resistance: float = 0.010  # rolling-resistance coefficient (torque = f * Fz * r)
    cd_a_m2: float = 0.66  # drag coefficient times frontal area
    air_density_kg_m3: float = 1.2
    tire_file: str = "Sedan_Pac02Tire.tir"
    # The file the parameters were read from ("" when built in code): a relative tire_file resolves
    # beside it, and model metadata records a hash of its text. Not a TOML key, not part of
    # equality.
    source: str = field(default="", compare=False, repr=False)

    # --- derived ------------------------------------------------------------------------------
    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    @property
    def m_unsprung_total_kg(self) -> float:
        return float(sum(self.m_unsprung_kg))

    @property
    def m_sprung_empty_kg(self) -> float:
        return self.m_empty_kg - self.m_unsprung_total_kg

    @property
    def x_wheel_m(self) -> np.ndarray:
        return np.array([self.lf_m, self.lf_m, -self.lr_m, -self.lr_m])

    @property
    def y_wheel_m(self) -> np.ndarray:
        return np.array([self.tf_m / 2, -self.tf_m / 2, self.tr_m / 2, -self.tr_m / 2])

    @property
    def brake_gain_Nm_per_Pa(self) -> np.ndarray:
        f, r = self.brake_gain_front_Nm_per_Pa, self.brake_gain_rear_Nm_per_Pa
        return np.array([f, f, r, r])

    @property
    def wheel_rate_N_per_m(self) -> np.ndarray:
        """Vertical wheel rate k*e^2 per corner."""
        return np.asarray(self.k_spring_N_per_m) * np.asarray(self.e_projection) ** 2

    def tire_path(self) -> Path:
        """The .tir file: absolute as given; relative: beside the vehicle file, else a shipped tire
        of that name.

        The shipped tire folder is the fallback so that vehicle files naming ``Sedan_Pac02Tire.tir``
        (like the shipped c_class.toml, which sits in another folder than its tire) keep working; a
        tire found in neither place is reported at the path beside the vehicle file, where the
        user's tire belongs.
        """
        p = Path(self.tire_file).expanduser()
        if p.is_absolute():
            return p
        shipped = TIRE_DIR / p
        if self.source:
            beside = Path(self.source).parent / p
            if beside.is_file() or not shipped.is_file():
                return beside
        return shipped


# TOML keys that carry a unit other than SI are converted here: file key -> (field, factor).
_UNIT_KEYS = {
    "brake_gain_front_Nm_per_bar": ("brake_gain_front_Nm_per_Pa", 1.0 / BAR),
    "brake_gain_rear_Nm_per_bar": ("brake_gain_rear_Nm_per_Pa", 1.0 / BAR),
    "s0_mm": ("s0_m", 1.0e-3),
}


_NOT_KEYS = {"source"}  # fields that are not vehicle-file keys


def vehicle_from_dict(data: dict, source: str = "<dict>") -> VehicleParams:
    """Build VehicleParams from a parsed TOML table, checking every key and value."""
    known = {f.name: f for f in fields(VehicleParams) if f.name not in _NOT_KEYS}
    kwargs: dict = {}
    for key, value in data.items():
        name, factor = _UNIT_KEYS.get(key, (key, 1.0))
        if name not in known:
            raise ConfigError(
                f"{source}: unknown vehicle key '{key}'; valid keys: {', '.join(sorted(known))}"
            )
        default = known[name].default
        if isinstance(default, tuple):
            if not (
                isinstance(value, list)
                and len(value) == 4
                and all(isinstance(x, (int, float)) for x in value)
            ):
                raise ConfigError(
                    f"{source}: '{key}' must be a list of 4 numbers (FL, FR, RL, RR), got {value!r}"
                )
            kwargs[name] = tuple(float(x) * factor for x in value)
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise ConfigError(f"{source}: '{key}' must be a string, got {value!r}")
            kwargs[name] = value
        else:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{source}: '{key}' must be a number, got {value!r}")
            kwargs[name] = float(value) * factor
    params = VehicleParams(**kwargs)
    _check(params, source)
    return params


def _check(p: VehicleParams, source: str) -> None:
    positive = [
        "m_empty_kg",
        "lf_m",
        "lr_m",
        "hc_m",
        "tf_m",
        "tr_m",
        "iz_kgm2",
        "r_eff_m",
        "j_wheel_kgm2",
        "steering_ratio",
        "brake_lag_s",
    ]
    for key in positive:
        if not getattr(p, key) > 0:
            raise ConfigError(f"{source}: '{key}' must be > 0, got {getattr(p, key)}")
    for key in ("k_spring_N_per_m", "e_projection", "m_unsprung_kg"):
        if any(v <= 0 for v in getattr(p, key)):
            raise ConfigError(
                f"{source}: every entry of '{key}' must be > 0, got {getattr(p, key)}"
            )
    if p.m_unsprung_total_kg >= p.m_empty_kg:
        raise ConfigError(
            f"{source}: unsprung mass {p.m_unsprung_total_kg} kg must be below m_empty_kg"
        )


def load_vehicle(name_or_path: str | Path = DEFAULT_VEHICLE) -> VehicleParams:
    """Load a vehicle by built-in name (``c_class``) or by path to a TOML file (``[vehicle]`` table
    or top level)."""
    path = Path(name_or_path)
    if not path.suffix:
        path = VEHICLE_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        builtin = ", ".join(sorted(p.stem for p in VEHICLE_DIR.glob("*.toml")))
        raise ConfigError(
            f"vehicle '{name_or_path}' not found; give a TOML path or one of: {builtin}"
        )
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc}); fix the syntax") from exc
    table = data.get("vehicle", data)
    if not isinstance(table, dict) or ("vehicle" not in data and _SERVICE_KEYS & set(data)):
        raise ConfigError(wrong_kind(path, data, "a vehicle file"))
    if "name" not in table:  # a user's car without a name is called after its file, never "c_class"
        table = {"name": path.stem, **table}
    params = vehicle_from_dict(table, str(path))
    return replace(params, source=str(path.resolve()))


_SERVICE_KEYS = {"can", "inputs", "output", "estimator", "service", "record", "nominal_mass_kg"}


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes (model metadata, the calibration's record of its inputs, the
    fleet's ledger), read in blocks: a log of several GB is never held in memory."""
    with Path(path).open("rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()
