"""Service configuration (TOML): the vehicle, the CAN signals that feed the estimator, what it
sends.

A file names a vehicle (shipped name or path), a DBC (any car's DBC: shipped name or path) and, for
each estimator input, the message and signal that carry it plus the unit conversion to SI. Paths are
relative to the configuration file. The shipped example is
``brakesense/data/configs/c_class_can.toml`` (the simulator's car on ``dbc/brakesense.dbc``);
:func:`load_config` takes a path or a shipped name.

Inputs (``[inputs.NAME]`` tables, or inline tables under ``[inputs]``)::

    NAME = { message = "ESC_WheelSpeeds", signal = "WhlSpd_FL", unit = "km/h" }

* ``message``, ``signal``: DBC names. ``signal`` may be a list: the values are added (coarse + fine
  signals, e.g. Toyota's ``STEER_ANGLE + STEER_FRACTION``); all must be in the same message.
* conversion to SI: ``value = sign * UNIT(sum * factor + offset)``. ``unit`` is a named unit (see
  :data:`UNITS`; default: the DBC signal's unit when it is a known one); ``factor`` (default 1) and
  ``offset`` (default 0) are applied first, in the signal's own unit (e.g. a yaw-rate bias);
  ``sign = -1`` flips the axis (a DBC with y to the right, or deceleration positive).
  Wheel speeds may be given as an angular rate (rad/s, rpm) or as a circumferential speed (km/h,
  m/s, mph); speeds are divided by the vehicle's ``r_eff_m``.
* ``timeout_ms``: the value is stale (not used) this long after its last frame (default
  ``stale_factor`` times the message's DBC cycle time ``GenMsgCycleTime``, or 100 ms if the DBC has
  none).
* ``range = [lo, hi]`` overrides the DBC signal range (physical units of the DBC); ``check_range =
  false`` turns the range check off (for DBCs with wrong ranges, e.g. ``[0|65535]`` on a signed
  quantity). Frames with a value outside the range are dropped and counted.
* ``brake_switch`` only: ``on_values = [1, ...]`` (default: any non-zero value means pressed).

Input names and what happens when one is missing (each degradation is logged once at start and
listed in :attr:`ServiceConfig.degradations`):

* ``wheel_speed_FL|FR|RL|RR``: required
* ``brake_pressure`` / ``brake_switch``: at least one; switch only: braking from the switch,
  pressure NaN
* ``vx``: vehicle speed; missing: the fastest wheel's circumferential speed
* ``ax``, ``ay``: accelerations (> 0 forward / left); missing: 0 (no load transfer)
* ``yaw_rate``: > 0 to the left; missing: 0
* ``swa``: steering-wheel angle, > 0 left; missing: 0 (straight ahead assumed)
* ``deflection_FL|FR|RL|RR``: all four or none; none: mass = ``nominal_mass_kg`` (MassValid = 0)

Outputs (``[output]``): ``enabled``, ``cycle_ms``, ``status_cycle_ms``, ``[output.ids]`` (CAN ID per
message; the diagnostic frame ``BS_Diag`` is sent only when listed there, so no unlisted ID ever
appears on a bus), ``extended_ids``, ``dbc``; bus safety: ``stop_on_foreign`` (default true: when
another node sends on one of these IDs, brakesense stops transmitting) and ``foreign_resume_ms``
(default 2000: it resumes once no such frame has been seen that long; 0: only a restart resumes).
Recording (``[record]``): ``dir``, ``chunk_kib``, ``flush_ms``, rotation and retention, ``retry_s``
(after a write error, a new file is tried this often), ``indexes`` and ``compression_level`` (the
file's size, see README "Performance"). Estimator (``[estimator]``):
``friction_model`` (ONNX) and ``tire_map`` (``.npz``/``.csv``), default the shipped C-class files
(``brakesense calibrate`` writes a configuration with both for another car),
``brake_pressure_threshold_bar``, ``mu_prior``, ``method``; ``[estimator.checks]``: the input
plausibility checks' thresholds by their
:class:`~brakesense.estimation.signal_checks.SignalCheckConfig` names (``clean_s``,
``wheel_accel_max_mps2``, ..., ``enabled``; docs/failure-modes.md lists them).

E2E protection of input messages (``[e2e.MESSAGE]``, for a DBC whose sensor frames carry an alive
counter and a CRC): ``counter`` (signal: +1 per transmission, 0 after ``counter_max``, default the
signal's DBC maximum), ``max_delta`` (default 1: a larger step is a wrong sequence; 3 accepts up to
two frames lost), ``crc`` (an 8-bit signal: CRC-8/SAE-J1850 over ``data_id`` low byte, high byte and
the other payload bytes, the scheme of brakesense's own frames), ``data_id``, ``clean_ms`` (default
500). A wrong CRC, a repeated counter or a wrong sequence drops the frame, counts an ``e2e`` frame
error and makes that message's inputs stale at once, until ``clean_ms`` after the last failure.

Every bad value raises :class:`~brakesense.errors.ConfigError` with a one-line message naming the
key and the fix.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from brakesense.errors import ConfigError
from brakesense.estimation.signal_checks import SignalCheckConfig
from brakesense.filekind import kind_of_toml, wrong_kind
from brakesense.service.codec import DBC_DIR, load_dbc
from brakesense.units import BAR, WHEELS, G
from brakesense.vehicle import VehicleParams, load_vehicle

CONFIG_DIR = Path(__file__).resolve().parent.parent / "data" / "configs"
DEFAULT_CONFIG = "c_class_can"

# named units -> (dimension, factor to SI)
UNITS: dict[str, tuple[str, float]] = {
    "m/s": ("speed", 1.0),
    "km/h": ("speed", 1.0 / 3.6),
    "kph": ("speed", 1.0 / 3.6),
    "kmh": ("speed", 1.0 / 3.6),
    "mph": ("speed", 0.44704),
    "rad/s": ("angular_rate", 1.0),
    "deg/s": ("angular_rate", math.pi / 180.0),
    "°/s": ("angular_rate", math.pi / 180.0),
    "rpm": ("angular_rate", 2.0 * math.pi / 60.0),
    "1/min": ("angular_rate", 2.0 * math.pi / 60.0),
    "rad": ("angle", 1.0),
    "deg": ("angle", math.pi / 180.0),
    "°": ("angle", math.pi / 180.0),
    "m/s^2": ("acceleration", 1.0),
    "m/s2": ("acceleration", 1.0),
    "m/s²": ("acceleration", 1.0),
    "g": ("acceleration", G),
    "Pa": ("pressure", 1.0),
    "kPa": ("pressure", 1.0e3),
    "MPa": ("pressure", 1.0e6),
    "bar": ("pressure", BAR),
    "mbar": ("pressure", BAR * 1e-3),
    "psi": ("pressure", 6894.757293168),
    "m": ("length", 1.0),
    "cm": ("length", 1.0e-2),
    "mm": ("length", 1.0e-3),
    "": ("none", 1.0),
    "-": ("none", 1.0),
}

# input name -> accepted dimensions
INPUTS: dict[str, tuple[str, ...]] = {
    "vx": ("speed",),
    "ax": ("acceleration",),
    "ay": ("acceleration",),
    "yaw_rate": ("angular_rate",),
    "swa": ("angle",),
    **{f"wheel_speed_{w}": ("angular_rate", "speed") for w in WHEELS},
    "brake_pressure": ("pressure",),
    "brake_switch": ("none",),
    **{f"deflection_{w}": ("length",) for w in WHEELS},
}
INPUT_NAMES = tuple(INPUTS)
WHEEL_SPEED_INPUTS = tuple(f"wheel_speed_{w}" for w in WHEELS)
DEFLECTION_INPUTS = tuple(f"deflection_{w}" for w in WHEELS)
INPUT_GROUPS = {  # InputStale bit -> inputs (the status frame's bitmask)
    0: WHEEL_SPEED_INPUTS,
    1: ("vx",),
    2: ("ax", "ay", "yaw_rate"),
    3: ("swa",),
    4: ("brake_pressure", "brake_switch"),
    5: DEFLECTION_INPUTS,
}
# InputStale bit -> its name (status frame, monitor, recordings, fleet tables)
STALE_GROUP_NAMES = ("wheels", "vx", "imu", "steering", "brake", "suspension")
OUTPUT_MESSAGES = ("BS_Mass", "BS_Mu", "BS_BrakeForce", "BS_WheelLoad")
STATUS_MESSAGE = "BS_Status"
DIAG_MESSAGE = "BS_Diag"  # optional: sent with BS_Status when the output DBC has it
ESTIMATOR_METHODS = ("brakesense", "paper")  # [estimator] method
_INPUT_KEYS = {
    "message",
    "signal",
    "unit",
    "factor",
    "offset",
    "sign",
    "timeout_ms",
    "range",
    "check_range",
    "on_values",
}
_CONFIG_KEYS = {  # the top-level keys and tables
    "vehicle",
    "nominal_mass_kg",
    "can",
    "inputs",
    "output",
    "estimator",
    "service",
    "record",
    "e2e",
}


def units_of(dims: tuple[str, ...]) -> list[str]:
    return [u for u, (d, _) in UNITS.items() if d in dims and u not in ("", "-")]


@dataclass(frozen=True)
class InputSpec:
    """One estimator input: where it comes from and ``si = scale * sum(signals) + bias``."""

    name: str
    message: str
    signals: tuple[str, ...]
    scale: float
    bias: float
    timeout_ms: float
    range: tuple[float | None, float | None] | None = None
    check_range: bool = True
    # brake_switch: values meaning pressed (None: non-zero)
    on_values: tuple[float, ...] | None = None
    unit: str = ""
    # the message's DBC cycle time (GenMsgCycleTime), None where it has none
    cycle_ms: float | None = None


@dataclass(frozen=True)
class OutputConfig:
    enabled: bool = True
    cycle_ms: int = 10
    status_cycle_ms: int = 100
    # message name -> CAN ID (overrides of the DBC)
    ids: dict[str, int] = field(default_factory=dict)
    extended_ids: bool = False
    dbc_path: Path | None = None  # None: the shipped brakesense.dbc
    # bus safety: another node sending on one of brakesense's output IDs stops all transmission
    # (fail silent) until none has been seen for foreign_resume_ms of data time (0: stay silent
    # until restarted)
    stop_on_foreign: bool = True
    foreign_resume_ms: float = 2000.0


@dataclass(frozen=True)
class InputE2E:
    """End-to-end protection of one input message (``[e2e.<message>]``): its alive counter and
    CRC."""

    message: str
    counter: str | None = None  # counter signal: +1 per transmission, 0 after counter_max
    counter_max: int = 14
    max_delta: int = 1  # a step up to this is accepted (max_delta - 1 frames lost on the way)
    # CRC-8/SAE-J1850 over data_id (low, high byte) and the other payload bytes
    crc: str | None = None
    data_id: int = 0
    clean_ms: float = 500.0  # after a failure, the message's frames are used again after this long


@dataclass(frozen=True)
class RecordConfig:
    dir: Path | None = None
    chunk_kib: int = 64
    rotate_mib: float = 256.0
    rotate_min: float = 60.0
    keep_mib: float = 4096.0  # delete the oldest recordings beyond this total (0: keep everything)
    flush_ms: float = 100.0
    raw: bool = True
    inputs: bool = True
    estimates: bool = True
    queue_size: int = 200_000
    # after a write error (disk full, directory gone): try a new file this often
    retry_s: float = 5.0
    # frames, inputs and estimates as protobuf (records_pb); "json": as text
    encoding: str = "protobuf"
    # chunk and message indexes (Foxglove seeks with them); false: a third smaller at full traffic,
    # read in file order (python's mcap, Foxglove's unindexed source, replay)
    indexes: bool = True
    # zstd's level; 9 at full traffic without indexes: 224 -> 216 kB/s for ~13 ms more CPU per
    # second of data (README "Performance")
    compression_level: int = 3


@dataclass(frozen=True)
class ServiceConfig:
    source: str
    vehicle: VehicleParams
    vehicle_ref: str
    dbc_path: Path
    inputs: dict[str, InputSpec]
    nominal_mass_kg: float
    output: OutputConfig = field(default_factory=OutputConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    interface: str = "socketcan"
    channel: str = "can0"
    interface_named: bool = False  # [can] names the interface (else python-can's configuration may)
    channel_named: bool = False  # [can] names the channel
    bus_kwargs: tuple[
        tuple[str, object], ...
    ] = ()  # for can.Bus: bitrate, fd, data_bitrate, [can.bus_kwargs]
    tick_ms: int = 1
    stale_factor: float = 3.0
    silence_timeout_ms: float = 500.0
    late_ms: float = 1.0
    friction_model: Path | None = None
    tire_map: Path | None = None
    brake_pressure_threshold_Pa: float = 0.5 * BAR
    mu_prior: float = 1.0
    # or "paper": without brakesense's additions (EstimatorConfig.paper())
    method: str = "brakesense"
    degradations: tuple[str, ...] = ()
    # [estimator.checks]: SignalCheckConfig overrides (brake_switch is set from the inputs)
    signal_checks: tuple[tuple[str, float | bool], ...] = ()
    e2e: tuple[InputE2E, ...] = ()  # [e2e.<message>]: input messages with a counter and/or CRC

    @property
    def has_suspension(self) -> bool:
        return all(k in self.inputs for k in DEFLECTION_INPUTS)

    @property
    def brake_switch_only(self) -> bool:
        return "brake_pressure" not in self.inputs

    def with_(self, **changes) -> ServiceConfig:
        return replace(self, **changes)


# --- helpers
# -----------------------------------------------------------------------------------------
def _num(
    v, where: str, lo: float | None = None, hi: float | None = None, integer: bool = False
) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where} must be a {'whole ' if integer else ''}number, got {v!r}")
    if integer and int(v) != v:
        raise ConfigError(f"{where} must be a whole number, got {v!r}")
    if lo is not None and v < lo or hi is not None and v > hi:
        rng = (
            f"between {lo:g} and {hi:g}"
            if lo is not None and hi is not None
            else (f">= {lo:g}" if lo is not None else f"<= {hi:g}")
        )
        raise ConfigError(f"{where} must be {rng}, got {v!r}")
    return int(v) if integer else float(v)


def _bool(v, where: str) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"{where} must be true or false, got {v!r}")
    return v


def _str(v, where: str) -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{where} must be a non-empty string, got {v!r}")
    return v


def _table(data: dict, key: str, where: str) -> dict:
    v = data.get(key, {})
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: '{key}' must be a table ([{key}]), got {v!r}")
    return v


def _unknown(table: dict, allowed: set[str], where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        close = difflib.get_close_matches(extra[0], sorted(allowed), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ConfigError(
            f"{where}: unknown key '{extra[0]}'{hint}; valid keys: {', '.join(sorted(allowed))}"
        )


def _resolve(base: Path | None, p: str) -> Path:
    q = Path(p).expanduser()
    return q if q.is_absolute() or base is None else base / q


def resolve_config_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.is_file():
        return p
    if not p.suffix:
        q = CONFIG_DIR / f"{name_or_path}.toml"
        if q.is_file():
            return q
    shipped = ", ".join(sorted(q.stem for q in CONFIG_DIR.glob("*.toml")))
    raise ConfigError(
        f"configuration '{name_or_path}' not found; give a TOML path or a shipped name ({shipped})"
    )


def load_config(name_or_path: str | Path = DEFAULT_CONFIG, **overrides) -> ServiceConfig:
    """Read and check a service configuration file (path or shipped name)."""
    path = resolve_config_path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start}); save it as UTF-8 "
            f"TOML"
        ) from exc
    except OSError as exc:
        raise ConfigError(
            f"{path}: cannot read it ({exc.strerror or exc}); check the path and its permissions"
        ) from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc}); fix the syntax") from exc

    # else its first table would be dumped into the error
    if kind_of_toml(data) in (
        "vehicle",
        "scenario",
    ):
        raise ConfigError(wrong_kind(path, data, "a service configuration", "--config"))
    return config_from_dict(data, str(path), path.parent, **overrides)


def config_from_dict(
    data: dict, source: str = "<config>", base_dir: Path | None = None, **overrides
) -> ServiceConfig:
    """Build a :class:`ServiceConfig` from a parsed TOML table (paths relative to ``base_dir``)."""
    _unknown(data, _CONFIG_KEYS, source)
    # in dependency order: the inputs need the DBC and stale_factor, [e2e] and [output] the inputs
    vref, vehicle = _parse_vehicle(data, base_dir, source)
    can = _parse_can(_table(data, "can", source), base_dir, source)
    db = load_dbc(can.dbc_path)
    svc = _parse_service(_table(data, "service", source), source)
    inputs = _parse_inputs(_table(data, "inputs", source), db, vehicle, svc.stale_factor, source)
    degradations = _check_inputs(inputs, source)
    e2e = _parse_e2e(_table(data, "e2e", source), inputs, db, source)
    nominal = _parse_nominal_mass(data, vehicle, source)
    if not all(k in inputs for k in DEFLECTION_INPUTS):
        degradations.append(
            f"no suspension deflection inputs: the mass is the configured nominal "
            f"{nominal:g} kg (set nominal_mass_kg; BS_Mass.MassNominal = 1)"
        )
    output = _parse_output(
        _table(data, "output", source), base_dir, inputs, db, f"{source} [output]"
    )
    est = _parse_estimator(_table(data, "estimator", source), base_dir, source)
    record = _parse_record(_table(data, "record", source), base_dir, f"{source} [record]")
    cfg = ServiceConfig(
        source=source,
        vehicle=vehicle,
        vehicle_ref=vref,
        dbc_path=can.dbc_path,
        inputs=inputs,
        nominal_mass_kg=nominal,
        output=output,
        record=record,
        interface=can.interface,
        channel=can.channel,
        tick_ms=svc.tick_ms,
        stale_factor=svc.stale_factor,
        silence_timeout_ms=svc.silence_timeout_ms,
        late_ms=svc.late_ms,
        interface_named=can.interface_named,
        channel_named=can.channel_named,
        bus_kwargs=can.bus_kwargs,
        friction_model=est.friction_model,
        tire_map=est.tire_map,
        brake_pressure_threshold_Pa=est.brake_pressure_threshold_Pa,
        mu_prior=est.mu_prior,
        method=est.method,
        degradations=tuple(degradations),
        signal_checks=est.signal_checks,
        e2e=e2e,
    )
    return cfg.with_(**overrides) if overrides else cfg


@dataclass(frozen=True)
class _CanSection:
    """``[can]``: the bus to open and the car's DBC."""

    interface: str
    channel: str
    interface_named: bool
    channel_named: bool
    bus_kwargs: tuple[tuple[str, object], ...]
    dbc_path: Path


