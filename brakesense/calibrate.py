"""``brakesense calibrate VEHICLE.toml [--tire FILE.tir] --out DIR``: everything brakesense needs
for one car.

From the car's parameters alone, four steps, each written into DIR:

1. ``vehicle``: ``DIR/vehicle.toml``, the vehicle file with the empty car's static strut deflections
   ``s0_mm`` (what ``brakesense vehicle-calibrate`` computes) and its tire copied beside it
   (``DIR/<tire>.tir``, so DIR is self-contained: a relative ``tire_file`` resolves beside the
   vehicle file);
2. ``tire_map``: ``DIR/tire_map.npz``, the reference map FX0(Fz, slip) of that tire (load curves
   extended for heavy cars, :func:`brakesense.estimation.tire_map.fz_curves_for`);
3. ``friction_model``: ``DIR/friction_ann.onnx``, the four friction networks trained on simulated
   runs of *that* car: the whole training design (``training_set`` plus the extra runs, masses
   scaled to the car's empty mass, speeds and friction unchanged), features with the car's own tire
   map; report in ``DIR/training/``. The model's metadata names the car and the sha256 of its
   vehicle and tire files;
4. ``config``: ``DIR/brakesense.toml``, a service configuration for ``serve``, ``replay`` and
   ``demo``: the DBC and signal mapping of ``--base-config`` (default: the shipped ``c_class_can``),
   with this car's vehicle file, model and tire map.

``DIR/calibration.json`` records for each step the sha256 of its inputs (file texts, design, seed,
epochs, options) and of its outputs; a rerun skips a step whose inputs are unchanged and whose
outputs are intact, and says so. A changed vehicle file redoes what depends on it (the tire map only
when its load curves change), a changed ``--epochs`` only the training.
"""

from __future__ import annotations

import ast
import hashlib
import json
import logging
import math
import re
import shlex
import shutil
import time
import tomllib
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path

from brakesense.errors import ConfigError, TireFileError
from brakesense.estimation.tire_map import TireMap, build_tire_map, fz_curves_for
from brakesense.filekind import check_kind
from brakesense.service.codec import DBC_DIR
from brakesense.service.config import CONFIG_DIR, load_config, resolve_config_path
from brakesense.service.core import build_estimator
from brakesense.sim.scenario import resolve_scenario_path
from brakesense.sprung_body import empty_static_deflections
from brakesense.tire import Pac2002Tire
from brakesense.training.dataset import DEFAULT_TRAINING_SCENARIO, extra_training_scenarios
from brakesense.training.job import (
    DEFAULT_EPOCHS,
    DEFAULT_SEED,
    TrainJob,
    check_torch,
    run_training,
)
from brakesense.vehicle import VEHICLE_DIR, VehicleParams, file_sha256, load_vehicle

log = logging.getLogger("brakesense.calibrate")

FORMAT = "brakesense.calibration/1"
STATE_FILE = "calibration.json"
VEHICLE_OUT = "vehicle.toml"
TIRE_MAP_OUT = "tire_map.npz"
MODEL_OUT = "friction_ann.onnx"
CONFIG_OUT = "brakesense.toml"
DESIGNS = ("full", "tiny")


# --- the record of finished steps
# -------------------------------------------------------------------------
@dataclass
class State:
    """``DIR/calibration.json``: per step the hash of its inputs and of each output file."""

    path: Path
    steps: dict[str, dict] = field(default_factory=dict)
    summary: dict = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> State:
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            return cls(path)  # none yet, or unreadable: every step is redone
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            return cls(path)
        return cls(path, dict(data.get("steps", {})), dict(data.get("summary", {})))

    def save(self) -> None:
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(
            json.dumps({"format": FORMAT, "steps": self.steps, "summary": self.summary}, indent=2)
            + "\n"
        )
        tmp.replace(self.path)  # a killed run leaves the old record, never half a file

    def done(self, step: str, inputs: str, out_dir: Path) -> bool:
        rec = self.steps.get(step)
        if not rec or rec.get("inputs_sha256") != inputs:
            return False
        outs = rec.get("outputs", {})
        return bool(outs) and all(
            (out_dir / f).is_file() and file_sha256(out_dir / f) == h for f, h in outs.items()
        )

    def finish(
        self, step: str, inputs: str, out_dir: Path, outputs: list[str], info: dict | None = None
    ) -> None:
        self.steps[step] = {
            "inputs_sha256": inputs,
            "outputs": {f: file_sha256(out_dir / f) for f in outputs},
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            **({"info": info} if info else {}),
        }
        self.save()


