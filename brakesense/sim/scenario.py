"""Scenario files (TOML): one braking run, or a sweep of runs, for the simulator.

A scenario is plain TOML; every key is optional except what a run needs to do something. Example::

    name = "fig13_mu_transition_1800kg"
    duration_s = 40.0            # or stop_after_halt_s = 1.0: end once stopped after braking
    vehicle = "c_class"          # built-in name or path to a vehicle TOML
    mass_kg = 1800.0             # total mass; the payload is mass_kg - the vehicle's empty mass
    payload_position_m = [-0.25, 0.0, 0.60]   # payload point: x from the empty CG, y (left), height
    initial_speed_kph = 0.0
    abs = true

    [[driver]]                   # segments in time order, each lasts until the next one starts
    t_s = 0.0
    action = "speed"             # "speed" (accelerate/hold target_kph), "brake", "coast"
    target_kph = 100.0
    [[driver]]
    t_s = 10.0
    action = "brake"
    pressure_bar = 150.0         # master-cylinder pressure the driver ramps to
    ramp_s = 0.2

    [steering]                   # steering-wheel angle, piecewise linear in time
    t_s = [0.0, 5.0, 6.0]
    swa_deg = [0.0, 0.0, 10.0]
    hold_heading = false         # true: the driver also counter-steers to keep the initial heading

    [road]
    mu = 0.8                     # one value, or [FL, FR, RL, RR]
    [[road.change]]              # step change at a time (all wheels at once, or the listed ones)
    t_s = 11.0
    mu = 0.3
    wheels = ["FL", "FR", "RL", "RR"]
    [[road.patch]]               # a stretch of road: each wheel meets it at its own position,
    start_m = 150.0              # so the front wheels reach it before the rear
    end_m = 190.0
    mu = 0.2
    side = "both"                # "left", "right" or "both"

    [abs_tuning]                 # optional: another ABS than the simulator's own (AbsTuning below)
    strategy = "fixed"           # "peak": multiples of the tire's peak slip; "fixed": slips
    slip_dump = 0.10
    slip_build = 0.05
    select_low = false

    [sensors]
    noise = true                 # ESC-like noise, bias and quantisation (defaults in sensors.py)
    seed = 7
    [sensors.noise_std]          # override any default: signal -> std in SI units
    vx_mps = 0.05

    [sweep]                      # optional: the cartesian product of these axes becomes many runs
    mass_kg = [1642.0, 1842.0, 2042.0]
    speed = [{ initial_speed_kph = 25.0, "driver.0.target_kph" = 25.0 },
             { initial_speed_kph = 79.0, "driver.0.target_kph" = 79.0 }]

Sweep axes hold values for the key they are named after, or tables of ``"dotted.key" = value``
overrides (``driver.0.target_kph`` is the first driver segment's target). Later ``road.change`` /
``road.patch`` entries override earlier ones where they overlap.
"""

from __future__ import annotations

import copy
import difflib
import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from brakesense.errors import ConfigError
from brakesense.sim.sensors import SIGNALS, SensorOptions
from brakesense.units import BAR, KPH, WHEELS
from brakesense.vehicle import VehicleParams, load_vehicle

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "data" / "scenarios"
ACTIONS = ("speed", "brake", "coast")
_SIDES = {"left": (1, 0, 1, 0), "right": (0, 1, 0, 1), "both": (1, 1, 1, 1)}


@dataclass(frozen=True)
class DriverSegment:
    t_s: float
    action: str
    target_mps: float = 0.0
    pressure_Pa: float = 0.0
    ramp_s: float = 0.2


@dataclass(frozen=True)
class MuChange:
    t_s: float
    mu: tuple[float, float, float, float]
    mask: tuple[int, int, int, int]


@dataclass(frozen=True)
class MuPatch:
    start_m: float
    end_m: float
    mu: float
    mask: tuple[int, int, int, int]


@dataclass(frozen=True)
class AbsTuning:
    """How the simulator's ABS controls a wheel (defaults: brakesense's ABS, engine.py's constants).

    ``strategy = "peak"``: dump above ``slip_dump`` times the tire's peak slip, build below
    ``slip_build`` times it (the ABS knows the tire); ``"fixed"``: the same thresholds as absolute
    slips, as an ABS that knows nothing of the tire does. Training over several tunings keeps the
    friction networks from learning one controller's signature (the slip it holds)."""

    strategy: str = "peak"
    slip_dump: float = 1.15
    slip_build: float = 0.85
    dump_rate_bar_s: float = 2500.0
    build_rate_bar_s: float = 500.0
    select_low: bool = True