@dataclass(frozen=True)
class _ServiceSection:
    """``[service]``: the tick and the input timing."""

    tick_ms: int
    stale_factor: float
    silence_timeout_ms: float
    late_ms: float


@dataclass(frozen=True)
class _EstimatorSection:
    """``[estimator]``: the model files, the estimator's settings and its input checks."""

    signal_checks: tuple[tuple[str, float | bool], ...]
    friction_model: Path | None
    tire_map: Path | None
    brake_pressure_threshold_Pa: float
    mu_prior: float
    method: str


def _parse_vehicle(data: dict, base_dir: Path | None, source: str) -> tuple[str, VehicleParams]:
    """The ``vehicle`` reference as written and the vehicle it names (shipped name or path)."""
    vref = data.get("vehicle", "c_class")
    if not isinstance(vref, str):
        raise ConfigError(
            f"{source}: 'vehicle' must be a shipped vehicle name or a path to a vehicle TOML, got "
            f"{vref!r}"
        )
    vpath = _resolve(base_dir, vref) if Path(vref).suffix else vref
    return vref, load_vehicle(vpath)


def _parse_can(can: dict, base_dir: Path | None, source: str) -> _CanSection:
    _unknown(
        can,
        {"interface", "channel", "dbc", "bitrate", "fd", "data_bitrate", "bus_kwargs"},
        f"{source} [can]",
    )
    interface = _str(can.get("interface", "socketcan"), f"{source}: [can] interface")
    channel = _str(str(can.get("channel", "can0")), f"{source}: [can] channel")
    bus_kwargs = _parse_bus_kwargs(can, source)
    dbc_ref = _str(can.get("dbc", "brakesense"), f"{source}: [can] dbc")
    return _CanSection(
        interface=interface,
        channel=channel,
        # whether [can] names them: else python-can's own configuration may
        interface_named="interface" in can,
        channel_named="channel" in can,
        bus_kwargs=bus_kwargs,
        dbc_path=_dbc_path(dbc_ref, base_dir, f"{source}: [can] dbc"),
    )


