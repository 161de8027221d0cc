"""``brakesense train``: simulate (or read) brakings, train the four per-wheel friction ANNs, export
ONNX.

    brakesense train [--scenario FILE ...] [--csv FILE ...] [--no-extra] [--vehicle FILE]
    [--tire-map FILE]
                     [--out PATH.onnx] [--report DIR] [--epochs N] [--seed S]

Defaults train the shipped model's design: the paper's training design (``training_set.toml``) plus
the extra runs of :func:`brakesense.training.dataset.extra_training_scenarios`, written to
``./friction_ann_<vehicle>.onnx`` (never into the installed package unless ``--out`` names that
path). ``--vehicle FILE`` simulates every run, extras included, on that car (the design's masses
scaled to its empty mass) and stamps the model with it (``brakesense.vehicle``,
``brakesense.vehicle_sha256``, ``brakesense.tire_sha256``); without it, the vehicle the scenario
files name. The command line is stored in the model's metadata (``brakesense.trained_by``) and in
the report. ``--csv`` alone trains on the recorded runs only; add ``--scenario training_set`` to mix
them with the simulated set (the extra runs are then included unless ``--no-extra``). Same data and
seed give bit-identical weights.

Shipped model rebuilt with: ``brakesense train --out
brakesense/data/models/friction_ann_c_class.onnx --report reports/training`` (about 70 s on 2 CPU
cores).
"""

from __future__ import annotations

import argparse
import logging
import shlex
import time
from dataclasses import dataclass
from pathlib import Path

from brakesense.estimation.tire_map import fz_curves_for
from brakesense.vehicle import (
    DEFAULT_VEHICLE,
    VEHICLE_DIR,
    ConfigError,
    VehicleParams,
    file_sha256,
    load_vehicle,
)

log = logging.getLogger("brakesense.train")

DEFAULT_EPOCHS = 60
DEFAULT_SEED = 0
TORCH_HINT = "training needs PyTorch and onnx: pip install -e '.[train]'"


def _shipped_model() -> Path:
    from brakesense.estimation.friction import DEFAULT_MODEL_PATH

    return DEFAULT_MODEL_PATH