ABS_STRATEGIES = ("peak", "fixed")


@dataclass(frozen=True)
class RunSpec:
    """One fully resolved simulation run."""

    name: str
    vehicle: VehicleParams
    mass_kg: float
    payload_position_m: tuple[float, float, float]
    duration_s: float
    stop_after_halt_s: float | None
    dt_s: float
    initial_speed_mps: float
    abs_enabled: bool
    driver: tuple[DriverSegment, ...]
    steer_t_s: tuple[float, ...]
    steer_swa_rad: tuple[float, ...]
    hold_heading: bool
    mu0: tuple[float, float, float, float]
    mu_changes: tuple[MuChange, ...]
    mu_patches: tuple[MuPatch, ...]
    sensors: SensorOptions
    overrides: dict = field(default_factory=dict)
    abs_tuning: AbsTuning = field(default_factory=AbsTuning)

    @property
    def payload_kg(self) -> float:
        return self.mass_kg - self.vehicle.m_empty_kg


def load_scenario(path: str | Path) -> list[RunSpec]:
    """Read a scenario file (path, or a shipped scenario's name) into its runs."""
    path = resolve_scenario_path(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc}); fix the syntax") from exc
    return scenario_runs(data, source=str(path), base_dir=path.parent)


def resolve_scenario_path(path: str | Path) -> Path:
    p = Path(path)
    if p.is_file():
        return p
    shipped = SCENARIO_DIR / (p.name if p.suffix else f"{p.name}.toml")
    if shipped.is_file():
        return shipped
    names = ", ".join(sorted(s.stem for s in SCENARIO_DIR.glob("*.toml")))
    raise ConfigError(
        f"scenario '{path}' not found; give a TOML path or a shipped scenario: {names}"
    )


def scenario_runs(
    data: dict, source: str = "<scenario>", base_dir: Path | None = None
) -> list[RunSpec]:
    """Expand the sweep (if any) and parse every run."""
    data = dict(data)
    sweep = data.pop("sweep", None)
    if sweep is None:
        return [_parse_run(data, source, base_dir, {})]
    if not isinstance(sweep, dict) or not sweep:
        raise ConfigError(f"{source}: [sweep] must be a table of axis = [values...]")
    axes = []
    for axis, values in sweep.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{source}: sweep axis '{axis}' must be a non-empty list")
        axes.append([v if isinstance(v, dict) else {axis: v} for v in values])
    runs = []
    for combo in itertools.product(*axes):
        overrides: dict = {}
        for o in combo:
            overrides.update(o)
        runs.append(
            _parse_run(_apply_overrides(data, overrides, source), source, base_dir, overrides)
        )
    return runs


def _apply_overrides(data: dict, overrides: dict, source: str) -> dict:
    out = copy.deepcopy(data)
    for dotted, value in overrides.items():
        keys = dotted.split(".")
        node = out
        try:
            for k in keys[:-1]:
                if k.isdigit() and not isinstance(node, list):
                    raise KeyError(k)
                node = node[int(k)] if isinstance(node, list) else node.setdefault(k, {})
                if not isinstance(node, (dict, list)):
                    raise KeyError(k)
        except (KeyError, IndexError, ValueError) as exc:
            raise ConfigError(
                f"{source}: sweep key '{dotted}' does not exist in the scenario"
            ) from exc
        last = keys[-1]
        try:
            if isinstance(node, list):
                node[int(last)] = value
            else:
                node[last] = value
        except (ValueError, IndexError) as exc:
            raise ConfigError(
                f"{source}: sweep key '{dotted}' does not exist in the scenario"
            ) from exc
    return out


_TOP_KEYS = {
    "name",
    "description",
    "duration_s",
    "stop_after_halt_s",
    "dt_s",
    "vehicle",
    "mass_kg",
    "payload_position_m",
    "initial_speed_kph",
    "abs",
    "abs_tuning",
    "driver",
    "steering",
    "road",
    "sensors",
}