def _parse_service(svc: dict, source: str) -> _ServiceSection:
    _unknown(
        svc, {"tick_ms", "stale_factor", "silence_timeout_ms", "late_ms"}, f"{source} [service]"
    )
    where = f"{source}: [service]"
    return _ServiceSection(
        tick_ms=int(_num(svc.get("tick_ms", 1), f"{where} tick_ms", 1, 10, integer=True)),
        stale_factor=_num(svc.get("stale_factor", 3.0), f"{where} stale_factor", 1.0, 100.0),
        silence_timeout_ms=_num(
            svc.get("silence_timeout_ms", 500.0), f"{where} silence_timeout_ms", 10.0, 60000.0
        ),
        late_ms=_num(svc.get("late_ms", 1.0), f"{where} late_ms", 0.1, 1000.0),
    )


def _parse_inputs(
    table: dict, db, vehicle: VehicleParams, stale_factor: float, source: str
) -> dict[str, InputSpec]:
    inputs: dict[str, InputSpec] = {}
    for name, spec in table.items():
        if name not in INPUTS:
            raise ConfigError(
                f"{source}: unknown input '[inputs.{name}]'; inputs are: {', '.join(INPUT_NAMES)}"
            )
        inputs[name] = _parse_input(
            name, spec, db, vehicle, stale_factor, f"{source}: [inputs.{name}]"
        )
    return inputs


