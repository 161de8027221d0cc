"""A training job: simulate (or read) brakings, train the four friction networks, export and
verify ONNX, write the report (what ``brakesense train`` and ``brakesense calibrate`` run)."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from brakesense.errors import ConfigError
from brakesense.estimation import EstimatorConfig
from brakesense.estimation.friction import (
    DEFAULT_MODEL_PATH,
    META_TIRE_SHA,
    META_TRIGGER,
    META_V_EMIT,
    META_VEHICLE,
    META_VEHICLE_SHA,
)
from brakesense.estimation.tire_map import DEFAULT_MAP_PATH, TireMap, build_tire_map, fz_curves_for
from brakesense.sim.scenario import load_scenario
from brakesense.tire import DEFAULT_TIR, Pac2002Tire
from brakesense.training.dataset import build_window_set
from brakesense.vehicle import (
    DEFAULT_VEHICLE,
    VEHICLE_DIR,
    VehicleParams,
    file_sha256,
    load_vehicle,
)

if TYPE_CHECKING:
    # for the signatures only: train.py imports torch, which this module keeps out until it trains
    from brakesense.training.dataset import WindowSet
    from brakesense.training.train import TrainResult

log = logging.getLogger("brakesense.train")

DEFAULT_EPOCHS = 60


DEFAULT_SEED = 0


TORCH_HINT = "training needs PyTorch and onnx: pip install -e '.[train]'"


def shipped_model() -> Path:
    return DEFAULT_MODEL_PATH


def default_out(vehicle_name: str) -> Path:
    """Without ``--out`` the model goes to the current directory: never into the installed
    package."""
    return Path.cwd() / f"friction_ann_{vehicle_name}.onnx"


def display_path(p: Path) -> str:
    try:
        return str(Path(p).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


@dataclass
class TrainJob:
    """What one training does (``brakesense train`` and ``brakesense calibrate`` both run one)."""

    scenarios: list  # shipped names, paths or parsed scenario tables
    csvs: list[Path]
    extra: bool
    out: Path
    command: str
    epochs: int = DEFAULT_EPOCHS
    seed: int = DEFAULT_SEED
    # simulate on this car (path or shipped name); None: the scenarios' own
    vehicle: str | Path | None = None
    # the car's FX0 map for the features; None: the shipped one or the car's tire
    tire_map: Path | None = None
    report: Path | None = None
    progress: bool = True


def vehicle_metadata(vehicle: VehicleParams) -> dict[str, str]:
    """The model metadata that says which car a network was trained for (name, hashes of its
    files)."""
    meta = {META_VEHICLE: vehicle.name}
    if vehicle.source and Path(vehicle.source).is_file():
        meta[META_VEHICLE_SHA] = file_sha256(vehicle.source)
    if vehicle.tire_path().is_file():
        meta[META_TIRE_SHA] = file_sha256(vehicle.tire_path())
    return meta


def scenarios_vehicle(scenarios: list) -> str | None:
    """The one vehicle file all the given scenario files name (None: several, or only the shipped
    car).

    So that ``train --scenario my_car.toml`` simulates its extra runs on my_car too and stamps the
    model with it, instead of the shipped C-class.
    """
    sources = {
        spec.vehicle.source
        for sc in scenarios
        if not isinstance(sc, dict)
        for spec in load_scenario(sc)
    }
    if len(sources) != 1:
        return None
    (src,) = sources
    return (
        src
        if src and Path(src).resolve() != (VEHICLE_DIR / f"{DEFAULT_VEHICLE}.toml").resolve()
        else None
    )


def features_tire_map(vehicle: VehicleParams, path: Path | None):
    """The FX0 map the training features are extracted with: the given file, else the car's own
    tire's."""
    if path is not None:
        return TireMap.load(path)
    tir = vehicle.tire_path()
    if tir.resolve() == Path(DEFAULT_TIR).resolve():
        # the shipped map is the sedan tire's (bit-identical features)
        return TireMap.load(DEFAULT_MAP_PATH)
    log.info(
        "features with a tire map of %s (built in memory; `brakesense tire-map` writes one)", tir
    )
    return build_tire_map(
        Pac2002Tire.from_file(tir), fz_curves_for(vehicle), source=f"PAC2002 fx0 from {tir.name}"
    )


def training_data_names(job: TrainJob) -> list[str]:
    """The scenarios' names as the model metadata and the report list them (a parsed table by its
    ``name``)."""
    return [sc.get("name", "<table>") if isinstance(sc, dict) else str(sc) for sc in job.scenarios]