def _known_keys(table: dict, valid: set[str] | frozenset[str], where: str) -> None:
    """A key the table does not know is a typo until proven otherwise: one line with the closest
    valid key."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table")
    for key in sorted(set(table) - set(valid)):
        close = difflib.get_close_matches(key, sorted(valid), n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
        raise ConfigError(f"{where}: unknown key '{key}'; {hint}valid: {', '.join(sorted(valid))}")


def _num(
    table: dict, key: str, source: str, default: float | None = None, lo: float | None = None
) -> float:
    if key not in table:
        if default is None:
            raise ConfigError(f"{source}: missing '{key}'")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{source}: '{key}' must be a number, got {v!r}")
    if lo is not None and v < lo:
        raise ConfigError(f"{source}: '{key}' must be >= {lo}, got {v}")
    return float(v)


def _parse_run(d: dict, source: str, base_dir: Path | None, overrides: dict) -> RunSpec:
    unknown = set(d) - _TOP_KEYS
    if unknown:
        raise ConfigError(
            f"{source}: unknown scenario key(s) {sorted(unknown)}; valid: {sorted(_TOP_KEYS)}"
        )
    veh_ref = d.get("vehicle", "c_class")
    if base_dir is not None and isinstance(veh_ref, str) and veh_ref.endswith(".toml"):
        candidate = base_dir / veh_ref
        veh_ref = str(candidate) if candidate.is_file() else veh_ref
    vehicle = load_vehicle(veh_ref)
    mass = _num(d, "mass_kg", source, vehicle.m_empty_kg)
    if mass < vehicle.m_empty_kg - 1e-9:
        raise ConfigError(
            f"{source}: mass_kg {mass} is below the vehicle's empty mass {vehicle.m_empty_kg}"
        )
    pos = d.get("payload_position_m", [-0.25, 0.0, 0.60])
    if not (isinstance(pos, list) and len(pos) == 3):
        raise ConfigError(f"{source}: payload_position_m must be [x, y, z] in metres")
    stop_after = d.get("stop_after_halt_s")
    duration = _num(d, "duration_s", source, 120.0 if stop_after is not None else None, lo=0.01)
    name = str(d.get("name", Path(source).stem))
    if overrides:
        name += (
            "["
            + ",".join(f"{k}={v}" for k, v in overrides.items() if not isinstance(v, dict))
            + "]"
        )
    steer = d.get("steering", {"t_s": [0.0], "swa_deg": [0.0]})
    st, sw = steer.get("t_s", [0.0]), steer.get("swa_deg", [0.0])
    unknown_steer = set(steer) - {"t_s", "swa_deg", "hold_heading"}
    if unknown_steer:
        raise ConfigError(
            f"{source}: unknown [steering] key(s) {sorted(unknown_steer)}; valid: t_s, swa_deg, "
            "hold_heading"
        )
    if len(st) != len(sw) or not st or any(b < a for a, b in zip(st, st[1:])):
        raise ConfigError(
            f"{source}: [steering] t_s and swa_deg must be equal-length lists, t_s increasing"
        )

    return RunSpec(
        name=name,
        vehicle=vehicle,
        mass_kg=mass,
        payload_position_m=(float(pos[0]), float(pos[1]), float(pos[2])),
        duration_s=duration,
        stop_after_halt_s=None
        if stop_after is None
        else _num(d, "stop_after_halt_s", source, lo=0.0),
        dt_s=_num(d, "dt_s", source, 0.001, lo=1e-5),
        initial_speed_mps=_num(d, "initial_speed_kph", source, 0.0, lo=0.0) * KPH,
        abs_enabled=bool(d.get("abs", True)),
        driver=_parse_driver(d.get("driver", []), source),
        steer_t_s=tuple(float(x) for x in st),
        steer_swa_rad=tuple(math.radians(float(x)) for x in sw),
        hold_heading=bool(steer.get("hold_heading", False)),
        **_parse_road(d.get("road", {}), source),
        sensors=_parse_sensors(d.get("sensors", {}), source),
        overrides=overrides,
        abs_tuning=_parse_abs_tuning(d.get("abs_tuning", {}), source),
    )


def _parse_abs_tuning(t: dict, source: str) -> AbsTuning:
    where = f"{source}: [abs_tuning]"
    if not isinstance(t, dict):
        raise ConfigError(f"{where} must be a table")
    unknown = set(t) - set(AbsTuning.__dataclass_fields__)
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {sorted(unknown)}; valid: "
            f"{sorted(AbsTuning.__dataclass_fields__)}"
        )
    strategy = t.get("strategy", "peak")
    if strategy not in ABS_STRATEGIES:
        raise ConfigError(f"{where}: strategy must be one of {ABS_STRATEGIES}, got {strategy!r}")
    if strategy == "fixed" and not {"slip_dump", "slip_build"} <= set(t):
        raise ConfigError(
            f'{where}: strategy "fixed" needs slip_dump and slip_build as slip ratios, '
            f"e.g. slip_dump = 0.10, slip_build = 0.05"
        )
    select_low = t.get("select_low", AbsTuning.select_low)
    if not isinstance(select_low, bool):
        raise ConfigError(f"{where}: select_low must be true or false, got {select_low!r}")
    d = AbsTuning()
    out = AbsTuning(
        strategy=strategy,
        slip_dump=_num(t, "slip_dump", where, d.slip_dump, lo=1e-3),
        slip_build=_num(t, "slip_build", where, d.slip_build, lo=0.0),
        dump_rate_bar_s=_num(t, "dump_rate_bar_s", where, d.dump_rate_bar_s, lo=1.0),
        build_rate_bar_s=_num(t, "build_rate_bar_s", where, d.build_rate_bar_s, lo=1.0),
        select_low=select_low,
    )
    if out.slip_build >= out.slip_dump:
        raise ConfigError(f"{where}: slip_build must be below slip_dump")
    if strategy == "fixed" and out.slip_dump >= 1.0:
        raise ConfigError(
            f'{where}: with strategy "fixed" slip_dump is a slip ratio (< 1), got {out.slip_dump}'
        )
    return out


def _parse_driver(segments: list, source: str) -> tuple[DriverSegment, ...]:
    if not isinstance(segments, list):
        raise ConfigError(f"{source}: [[driver]] must be an array of tables")
    out = []
    for i, s in enumerate(segments):
        where = f"{source}: driver[{i}]"
        _known_keys(s, {"t_s", "action", "target_kph", "pressure_bar", "ramp_s"}, where)
        action = s.get("action", "speed")
        if action not in ACTIONS:
            raise ConfigError(f"{where}: action '{action}' is not one of {ACTIONS}")
        out.append(
            DriverSegment(
                t_s=_num(s, "t_s", where, 0.0, lo=0.0),
                action=action,
                target_mps=_num(s, "target_kph", where, 0.0 if action != "speed" else None, lo=0.0)
                * KPH,
                pressure_Pa=_num(
                    s, "pressure_bar", where, 0.0 if action != "brake" else None, lo=0.0
                )
                * BAR,
                ramp_s=_num(s, "ramp_s", where, 0.2, lo=0.0),
            )
        )
    if any(b.t_s < a.t_s for a, b in zip(out, out[1:])):
        raise ConfigError(f"{source}: driver segments must be in time order")
    return tuple(out) or (DriverSegment(0.0, "coast"),)


def _mu4(v, where: str) -> tuple[float, float, float, float]:
    vals = v if isinstance(v, list) else [v] * 4
    if len(vals) != 4 or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in vals):
        raise ConfigError(f"{where}: mu must be a number or a list of 4 numbers (FL, FR, RL, RR)")
    if any(not 0.01 <= x <= 1.5 for x in vals):
        raise ConfigError(f"{where}: mu values must lie in [0.01, 1.5], got {vals}")
    return tuple(float(x) for x in vals)  # type: ignore[return-value]


def _parse_road(road: dict, source: str) -> dict:
    _known_keys(road, {"mu", "change", "patch"}, f"{source}: [road]")
    changes = []
    for i, c in enumerate(road.get("change", [])):
        where = f"{source}: road.change[{i}]"
        _known_keys(c, {"t_s", "mu", "wheels"}, where)
        wheels = c.get("wheels", list(WHEELS))
        if any(w not in WHEELS for w in wheels):
            raise ConfigError(f"{where}: wheels must be among {WHEELS}, got {wheels}")
        mask = tuple(int(w in wheels) for w in WHEELS)
        mu = _mu4(c.get("mu"), where)
        changes.append(MuChange(_num(c, "t_s", where, lo=0.0), mu, mask))  # type: ignore[arg-type]
    patches = []
    for i, p in enumerate(road.get("patch", [])):
        where = f"{source}: road.patch[{i}]"
        _known_keys(p, {"start_m", "end_m", "mu", "side"}, where)
        side = p.get("side", "both")
        if side not in _SIDES:
            raise ConfigError(f"{where}: side must be one of {sorted(_SIDES)}")
        start, end = _num(p, "start_m", where), _num(p, "end_m", where)
        if end <= start:
            raise ConfigError(f"{where}: end_m must be greater than start_m")
        patches.append(MuPatch(start, end, _mu4(p.get("mu"), where)[0], _SIDES[side]))
    return {
        "mu0": _mu4(road.get("mu", 0.9), f"{source}: road.mu"),
        "mu_changes": tuple(sorted(changes, key=lambda c: c.t_s)),
        "mu_patches": tuple(patches),
    }


def _parse_sensors(s: dict, source: str) -> SensorOptions:
    _known_keys(s, {"noise", "seed", "noise_std", "bias", "quantum"}, f"{source}: [sensors]")
    for table in ("noise_std", "bias", "quantum"):
        for k in s.get(table, {}):
            if k not in SIGNALS:
                raise ConfigError(
                    f"{source}: sensors.{table}.{k} is not a sensor signal; signals: {SIGNALS}"
                )
    return SensorOptions(
        noise=bool(s.get("noise", False)),
        seed=int(s.get("seed", 0)),
        noise_std={k: float(v) for k, v in s.get("noise_std", {}).items()},
        bias={k: float(v) for k, v in s.get("bias", {}).items()},
        quantum={k: float(v) for k, v in s.get("quantum", {}).items()},
    )


# --- the shipped scenarios on another car
# -------------------------------------------------------------- The design's masses were written
# for the paper's C-class (1642 kg empty). For another car they are scaled by the ratio of the empty
# masses, so the same share of payload is covered and no run is lighter than the empty car; speeds
# and friction stay as they are. For the C-class the ratio is 1 and nothing changes.
DESIGN_EMPTY_MASS_KG = 1642.0


def scale_design_masses(data: dict, ratio: float, m_empty_kg: float) -> dict:
    """A scenario table with ``mass_kg`` (top level and in ``[sweep]``) times ``ratio``, at least
    ``m_empty_kg``."""
    if ratio == 1.0:
        return data

    def scaled(m):
        return (
            max(float(m_empty_kg), round(float(m) * ratio, 1)) if isinstance(m, (int, float)) else m
        )

    out = copy.deepcopy(data)
    if "mass_kg" in out:
        out["mass_kg"] = scaled(out["mass_kg"])
    for axis, values in (out.get("sweep") or {}).items():
        if not isinstance(values, list):
            continue
        for i, v in enumerate(values):
            if axis == "mass_kg":
                values[i] = scaled(v)
            elif isinstance(v, dict) and "mass_kg" in v:
                v["mass_kg"] = scaled(v["mass_kg"])
    return out  # a run without mass_kg is the empty car of whatever vehicle it names


def for_vehicle(data: dict, vehicle_path: str | Path, scale_masses: bool = True) -> dict:
    """A scenario table simulated on the car of ``vehicle_path`` instead of the one it names;
    ``scale_masses``: the table is the shipped design (written for the C-class), so its masses
    follow the car's empty mass. A user's own scenario is written for their car: its masses stay as
    written."""
    vehicle = load_vehicle(vehicle_path)
    out = dict(data)
    out["vehicle"] = (
        str(Path(vehicle_path).resolve()) if Path(str(vehicle_path)).suffix else str(vehicle_path)
    )
    if not scale_masses:
        return out
    return scale_design_masses(out, vehicle.m_empty_kg / DESIGN_EMPTY_MASS_KG, vehicle.m_empty_kg)


def load_runs(scenario: str | Path, vehicle_file: str | Path | None = None) -> list[RunSpec]:
    """A scenario's runs; with ``vehicle_file``, on that car (a shipped scenario's masses scaled to
    it by
    :func:`for_vehicle`; a user's scenario keeps its masses)."""
    if vehicle_file is None:
        return load_scenario(scenario)
    path = resolve_scenario_path(scenario)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc}); fix the syntax") from exc
    shipped = path.resolve().parent == SCENARIO_DIR.resolve()
    return scenario_runs(
        for_vehicle(data, vehicle_file, scale_masses=shipped),
        source=str(path),
        base_dir=path.parent,
    )