def _parse_nominal_mass(data: dict, vehicle: VehicleParams, source: str) -> float:
    """``nominal_mass_kg``: the mass reported without deflection inputs (default: empty)."""
    return _num(
        data.get("nominal_mass_kg", vehicle.m_empty_kg),
        f"{source}: nominal_mass_kg",
        vehicle.m_unsprung_total_kg + 1.0,
        20000.0,
    )


def _parse_estimator(est: dict, base_dir: Path | None, source: str) -> _EstimatorSection:
    _unknown(
        est,
        {
            "friction_model",
            "tire_map",
            "brake_pressure_threshold_bar",
            "mu_prior",
            "method",
            "checks",
        },
        f"{source} [estimator]",
    )
    where = f"{source}: [estimator]"
    checks = _parse_checks(_table(est, "checks", f"{source} [estimator]"), source)
    fm = _optional_path(est.get("friction_model"), base_dir, f"{where} friction_model")
    tm = _optional_path(est.get("tire_map"), base_dir, f"{where} tire_map")
    thr = _num(
        est.get("brake_pressure_threshold_bar", 0.5),
        f"{where} brake_pressure_threshold_bar",
        0.01,
        50.0,
    )
    mu_prior = _num(est.get("mu_prior", 1.0), f"{where} mu_prior", 0.05, 2.0)
    method = est.get("method", "brakesense")
    if method not in ESTIMATOR_METHODS:
        raise ConfigError(
            f"{source}: [estimator] method = {method!r}; use one of {list(ESTIMATOR_METHODS)} "
            f"(\"paper\": the paper's algorithms without brakesense's filters and force balance)"
        )
    return _EstimatorSection(checks, fm, tm, thr * BAR, mu_prior, method)