def default_out(vehicle_name: str) -> Path:
    """Without ``--out`` the model goes to the current directory: never into the installed
    package."""
    return Path.cwd() / f"friction_ann_{vehicle_name}.onnx"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        action="append",
        metavar="FILE",
        help="scenario TOML (or shipped scenario name) to simulate for training; repeatable "
        "(default: training_set, the paper's Sec. 8.1 design)",
    )
    p.add_argument(
        "--csv",
        action="append",
        type=Path,
        metavar="FILE",
        help="recorded runs with ground truth (brakesense simulate --out x.csv, or your own export "
        "with the columns documented in brakesense.training.dataset); repeatable",
    )
    p.add_argument(
        "--no-extra",
        action="store_true",
        help="leave out the extra simulated runs (more mu levels/speeds/masses, mu steps, split "
        "mu)",
    )
    p.add_argument(
        "--vehicle",
        metavar="FILE",
        help="vehicle TOML (or shipped name) to simulate every run on, extras included, and to "
        "stamp into the model (default: the vehicle the scenario files name, else c_class)",
    )
    p.add_argument(
        "--tire-map",
        type=Path,
        default=None,
        metavar="FILE",
        help="the car's tire map for the features (default: the shipped map for the shipped tire, "
        "else one built from the vehicle's tire)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="ONNX model to write (default: ./friction_ann_<vehicle>.onnx; the shipped model is "
        "replaced only when its path is given here)",
    )
    p.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="DIR",
        help="write the training report here (loss curve, fit plots, summary.json, report.md)",
    )
    p.add_argument(
        "--epochs",
        type=int,
        default=DEFAULT_EPOCHS,
        help=f"training epochs (default {DEFAULT_EPOCHS})",
    )
    p.add_argument(
        "--seed", type=int, default=DEFAULT_SEED, help=f"random seed (default {DEFAULT_SEED})"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def command_line(args: argparse.Namespace) -> str:
    """The command as typed, rebuilt from the parsed arguments (options at their defaults left
    out)."""
    parts = ["brakesense", "train"]
    for sc in args.scenario or []:
        parts += ["--scenario", str(sc)]
    for c in args.csv or []:
        parts += ["--csv", str(c)]
    if args.no_extra:
        parts.append("--no-extra")
    if getattr(args, "vehicle", None) is not None:
        parts += ["--vehicle", str(args.vehicle)]
    if getattr(args, "tire_map", None) is not None:
        parts += ["--tire-map", str(args.tire_map)]
    if args.out is not None:
        parts += ["--out", str(args.out)]
    if args.report is not None:
        parts += ["--report", str(args.report)]
    if args.epochs != DEFAULT_EPOCHS:
        parts += ["--epochs", str(args.epochs)]
    if args.seed != DEFAULT_SEED:
        parts += ["--seed", str(args.seed)]
    return shlex.join(parts)


def _display_path(p: Path) -> str:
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
    vehicle: str | Path | None = (
        None  # simulate on this car (path or shipped name); None: the scenarios' own
    )
    tire_map: Path | None = (
        None  # the car's FX0 map for the features; None: the shipped one or the car's tire
    )
    report: Path | None = None
    progress: bool = True


def vehicle_metadata(vehicle: VehicleParams) -> dict[str, str]:
    """The model metadata that says which car a network was trained for (name, hashes of its
    files)."""
    from brakesense.estimation.friction import META_TIRE_SHA, META_VEHICLE, META_VEHICLE_SHA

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
    from brakesense.sim.scenario import load_scenario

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
    from brakesense.estimation.tire_map import DEFAULT_MAP_PATH, TireMap, build_tire_map
    from brakesense.tire import DEFAULT_TIR, Pac2002Tire

    if path is not None:
        return TireMap.load(path)
    tir = vehicle.tire_path()
    if tir.resolve() == Path(DEFAULT_TIR).resolve():
        return TireMap.load(
            DEFAULT_MAP_PATH
        )  # the shipped map is the sedan tire's (bit-identical features)
    log.info(
        "features with a tire map of %s (built in memory; `brakesense tire-map` writes one)", tir
    )
    return build_tire_map(
        Pac2002Tire.from_file(tir), fz_curves_for(vehicle), source=f"PAC2002 fx0 from {tir.name}"
    )


def run_training(job: TrainJob) -> dict:
    """Simulate/read, train, export and verify; returns the numbers of the fit (for the summary)."""
    from brakesense.estimation import EstimatorConfig
    from brakesense.estimation.friction import META_TRIGGER, META_V_EMIT
    from brakesense.training.dataset import build_window_set
    from brakesense.training.train import (
        TrainConfig,
        build_summary,
        export_and_verify,
        train,
        write_report,
    )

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
    data_names = [
        sc.get("name", "<table>") if isinstance(sc, dict) else str(sc) for sc in job.scenarios
    ]
    meta = {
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
        META_TRIGGER: repr(cfg.trigger_ratio),
        META_V_EMIT: repr(cfg.v_emit_mps),
    }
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
        summary = build_summary(
            res,
            ws,
            job.command,
            _display_path(job.out),
            check,
            {
                "scenarios": data_names,
                "csv": [str(c) for c in job.csvs],
                "extra_runs": job.extra,
                "vehicle": vehicle.name,
                "total_seconds": time.perf_counter() - t0,
            },
        )
        files = write_report(job.report, res, ws, summary)
        log.info("report: %s", ", ".join(str(f) for f in files))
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


def run(args: argparse.Namespace) -> int:
    check_torch()
    if args.epochs < 1:
        raise ConfigError(f"--epochs must be >= 1, got {args.epochs}")
    from brakesense.filekind import check_kind
    from brakesense.training.dataset import DEFAULT_TRAINING_SCENARIO

    for c in args.csv or []:
        if not c.is_file():
            raise ConfigError(f"--csv {c}: no such file")
    if args.vehicle is not None:
        check_kind(args.vehicle, "vehicle", "--vehicle")
    for sc in args.scenario or []:
        if Path(sc).is_file():
            check_kind(sc, "scenario", "--scenario")
    scenarios = (
        args.scenario if args.scenario else ([] if args.csv else [DEFAULT_TRAINING_SCENARIO])
    )
    extra = not args.no_extra and not (args.csv and not args.scenario)
    vehicle = args.vehicle if args.vehicle is not None else scenarios_vehicle(scenarios)
    name = load_vehicle(vehicle if vehicle is not None else DEFAULT_VEHICLE).name
    out = args.out if args.out is not None else default_out(name)
    if out.suffix != ".onnx":
        raise ConfigError(f"--out {out}: the model file name must end in .onnx")
    if args.out is None:
        log.info(
            "no --out: writing %s (the shipped model is replaced only with --out %s)",
            out,
            _display_path(_shipped_model()),
        )
    run_training(
        TrainJob(
            scenarios=scenarios,
            csvs=list(args.csv or []),
            extra=extra,
            out=out,
            command=command_line(args),
            epochs=args.epochs,
            seed=args.seed,
            vehicle=vehicle,
            tire_map=args.tire_map,
            report=args.report,
            progress=not args.quiet,
        )
    )
    return 0