def inputs_hash(**parts) -> str:
    """sha256 of a step's inputs (JSON with sorted keys, so the same inputs give the same hash)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


# --- step 1: vehicle file with s0 and its tire beside it
# ----------------------------------------------
def _set_key(text: str, key: str, value: str) -> str:
    """Set a one-line ``key = value`` of the vehicle table (replaced in place, else added to the
    table)."""
    line = f"{key} = {value}"
    new, n = re.subn(rf"(?m)^[ \t]*{re.escape(key)}[ \t]*=.*$", lambda _: line, text)
    if n:
        return new
    m = re.search(r"(?m)^\[vehicle\][ \t]*(#.*)?$", text)
    if m:  # first key of the [vehicle] table
        return text[: m.end()] + "\n" + line + text[m.end() :]
    m = re.search(r"(?m)^\[", text)  # top-level keys: before any other table
    pos = m.start() if m else len(text)
    return text[:pos] + line + "\n" + text[pos:]


def write_vehicle(
    src: Path, params: VehicleParams, tire: Path, out_dir: Path
) -> tuple[Path, list[float]]:
    """``DIR/vehicle.toml`` (name, s0_mm, tire beside it) and the tire copy; returns the file and s0
    [mm]."""
    s0_mm = [round(float(v) * 1e3, 4) for v in empty_static_deflections(params)]
    tire_copy = out_dir / tire.name
    if tire.resolve() != tire_copy.resolve():
        shutil.copyfile(tire, tire_copy)
    text = src.read_text(encoding="utf-8")
    text = _set_key(text, "tire_file", json.dumps(tire.name))
    text = _set_key(text, "s0_mm", "[" + ", ".join(f"{v:.4f}" for v in s0_mm) + "]")
    # the file is vehicle.toml: keep the car's name
    text = _set_key(text, "name", json.dumps(params.name))
    # the source's name only: the file's sha256 goes into the model's metadata, and the same car
    # calibrated from another folder must hash the same
    header = (
        f"# Written by `brakesense calibrate` from {src.name}: s0_mm computed for the empty car, "
        f"tire_file copied beside this file.\n"
    )
    out = out_dir / VEHICLE_OUT
    out.write_text(header + text, encoding="utf-8")
    got = load_vehicle(out)  # what serve will read: the edit must have landed
    if [
        round(v * 1e3, 4) for v in got.s0_m
    ] != s0_mm or got.tire_path().resolve() != tire_copy.resolve():
        raise ConfigError(
            f"{src}: could not set s0_mm / tire_file in a copy of it; write each of them on one "
            f"line (key = value) and rerun"
        )
    return out, s0_mm


# --- step 4: the service configuration
# ---------------------------------------------------------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ConfigError(f"cannot write the non-finite number {v} into a configuration")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise ConfigError(f"cannot write {v!r} into a configuration")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def dump_toml(data: dict, header: str = "") -> str:
    """A configuration table as TOML: top-level values, then one ``[table]`` per table (nested:
    inline)."""
    lines = [header.rstrip("\n")] if header else []
    lines += [
        f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)
    ]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{_toml_key(k)}]"] + [
                f"{_toml_key(a)} = {_toml_value(b)}" for a, b in v.items()
            ]
    return "\n".join(lines) + "\n"


def service_config(base: Path, out_dir: Path, params: VehicleParams) -> dict:
    """The base configuration with this car's files; the base's relative paths made absolute."""
    data = tomllib.loads(base.read_text(encoding="utf-8"))

    def absolute(ref: str, shipped_dir: Path | None = None, ext: str = "") -> str:
        if (
            shipped_dir is not None
            and not Path(ref).suffix
            and (shipped_dir / f"{ref}{ext}").is_file()
        ):
            return ref  # a shipped name stays a name
        p = Path(ref).expanduser()
        return str(p if p.is_absolute() else (base.parent / p).resolve())

    data["vehicle"] = VEHICLE_OUT
    # the mass reported without suspension sensors: this car's
    data["nominal_mass_kg"] = params.m_empty_kg
    can = data.get("can", {})
    if "dbc" in can:
        can["dbc"] = absolute(can["dbc"], DBC_DIR, ".dbc")
    if "dbc" in data.get("output", {}):
        data["output"]["dbc"] = absolute(data["output"]["dbc"], DBC_DIR, ".dbc")
    if "dir" in data.get("record", {}):
        data["record"]["dir"] = absolute(data["record"]["dir"])
    est = data.setdefault("estimator", {})
    est["friction_model"] = MODEL_OUT
    est["tire_map"] = TIRE_MAP_OUT
    # key order as the loader documents it: [estimator] after the base's tables is fine for TOML
    return data


def write_config(base: Path, out_dir: Path, params: VehicleParams) -> Path:
    shipped = base.resolve().parent == CONFIG_DIR.resolve()
    # the same text from any clone
    origin = f"the shipped {base.name}" if shipped else str(base.resolve())
    header = (
        f"# brakesense service configuration for '{params.name}', written by `brakesense "
        f"calibrate` from\n# {origin} (DBC and signal mapping) and this directory's vehicle file, "
        "friction model and\n# tire map. Paths are relative to this file. Format: "
        "brakesense/service/config.py."
    )
    out = out_dir / CONFIG_OUT
    out.write_text(dump_toml(service_config(base, out_dir, params), header), encoding="utf-8")
    build_estimator(load_config(out))  # serve reads it as it is: check that now, not in the car
    return out


# --- the workflow
# ------------------------------------------------------------------------------------
def tiny_design() -> list[dict]:
    """Four short brakings (two speeds, mild and high friction, one mid-braking step): seconds to
    simulate.

    A test hook and a quick look at the workflow; its networks have seen far too little to be used.
    """
    runs = []
    for i, (mu, v) in enumerate([(0.3, 40.0), (0.8, 40.0), (0.5, 60.0), (0.9, 60.0)]):
        road: dict = {"mu": mu}
        if i == 3:
            road["change"] = [{"t_s": 1.2, "mu": 0.3}]
        runs.append(
            {
                "name": f"tiny_{i}",
                "duration_s": 6.0,
                "stop_after_halt_s": 0.2,
                "mass_kg": 1750.0,
                "initial_speed_kph": v,
                "abs": True,
                "driver": [
                    {"t_s": 0.0, "action": "speed", "target_kph": v},
                    {"t_s": 0.3, "action": "brake", "pressure_bar": 150.0, "ramp_s": 0.15},
                ],
                "road": road,
                "sensors": {"noise": True, "seed": 100 + i},
            }
        )
    return runs


def design(name: str) -> tuple[list, bool, str]:
    """(scenarios, extra runs?, hash of the design's content) for ``--design``."""
    if name == "tiny":
        sc = tiny_design()
        return sc, False, inputs_hash(design=sc)
    path = resolve_scenario_path(DEFAULT_TRAINING_SCENARIO)
    return (
        [DEFAULT_TRAINING_SCENARIO],
        True,
        inputs_hash(training_set=path.read_text(), extra=extra_training_scenarios()),
    )


def _vehicle_path(ref: str) -> Path:
    p = Path(ref)
    if not p.suffix and not p.exists():
        p = VEHICLE_DIR / f"{ref}.toml"  # a shipped name
    if not p.is_file():
        raise ConfigError(
            f"vehicle file {ref} not found; give the path of your car's vehicle TOML "
            f"(format: brakesense/data/vehicles/c_class.toml)"
        )
    check_kind(p, "vehicle", "calibrate VEHICLE")
    return p


# What a calibration's outputs are computed by: the simulator that makes the training runs, the
# sources that turn them into the estimator's inputs, the estimator that extracts their features,
# the training, this module (the vehicle file and the configuration it writes), the tire, the car's
# body and the units.
_NUMERICS = (
    "estimation",
    "sim",
    "training",
    "evaluation/sources.py",
    "calibrate.py",
    "tire.py",
    "sprung_body.py",
    "vehicle.py",
    "units.py",
)


def _code_version(root: Path | None = None) -> str:
    """The package version and a hash of the numerics' code under ``root`` (the package): a step's
    outputs depend on it, and a development tree (or a fix within one release) changes it without
    a new version. The code as Python parses it, docstrings out: an edited comment or docstring
    retrains nothing."""
    try:
        ver = version("brakesense")
    except Exception:  # not installed (source tree): no version to compare
        ver = "source"
    root = Path(__file__).parent if root is None else root
    h = hashlib.sha256()
    for name in _NUMERICS:
        p = root / name
        # a wheel may ship compiled modules without their sources: what is there is hashed
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p] if p.is_file() else []:
            h.update(f.relative_to(root).as_posix().encode() + b"\0")
            h.update(_code_of(f.read_text()).encode() + b"\0")
    return f"{ver}+{h.hexdigest()[:16]}"