def _optional_path(v, base_dir: Path | None, where: str) -> Path | None:
    """A path key's value relative to ``base_dir``, or None where the key is absent."""
    return _resolve(base_dir, _str(v, where)) if v is not None else None


def _parse_checks(table: dict, source: str) -> tuple[tuple[str, float | bool], ...]:
    """``[estimator.checks]``: the input checks' settings by their ``SignalCheckConfig`` names (SI
    units in the names), validated here so that a bad value fails at load, not at the first tick."""
    # from the inputs
    names = {f.name for f in fields(SignalCheckConfig)} - {
        "brake_switch",
        "frame_period_s",
    }
    _unknown(table, names, f"{source} [estimator.checks]")
    where = f"{source}: [estimator.checks]"
    items = []
    for k, v in sorted(table.items()):
        items.append((k, _bool(v, f"{where} {k}") if k == "enabled" else _num(v, f"{where} {k}")))
    try:
        SignalCheckConfig(**dict(items))
    except ValueError as exc:
        raise ConfigError(f"{where} {exc}") from None
    return tuple(items)


def _parse_bus_kwargs(can: dict, source: str) -> tuple[tuple[str, object], ...]:
    """``[can]`` bitrate, fd, data_bitrate and ``[can.bus_kwargs]``: keyword arguments for
    python-can's Bus."""
    kw: dict = {}
    for key in ("bitrate", "data_bitrate"):
        if key in can:
            kw[key] = int(_num(can[key], f"{source}: [can] {key}", 1, 20_000_000, integer=True))
    if "fd" in can:
        kw["fd"] = _bool(can["fd"], f"{source}: [can] fd")
    extra = can.get("bus_kwargs", {})
    if not isinstance(extra, dict):
        raise ConfigError(
            f"{source}: [can] bus_kwargs must be a table of python-can Bus keyword arguments, e.g. "
            f"bus_kwargs = {{ receive_own_messages = false }}"
        )
    kw.update(extra)
    return tuple(sorted(kw.items()))


_E2E_KEYS = {"counter", "counter_max", "max_delta", "crc", "data_id", "clean_ms"}


def _parse_e2e(table: dict, inputs: dict[str, InputSpec], db, source: str) -> tuple[InputE2E, ...]:
    """``[e2e.<message>]`` tables: each names an input message and its counter and/or CRC signal."""
    used = sorted({spec.message for spec in inputs.values()})
    out = []
    for mname, t in table.items():
        where = f"{source}: [e2e.{mname}]"
        if mname not in used:
            raise ConfigError(
                f"{where}: '{mname}' is not an input message{_close(mname, used)}; inputs come "
                f"from {', '.join(used)}"
            )
        if not isinstance(t, dict):
            raise ConfigError(
                f'{where} must be a table like {{ counter = "...", crc = "...", data_id = ... }}'
            )
        _unknown(t, _E2E_KEYS, f"{source} [e2e.{mname}]")
        msg = db.get_message_by_name(mname)
        names = [sg.name for sg in msg.signals]
        counter, crc = t.get("counter"), t.get("crc")
        if counter is None and crc is None:
            raise ConfigError(f"{where} needs 'counter' or 'crc' (signal names in {mname})")
        for key, sig in (("counter", counter), ("crc", crc)):
            if sig is not None and (not isinstance(sig, str) or sig not in names):
                raise ConfigError(
                    f"{where} {key}: {mname} has no signal {sig!r}{_close(str(sig), names)}"
                )
        cmax = 14
        if counter is not None:
            cs = msg.get_signal_by_name(counter)
            if cs.length > 16 or cs.is_signed or cs.scale != 1 or cs.offset != 0:
                raise ConfigError(
                    f"{where} counter: '{counter}' must be an unsigned raw integer of at most 16 "
                    "bits"
                )
            dflt = int(cs.maximum) if cs.maximum is not None else (1 << cs.length) - 1
            cmax = int(
                _num(
                    t.get("counter_max", dflt),
                    f"{where} counter_max",
                    1,
                    (1 << cs.length) - 1,
                    integer=True,
                )
            )
        if crc is not None:
            c = msg.get_signal_by_name(crc)
            if c.length != 8 or c.start % 8 != (0 if c.byte_order == "little_endian" else 7):
                raise ConfigError(f"{where} crc: '{crc}' must be one whole byte of the payload")
        out.append(
            InputE2E(
                message=mname,
                counter=counter,
                counter_max=cmax,
                max_delta=int(
                    _num(t.get("max_delta", 1), f"{where} max_delta", 1, max(1, cmax), integer=True)
                ),
                crc=crc,
                data_id=int(_num(t.get("data_id", 0), f"{where} data_id", 0, 0xFFFF, integer=True)),
                clean_ms=_num(t.get("clean_ms", 500.0), f"{where} clean_ms", 0.0, 60000.0),
            )
        )
    return tuple(out)


