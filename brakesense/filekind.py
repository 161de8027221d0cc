"""What kind of brakesense file a path is, for one-line errors when a file is given to the wrong
option.

A vehicle file passed as ``--config`` used to fail on its first table with the whole table in the
message; a user needs to hear "this is a vehicle file; that option wants a service configuration"
instead.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from brakesense.errors import ConfigError

# kind -> (what it is called, an example of the kind shipped with brakesense)
KINDS: dict[str, tuple[str, str]] = {
    "vehicle": ("a vehicle file", "brakesense/data/vehicles/c_class.toml"),
    "config": ("a service configuration", "brakesense/data/configs/c_class_can.toml"),
    "scenario": ("a scenario file", "brakesense/data/scenarios/training_set.toml"),
    "tire": ("a PAC2002 tire file", "brakesense/data/tires/Sedan_Pac02Tire.tir"),
    "model": ("an ONNX friction model", "brakesense/data/models/friction_ann_c_class.onnx"),
    "tire_map": ("a tire map", "brakesense/data/models/tire_map_c_class.npz"),
    "dbc": ("a DBC file", "brakesense/data/dbc/brakesense.dbc"),
}

_CONFIG_KEYS = {"can", "inputs", "output", "estimator", "service", "record", "nominal_mass_kg"}
_SCENARIO_KEYS = {
    "driver",
    "road",
    "sweep",
    "duration_s",
    "initial_speed_kph",
    "steering",
    "sensors",
}
_VEHICLE_KEYS = {"m_empty_kg", "lf_m", "lr_m", "k_spring_N_per_m", "tire_file", "r_eff_m"}


def kind_of_toml(data: dict) -> str | None:
    """The kind of a parsed TOML table: "vehicle", "config", "scenario" or None (cannot tell)."""
    if isinstance(data.get("vehicle"), dict) or _VEHICLE_KEYS & set(data):
        return "vehicle"
    if _CONFIG_KEYS & set(data):
        return "config"
    if _SCENARIO_KEYS & set(data):
        return "scenario"
    return None


def kind_of_file(path: str | Path) -> str | None:
    """The kind of a file from its name and, for TOML, its keys (None: not a brakesense file we
    know)."""
    p = Path(path)
    suffix = p.suffix.lower()
    by_suffix = {".tir": "tire", ".onnx": "model", ".npz": "tire_map", ".dbc": "dbc"}
    if suffix in by_suffix:
        return by_suffix[suffix]
    if suffix == ".toml":
        try:
            return kind_of_toml(tomllib.loads(p.read_text(encoding="utf-8")))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            return None
    return None


def wrong_kind(
    path: str | Path, data: dict | None, expected: str, option: str | None = None
) -> str:
    """One line: what the file is and what was expected (``expected`` is a phrase of
    :data:`KINDS`)."""
    kind = kind_of_toml(data) if data is not None else kind_of_file(path)
    what = f"{path} is {KINDS[kind][0]}" if kind else f"{path} is not {expected}"
    example = next((ex for name, ex in KINDS.values() if name == expected), None)
    wants = f"{option} expects {expected}" if option else f"{expected} was expected"
    return f"{what}; {wants}" + (f" (like {example})" if example else "")


def check_kind(path: str | Path, kind: str, option: str) -> None:
    """Raise a one-line :class:`ConfigError` when ``path`` is recognisably another kind of file."""
    found = kind_of_file(path)
    if found is not None and found != kind:
        raise ConfigError(wrong_kind(path, None, KINDS[kind][0], option))