def _code_of(source: str) -> str:
    """``source``'s syntax tree without docstrings (comments are not in it)."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(body, list)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            body[0] = ast.Pass()
    return ast.dump(tree)


@dataclass(frozen=True)
class CalibrationRequest:
    """What ``brakesense calibrate`` was asked for (its options)."""

    vehicle: str  # the car's vehicle TOML (or a shipped name)
    out_dir: Path
    tire: Path | None = None  # default: the vehicle file's tire_file
    base_config: str | None = None  # DBC and signal mapping (default: the shipped c_class_can)
    design: str = "full"
    epochs: int = DEFAULT_EPOCHS
    seed: int = DEFAULT_SEED
    force: bool = False
    progress: bool = True

    def command(self) -> str:
        """The command line that repeats this calibration (recorded in the model's report)."""
        return shlex.join(
            ["brakesense", "calibrate", str(self.vehicle), "--out", str(self.out_dir)]
            + (["--tire", str(self.tire)] if self.tire else [])
            + ([] if self.design == "full" else ["--design", self.design])
            + ["--epochs", str(self.epochs), "--seed", str(self.seed)]
        )


@dataclass(frozen=True)
class _Inputs:
    src: Path  # the car's vehicle file
    params: VehicleParams
    tire: Path
    tire_model: Pac2002Tire
    base: Path  # the base service configuration


def _inputs(req: CalibrationRequest) -> _Inputs:
    """The request's files, checked: one-line errors naming the option to fix."""
    src = _vehicle_path(req.vehicle)
    params = load_vehicle(src)
    tire = req.tire if req.tire is not None else params.tire_path()
    check_kind(tire, "tire", "--tire")
    if not tire.is_file():
        where = (
            "--tire"
            if req.tire is not None
            else f"tire_file of {src} (relative: beside the vehicle file)"
        )
        raise ConfigError(
            f"tire file {tire} not found ({where}); give the car's PAC2002 .tir with --tire"
        )
    try:
        tire_model = Pac2002Tire.from_file(tire)
    except TireFileError as exc:
        raise ConfigError(str(exc)) from exc
    base = resolve_config_path(req.base_config or "c_class_can")
    if req.base_config is not None:
        check_kind(base, "config", "--base-config")
    if src.resolve() == (req.out_dir / VEHICLE_OUT).resolve():
        raise ConfigError(
            f"{src} is the vehicle file calibrate writes into --out {req.out_dir}: give the car's "
            f"own vehicle file, or another --out"
        )
    return _Inputs(src, params, tire, tire_model, base)


def calibrate(req: CalibrationRequest) -> dict:
    """The four steps into ``req.out_dir``, each skipped when its inputs are unchanged and its
    outputs intact; returns the summary of the fit (also in ``calibration.json``)."""
    if req.epochs < 1:
        raise ConfigError(f"epochs must be >= 1, got {req.epochs}")
    inp = _inputs(req)
    out_dir = req.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    state = State.load(out_dir / STATE_FILE)
    if req.force:
        state.steps.clear()
    version = _code_version()
    t_start = time.perf_counter()
    log.info(
        "calibrating '%s' from %s (tire %s) into %s", inp.params.name, inp.src, inp.tire, out_dir
    )
    s0_mm = _step_vehicle(inp, state, out_dir, version)
    car = load_vehicle(out_dir / VEHICLE_OUT)
    tmap = _step_tire_map(inp, car, state, out_dir, version)
    fit = _step_friction_model(req, inp, car, state, version)
    _step_config(inp, car, state, out_dir, version)
    state.summary = summary(car, s0_mm, tmap, inp.tire, fit, out_dir, time.perf_counter() - t_start)
    state.save()
    return state.summary


def _step_vehicle(inp: _Inputs, state: State, out_dir: Path, version: str) -> list[float]:
    h = inputs_hash(
        vehicle=file_sha256(inp.src),
        tire=file_sha256(inp.tire),
        tire_name=inp.tire.name,
        code=version,
    )
    if state.done("vehicle", h, out_dir):
        log.info("[1/4] vehicle: up to date (inputs unchanged), skipped")
        return state.steps["vehicle"]["info"]["s0_mm"]
    log.info("[1/4] vehicle: static deflections of the empty car")
    _, s0_mm = write_vehicle(inp.src, inp.params, inp.tire, out_dir)
    state.finish("vehicle", h, out_dir, [VEHICLE_OUT, inp.tire.name], {"s0_mm": s0_mm})
    return s0_mm


def _step_tire_map(
    inp: _Inputs, car: VehicleParams, state: State, out_dir: Path, version: str
) -> TireMap:
    fz = fz_curves_for(car)
    h = inputs_hash(tire=file_sha256(inp.tire), fz=fz, code=version)
    if state.done("tire_map", h, out_dir):
        log.info("[2/4] tire map: up to date (inputs unchanged), skipped")
    else:
        log.info(
            "[2/4] tire map: FX0(Fz, slip) of %s at %d loads %.0f..%.0f N",
            inp.tire.name,
            len(fz),
            fz[0],
            fz[-1],
        )
        source = f"PAC2002 fx0 at mu0=1 from {inp.tire.name}"
        build_tire_map(inp.tire_model, fz, source=source).save(out_dir / TIRE_MAP_OUT)
        state.finish("tire_map", h, out_dir, [TIRE_MAP_OUT])
    return TireMap.load(out_dir / TIRE_MAP_OUT)


def _step_friction_model(
    req: CalibrationRequest, inp: _Inputs, car: VehicleParams, state: State, version: str
) -> dict:
    out_dir = req.out_dir
    scenarios, extra, design_hash = design(req.design)
    h = inputs_hash(
        vehicle=file_sha256(out_dir / VEHICLE_OUT),
        tire=file_sha256(out_dir / inp.tire.name),
        tire_map=file_sha256(out_dir / TIRE_MAP_OUT),
        design=req.design,
        design_sha256=design_hash,
        epochs=req.epochs,
        seed=req.seed,
        code=version,
    )
    if state.done("friction_model", h, out_dir):
        log.info("[3/4] friction networks: up to date (inputs unchanged), skipped")
        return state.steps["friction_model"]["info"]
    check_torch()
    n = "training_set + extra runs" if extra else f"{len(scenarios)} short runs (tiny design)"
    log.info(
        "[3/4] friction networks: simulating %s on '%s', then %d epochs (the full design takes "
        "minutes)",
        n,
        car.name,
        req.epochs,
    )
    job = TrainJob(
        scenarios=scenarios,
        csvs=[],
        extra=extra,
        out=out_dir / MODEL_OUT,
        command=req.command(),
        epochs=req.epochs,
        seed=req.seed,
        vehicle=out_dir / VEHICLE_OUT,
        tire_map=out_dir / TIRE_MAP_OUT,
        report=out_dir / "training",
        progress=req.progress,
    )
    fit = run_training(job)
    state.finish("friction_model", h, out_dir, [MODEL_OUT], fit)
    return fit


def _step_config(
    inp: _Inputs, car: VehicleParams, state: State, out_dir: Path, version: str
) -> None:
    h = inputs_hash(
        base=file_sha256(inp.base),
        base_path=str(inp.base.resolve()),
        vehicle=file_sha256(out_dir / VEHICLE_OUT),
        code=version,
    )
    if state.done("config", h, out_dir):
        log.info("[4/4] configuration: up to date (inputs unchanged), skipped")
        return
    log.info("[4/4] configuration: %s from %s", out_dir / CONFIG_OUT, inp.base)
    write_config(inp.base, out_dir, car)
    state.finish("config", h, out_dir, [CONFIG_OUT])


def summary(
    car: VehicleParams,
    s0_mm: list[float],
    tmap,
    tire: Path,
    fit: dict,
    out_dir: Path,
    seconds: float,
) -> dict:
    return {
        "vehicle": car.name,
        "m_empty_kg": car.m_empty_kg,
        "s0_mm": s0_mm,
        "tire": tire.name,
        "tire_map": {
            "curves": len(tmap.fz),
            "fz_N": [float(tmap.fz.min()), float(tmap.fz.max())],
            "peak_slip": round(float(tmap.peak_slip()), 4),
        },
        "fit": fit,
        "config": str(out_dir / CONFIG_OUT),
        "seconds": round(seconds, 1),
    }


def format_summary(s: dict) -> str:
    fit = s["fit"]
    rmse = ", ".join(f"{w} {v:.3f}" for w, v in fit["val_rmse"].items())
    cfg = s["config"]
    return "\n".join(
        [
            f"calibrated '{s['vehicle']}' (empty {s['m_empty_kg']:g} kg) in {s['seconds']:.1f} s:",
            f"  s0_mm = [{', '.join(f'{v:.4f}' for v in s['s0_mm'])}]",
            f"  tire map of {s['tire']}: {s['tire_map']['curves']} load curves "
            f"{s['tire_map']['fz_N'][0]:.0f}.."
            f"{s['tire_map']['fz_N'][1]:.0f} N, peak slip {s['tire_map']['peak_slip']:.3f}",
            f"  friction networks: {fit['windows']} windows from {fit['runs']} runs, best epoch "
            f"{fit['best_epoch']}, validation RMSE of mu per wheel: {rmse}",
            f"  configuration: {cfg}",
            f"  run: brakesense serve --config {cfg}  (or replay / demo --config {cfg})",
        ]
    )