def _dbc_path(ref: str, base_dir: Path | None, where: str) -> Path:
    if not Path(ref).suffix:
        p = DBC_DIR / f"{ref}.dbc"
        if p.is_file():
            return p
    p = _resolve(base_dir, ref)
    if not p.is_file():
        shipped = ", ".join(sorted(q.stem for q in DBC_DIR.glob("*.dbc")))
        raise ConfigError(
            f"{where}: DBC '{ref}' not found (looked for {p}); give a path relative to the "
            f"configuration file or a shipped name ({shipped})"
        )
    return p


def _parse_input(
    name: str, spec, db, vehicle: VehicleParams, stale_factor: float, where: str
) -> InputSpec:
    mname, msg, sigs = _input_signals(spec, db, where)
    unit = _input_unit(name, spec, msg, sigs[0], where)
    scale, bias = _input_scale(name, spec, unit, vehicle, where)
    cycle = msg.cycle_time
    default_timeout = stale_factor * cycle if cycle else 100.0
    timeout = _num(spec.get("timeout_ms", default_timeout), f"{where} timeout_ms", 1.0, 60000.0)
    rng = _input_range(spec.get("range"), where)
    check = _bool(spec.get("check_range", True), f"{where} check_range")
    on_values = _input_on_values(name, spec.get("on_values"), where)
    return InputSpec(
        name,
        mname,
        tuple(sigs),
        scale,
        bias,
        timeout,
        rng,
        check,
        on_values,
        unit,
        float(msg.cycle_time) if msg.cycle_time else None,
    )


def _input_signals(spec, db, where: str) -> tuple[str, Any, list[str]]:
    """An input table's message name, its DBC message and the signal names, checked."""
    if not isinstance(spec, dict):
        raise ConfigError(
            f'{where} must be a table like {{ message = "...", signal = "...", unit = "..." }}, '
            f"got {spec!r}"
        )
    _unknown(spec, _INPUT_KEYS, where)
    if "message" not in spec or "signal" not in spec:
        raise ConfigError(f"{where} needs 'message' and 'signal' (names in the DBC)")
    mname = _str(spec["message"], f"{where} message")
    try:
        msg = db.get_message_by_name(mname)
    except KeyError:
        close = _close(mname, [m.name for m in db.messages])
        raise ConfigError(f"{where}: message '{mname}' is not in the DBC{close}") from None
    sigs = spec["signal"]
    sigs = [sigs] if isinstance(sigs, str) else sigs
    if not isinstance(sigs, list) or not sigs or not all(isinstance(s, str) and s for s in sigs):
        raise ConfigError(
            f"{where}: 'signal' must be a signal name or a list of names, got {spec['signal']!r}"
        )
    names = [s.name for s in msg.signals]
    for s in sigs:
        if s not in names:
            raise ConfigError(f"{where}: message '{mname}' has no signal '{s}'{_close(s, names)}")
    return mname, msg, sigs


def _input_unit(name: str, spec: dict, msg, first_signal: str, where: str) -> str:
    """The input's named unit (a key of :data:`UNITS`), checked against the input's dimensions."""
    dims = INPUTS[name]
    if "unit" in spec:
        unit = spec["unit"]
        if not isinstance(unit, str) or unit not in UNITS:
            raise ConfigError(
                f"{where}: unknown unit {unit!r}; use one of: {', '.join(units_of(dims)) or 'none'}"
            )
    else:
        dbc_unit = msg.get_signal_by_name(first_signal).unit or ""
        unit = _implied_unit(name, spec, first_signal, dbc_unit, where)
    dim = UNITS[unit][0]
    if dim not in dims:
        raise ConfigError(
            f"{where}: unit '{unit}' is a {dim} unit but {name} needs {' or '.join(dims)}; use one "
            f"of: {', '.join(units_of(dims)) or 'no unit'}"
        )
    return unit


def _implied_unit(name: str, spec: dict, first_signal: str, dbc_unit: str, where: str) -> str:
    """The unit of an input table without ``unit``: implied by ``factor`` or the DBC's unit."""
    dims = INPUTS[name]
    if name == "brake_switch":
        return ""
    if "factor" in spec:
        return _si_unit(dims[0])  # factor given, no unit: the factor converts to SI
    if dbc_unit in UNITS and UNITS[dbc_unit][0] in dims:
        return dbc_unit
    if dbc_unit in UNITS and dbc_unit not in ("", "-"):
        raise ConfigError(
            f"{where}: signal '{first_signal}' is in {dbc_unit!r}, an {UNITS[dbc_unit][0]} unit "
            f"but {name} needs {' or '.join(dims)}; map the signal that carries it, or set unit = "
            "... if the DBC's unit is wrong"
        )
    raise ConfigError(
        f"{where}: the DBC unit of '{first_signal}' is {dbc_unit!r}, which brakesense cannot "
        f"convert; add unit = one of {', '.join(units_of(dims))} (or factor = ... to SI)"
    )