def model_metadata(
    job: TrainJob,
    vehicle: VehicleParams,
    data_names: list[str],
    trigger_ratio: float,
    v_emit_mps: float,
) -> dict[str, str]:
    """The metadata stamped into the ONNX model: who trained it, on what, and the friction
    window settings (of the estimator) it was trained for."""
    return {
        "brakesense.trained_by": job.command,
        **vehicle_metadata(vehicle),
        "brakesense.training_data": ",".join(
            data_names
            + [str(c) for c in job.csvs]
            + (["extra_training_scenarios"] if job.extra else [])
        ),
        "brakesense.loss": "binary cross-entropy, soft targets (paper eq. 25 / Appendix A)",
        "brakesense.seed": str(job.seed),
        "brakesense.epochs": str(job.epochs),
        META_TRIGGER: repr(trigger_ratio),
        META_V_EMIT: repr(v_emit_mps),
    }


def write_job_report(
    job: TrainJob,
    report: Path,
    res: TrainResult,
    ws: WindowSet,
    check: dict,
    vehicle: VehicleParams,
    data_names: list[str],
    t0: float,
) -> None:
    """Write the training report into ``report`` and log its files (``t0``: when the job started,
    on ``time.perf_counter``'s clock)."""
    from brakesense.training.train import build_summary, write_report

    summary = build_summary(
        res,
        ws,
        job.command,
        display_path(job.out),
        check,
        {
            "scenarios": data_names,
            "csv": [str(c) for c in job.csvs],
            "extra_runs": job.extra,
            "vehicle": vehicle.name,
            "total_seconds": time.perf_counter() - t0,
        },
    )
    files = write_report(report, res, ws, summary)
    log.info("report: %s", ", ".join(str(f) for f in files))


def run_training(job: TrainJob) -> dict:
    """Simulate/read, train, export and verify; returns the numbers of the fit (for the summary)."""
    from brakesense.training.train import TrainConfig, export_and_verify, train

    vehicle = load_vehicle(job.vehicle if job.vehicle is not None else DEFAULT_VEHICLE)
    tmap = features_tire_map(vehicle, job.tire_map)
    t0 = time.perf_counter()
    ws = build_window_set(
        job.scenarios,
        job.csvs,
        extra=job.extra,
        progress=job.progress,
        vehicle=job.vehicle,
        tire_map=tmap,
    )
    log.info(
        "training set: %d windows from %d runs of %s (%.1f s)",
        ws.n,
        len(ws.names),
        vehicle.name,
        time.perf_counter() - t0,
    )
    res = train(ws, TrainConfig(epochs=job.epochs, seed=job.seed), log=log.info)
    log.info("trained in %.1f s, best epoch %d", res.seconds, res.best_epoch)
    cfg = EstimatorConfig().friction
    data_names = training_data_names(job)
    meta = model_metadata(job, vehicle, data_names, cfg.trigger_ratio, cfg.v_emit_mps)
    job.out.parent.mkdir(parents=True, exist_ok=True)
    check = export_and_verify(
        res, ws, job.out, cfg.window_s, cfg.v0_mode, meta, decel_source=cfg.decel_source
    )
    log.info(
        "wrote %s (onnxruntime vs torch: max |diff| %.2g over %d windows)",
        job.out,
        check["max_abs_diff_onnx_vs_torch"],
        check["windows"],
    )
    val = res.metrics.get("val", res.metrics["train"])
    log.info(
        "validation RMSE per wheel: %s", ", ".join(f"{w} {m['rmse']:.3f}" for w, m in val.items())
    )
    if job.report is not None:
        write_job_report(job, job.report, res, ws, check, vehicle, data_names, t0)
    return {
        "vehicle": vehicle.name,
        "windows": int(ws.n),
        "runs": len(ws.names),
        "best_epoch": int(res.best_epoch),
        "train_seconds": round(res.seconds, 1),
        "total_seconds": round(time.perf_counter() - t0, 1),
        "val_rmse": {w: round(float(m["rmse"]), 4) for w, m in val.items()},
        "max_abs_diff_onnx_vs_torch": float(check["max_abs_diff_onnx_vs_torch"]),
    }


def check_torch() -> None:
    try:
        import onnx  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise ConfigError(f"{TORCH_HINT} ({exc})") from exc