def _input_scale(
    name: str, spec: dict, unit: str, vehicle: VehicleParams, where: str
) -> tuple[float, float]:
    """``(scale, bias)`` of ``si = scale * sum(signals) + bias`` (:class:`InputSpec`)."""
    dim, k_unit = UNITS[unit]
    factor = _num(spec.get("factor", 1.0), f"{where} factor")
    if factor == 0:
        raise ConfigError(f"{where} factor must not be 0")
    offset = _num(spec.get("offset", 0.0), f"{where} offset")
    sign = spec.get("sign", 1)
    if sign not in (1, -1) or isinstance(sign, bool):
        raise ConfigError(f"{where} sign must be 1 or -1, got {sign!r}")
    scale = sign * k_unit * factor
    bias = sign * k_unit * offset
    if name.startswith("wheel_speed_") and dim == "speed":
        scale /= vehicle.r_eff_m  # circumferential speed -> spin speed
        bias /= vehicle.r_eff_m
    return scale, bias


def _input_range(rng, where: str) -> tuple[float, float] | None:
    """``range = [lo, hi]`` (DBC units), or None where the key is absent."""
    if rng is None:
        return None
    if not (
        isinstance(rng, list)
        and len(rng) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in rng)
        and rng[0] < rng[1]
    ):
        raise ConfigError(
            f"{where} range must be [low, high] with low < high (DBC units), got {rng!r}"
        )
    return (float(rng[0]), float(rng[1]))


def _input_on_values(name: str, on_values, where: str) -> tuple[float, ...] | None:
    """``on_values`` (brake_switch only), or None where the key is absent."""
    if on_values is None:
        return None
    if name != "brake_switch":
        raise ConfigError(f"{where}: on_values only applies to brake_switch; remove it")
    if not (
        isinstance(on_values, list)
        and on_values
        and all(isinstance(v, (int, float)) for v in on_values)
    ):
        raise ConfigError(
            f"{where} on_values must be a list of numbers, e.g. [1], got {on_values!r}"
        )
    return tuple(float(v) for v in on_values)


def _si_unit(dim: str) -> str:
    return {
        "speed": "m/s",
        "angular_rate": "rad/s",
        "angle": "rad",
        "acceleration": "m/s^2",
        "pressure": "Pa",
        "length": "m",
        "none": "",
    }[dim]


def _close(name: str, options: list[str]) -> str:
    m = difflib.get_close_matches(name, options, n=3)
    return (
        f"; did you mean {', '.join(repr(x) for x in m)}?"
        if m
        else f"; it has: {', '.join(sorted(options)[:12])}" + (", ..." if len(options) > 12 else "")
    )


def _check_inputs(inputs: dict[str, InputSpec], source: str) -> list[str]:
    missing = [k for k in WHEEL_SPEED_INPUTS if k not in inputs]
    if missing:
        raise ConfigError(
            f"{source}: [inputs] lacks {', '.join(missing)}; the four wheel speeds are required "
            f'(e.g. {missing[0]} = {{ message = "...", signal = "...", unit = "km/h" }})'
        )
    if "brake_pressure" not in inputs and "brake_switch" not in inputs:
        raise ConfigError(
            f"{source}: [inputs] needs brake_pressure or brake_switch (or both) to know when the "
            f"driver brakes"
        )
    defl = [k for k in DEFLECTION_INPUTS if k in inputs]
    if defl and len(defl) != 4:
        raise ConfigError(
            f"{source}: [inputs] has {', '.join(defl)} but not all four deflection inputs; map "
            f"deflection_FL, _FR, _RL and _RR, or none"
        )
    out = []
    if "brake_pressure" not in inputs:
        out.append(
            "no brake pressure input: braking is detected from the brake switch only "
            "(BS_Mass.BrakeSwitchOnly = 1)"
        )
    if "vx" not in inputs:
        out.append(
            "no vehicle speed input: vx = the fastest wheel's circumferential speed (biased during "
            "braking)"
        )
    for k, what in (
        ("ax", "longitudinal load transfer"),
        ("ay", "lateral load transfer"),
        ("yaw_rate", "wheel-axle speed correction"),
        ("swa", "steering checks"),
    ):
        if k not in inputs:
            out.append(f"no {k} input: 0 is used (no {what})")
    return out


def _parse_output(
    t: dict, base_dir: Path | None, inputs: dict[str, InputSpec], in_db, where: str
) -> OutputConfig:
    _unknown(
        t,
        {
            "enabled",
            "cycle_ms",
            "status_cycle_ms",
            "ids",
            "extended_ids",
            "dbc",
            "stop_on_foreign",
            "foreign_resume_ms",
        },
        where,
    )
    enabled = _bool(t.get("enabled", True), f"{where} enabled")
    stop_on_foreign = _bool(t.get("stop_on_foreign", True), f"{where} stop_on_foreign")
    resume_ms = _num(t.get("foreign_resume_ms", 2000.0), f"{where} foreign_resume_ms", 0.0, 3.6e6)
    cycle = _num(t.get("cycle_ms", 10), f"{where} cycle_ms", 1, 1000, integer=True)
    status = _num(
        t.get("status_cycle_ms", 100), f"{where} status_cycle_ms", 10, 10000, integer=True
    )
    ext = _bool(t.get("extended_ids", False), f"{where} extended_ids")
    dbc = t.get("dbc")
    dbc_path = (
        _dbc_path(_str(dbc, f"{where} dbc"), base_dir, f"{where} dbc") if dbc is not None else None
    )
    names = _output_messages(load_dbc(dbc_path), where)
    ids = _output_ids(t.get("ids", {}), names, ext, where)
    _check_unique_ids(ids, where)
    _check_bus_conflicts(ids, ext, inputs, in_db, where)
    return OutputConfig(enabled, cycle, status, ids, ext, dbc_path, stop_on_foreign, resume_ms)


def _output_messages(db, where: str) -> dict[str, Any]:
    """The output DBC's messages by name, checked to have every message brakesense sends."""
    names = {m.name: m for m in db.messages}
    for m in (*OUTPUT_MESSAGES, STATUS_MESSAGE):
        if m not in names:
            raise ConfigError(
                f"{where} dbc: the output DBC lacks message '{m}'; use dbc/brakesense.dbc or a "
                "copy of it"
            )
    return names


def _output_ids(ids_t, names: dict[str, Any], ext: bool, where: str) -> dict[str, int]:
    """CAN ID per output message: the output DBC's, overridden by ``[output.ids]``."""
    if not isinstance(ids_t, dict):
        raise ConfigError(f"{where} ids must be a table of message = CAN ID, e.g. BS_Mass = 0x3A0")
    limit = 0x1FFFFFFF if ext else 0x7FF
    ids = {m: names[m].frame_id for m in (*OUTPUT_MESSAGES, STATUS_MESSAGE)}
    # optional, sent only when configured: no new ID appears on a bus unasked
    if DIAG_MESSAGE in ids_t:
        if DIAG_MESSAGE not in names:
            raise ConfigError(
                f"{where} ids: the output DBC has no message '{DIAG_MESSAGE}'; remove it or use "
                f"dbc/brakesense.dbc"
            )
        ids[DIAG_MESSAGE] = names[DIAG_MESSAGE].frame_id
    for k, v in ids_t.items():
        if k not in ids:
            raise ConfigError(
                f"{where} ids: unknown message '{k}'; output messages: {', '.join(ids)}"
            )
        ids[k] = _num(v, f"{where} ids.{k}", 0, limit, integer=True)
    return ids


def _check_unique_ids(ids: dict[str, int], where: str) -> None:
    seen: dict[int, str] = {}
    for k, v in ids.items():
        if v in seen:
            raise ConfigError(
                f"{where} ids: {k} and {seen[v]} both use CAN ID {v:#x}; give each its own ID"
            )
        seen[v] = k


def _check_bus_conflicts(
    ids: dict[str, int], ext: bool, inputs: dict[str, InputSpec], in_db, where: str
) -> None:
    """No output ID may be one another node of the car sends on (an input or any DBC message)."""
    in_ids = {in_db.get_message_by_name(s.message).frame_id: s.message for s in inputs.values()}
    ours = {*OUTPUT_MESSAGES, STATUS_MESSAGE, DIAG_MESSAGE}
    # every other message of the car's DBC: another node sends it, and two senders on one ID corrupt
    # both (at run time brakesense would see that node on its own ID and fall silent)
    car = {
        (m.frame_id, bool(m.is_extended_frame)): m.name
        for m in in_db.messages
        if m.name not in ours
    }
    for k, v in ids.items():
        if v in in_ids:
            raise ConfigError(
                f"{where} ids.{k} = {v:#x} is also the input message {in_ids[v]}; choose a free "
                "CAN ID"
            )
        if (v, ext) in car:
            raise ConfigError(
                f"{where} ids.{k} = {v:#x} is message {car[(v, ext)]} of the car's DBC; another "
                "node sends on it: choose a CAN ID no message of the DBC uses"
            )


def _parse_record(t: dict, base_dir: Path | None, where: str) -> RecordConfig:
    _unknown(
        t,
        {
            "dir",
            "chunk_kib",
            "rotate_mib",
            "rotate_min",
            "keep_mib",
            "flush_ms",
            "raw",
            "inputs",
            "estimates",
            "queue_size",
            "retry_s",
            "encoding",
            "indexes",
            "compression_level",
        },
        where,
    )
    enc = t.get("encoding", "protobuf")
    if enc not in ("protobuf", "json"):
        raise ConfigError(
            f'{where} encoding = {enc!r}: use "protobuf" (compact, Foxglove decodes it) or "json"'
        )
    d = t.get("dir")
    d = _resolve(base_dir, _str(d, f"{where} dir")) if d is not None else None
    return RecordConfig(
        dir=d,
        chunk_kib=_num(t.get("chunk_kib", 64), f"{where} chunk_kib", 4, 16384, integer=True),
        rotate_mib=_num(t.get("rotate_mib", 256.0), f"{where} rotate_mib", 0.01, 1.0e6),
        rotate_min=_num(t.get("rotate_min", 60.0), f"{where} rotate_min", 0.01, 1.0e6),
        keep_mib=_num(t.get("keep_mib", 4096.0), f"{where} keep_mib", 0.0, 1.0e9),
        flush_ms=_num(t.get("flush_ms", 100.0), f"{where} flush_ms", 10.0, 10000.0),
        raw=_bool(t.get("raw", True), f"{where} raw"),
        inputs=_bool(t.get("inputs", True), f"{where} inputs"),
        estimates=_bool(t.get("estimates", True), f"{where} estimates"),
        queue_size=_num(
            t.get("queue_size", 200_000), f"{where} queue_size", 1000, 10_000_000, integer=True
        ),
        retry_s=_num(t.get("retry_s", 5.0), f"{where} retry_s", 0.05, 3600.0),
        encoding=enc,
        indexes=_bool(t.get("indexes", True), f"{where} indexes"),
        compression_level=_num(
            t.get("compression_level", 3), f"{where} compression_level", 1, 19, integer=True
        ),
    )
