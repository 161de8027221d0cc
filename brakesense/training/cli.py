"""``brakesense train``: simulate (or read) brakings, train the four per-wheel friction ANNs, export ONNX.

    brakesense train [--scenario FILE ...] [--csv FILE ...] [--no-extra] [--out PATH.onnx] [--report DIR]
                     [--epochs N] [--seed S]

Defaults rebuild the shipped model: the paper's training design (``training_set.toml``) plus the extra runs
of :func:`brakesense.training.dataset.extra_training_scenarios`, written to the path the estimator loads
(``brakesense/data/models/friction_ann_c_class.onnx``). The command line is stored in the model's metadata
(``brakesense.trained_by``) and in the report. ``--csv`` alone trains on the recorded runs only; add
``--scenario training_set`` to mix them with the simulated set (the extra runs are then included unless
``--no-extra``). Same data and seed give bit-identical weights.

Shipped model rebuilt with: ``brakesense train --report reports/training`` (about 70 s on 2 CPU cores).
"""

from __future__ import annotations

import argparse
import logging
import shlex
import time
from pathlib import Path

from brakesense.vehicle import ConfigError

log = logging.getLogger("brakesense.train")

DEFAULT_EPOCHS = 60
DEFAULT_SEED = 0
TORCH_HINT = "training needs PyTorch and onnx: pip install -e '.[train]'"


def _default_out() -> Path:
    from brakesense.estimation.friction import DEFAULT_MODEL_PATH

    return DEFAULT_MODEL_PATH


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", action="append", metavar="FILE",
                   help="scenario TOML (or shipped scenario name) to simulate for training; repeatable "
                        "(default: training_set, the paper's Sec. 8.1 design)")
    p.add_argument("--csv", action="append", type=Path, metavar="FILE",
                   help="recorded runs with ground truth (brakesense simulate --out x.csv, or your own export "
                        "with the columns documented in brakesense.training.dataset); repeatable")
    p.add_argument("--no-extra", action="store_true",
                   help="leave out the extra simulated runs (more mu levels/speeds/masses, mu steps, split mu)")
    p.add_argument("--out", type=Path, default=None,
                   help="ONNX model to write (default: the estimator's default model path)")
    p.add_argument("--report", type=Path, default=None, metavar="DIR",
                   help="write the training report here (loss curve, fit plots, summary.json, report.md)")
    p.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS, help=f"training epochs (default {DEFAULT_EPOCHS})")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"random seed (default {DEFAULT_SEED})")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def command_line(args: argparse.Namespace) -> str:
    """The command as typed, rebuilt from the parsed arguments (options at their defaults left out)."""
    parts = ["brakesense", "train"]
    for sc in args.scenario or []:
        parts += ["--scenario", str(sc)]
    for c in args.csv or []:
        parts += ["--csv", str(c)]
    if args.no_extra:
        parts.append("--no-extra")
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


def run(args: argparse.Namespace) -> int:
    try:
        import onnx  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise ConfigError(f"{TORCH_HINT} ({exc})") from exc
    if args.epochs < 1:
        raise ConfigError(f"--epochs must be >= 1, got {args.epochs}")
    from brakesense.estimation import EstimatorConfig
    from brakesense.estimation.friction import META_TRIGGER, META_V_EMIT
    from brakesense.training.dataset import DEFAULT_TRAINING_SCENARIO, build_window_set
    from brakesense.training.train import TrainConfig, build_summary, export_and_verify, train, write_report

    out = args.out if args.out is not None else _default_out()
    if out.suffix != ".onnx":
        raise ConfigError(f"--out {out}: the model file name must end in .onnx")
    for c in args.csv or []:
        if not c.is_file():
            raise ConfigError(f"--csv {c}: no such file")
    scenarios = args.scenario if args.scenario else ([] if args.csv else [DEFAULT_TRAINING_SCENARIO])
    extra = not args.no_extra and not (args.csv and not args.scenario)
    cmd = command_line(args)
    t0 = time.perf_counter()
    ws = build_window_set(scenarios, args.csv or [], extra=extra, progress=not args.quiet)
    log.info("training set: %d windows from %d runs (%.1f s)", ws.n, len(ws.names), time.perf_counter() - t0)
    res = train(ws, TrainConfig(epochs=args.epochs, seed=args.seed), log=log.info)
    log.info("trained in %.1f s, best epoch %d", res.seconds, res.best_epoch)
    cfg = EstimatorConfig().friction
    meta = {"brakesense.trained_by": cmd, "brakesense.vehicle": "c_class",
            "brakesense.training_data": ",".join([str(s) for s in scenarios] + [str(c) for c in args.csv or []]
                                                 + (["extra_training_scenarios"] if extra else [])),
            "brakesense.loss": "binary cross-entropy, soft targets (paper eq. 25 / Appendix A)",
            "brakesense.seed": str(args.seed), "brakesense.epochs": str(args.epochs),
            META_TRIGGER: repr(cfg.trigger_ratio), META_V_EMIT: repr(cfg.v_emit_mps)}
    check = export_and_verify(res, ws, out, cfg.window_s, cfg.v0_mode, meta, decel_source=cfg.decel_source)
    log.info("wrote %s (onnxruntime vs torch: max |diff| %.2g over %d windows)", out,
             check["max_abs_diff_onnx_vs_torch"], check["windows"])
    val = res.metrics.get("val", res.metrics["train"])
    log.info("validation RMSE per wheel: %s", ", ".join(f"{w} {m['rmse']:.3f}" for w, m in val.items()))
    if args.report is not None:
        summary = build_summary(res, ws, cmd, _display_path(out), check,
                                {"scenarios": [str(s) for s in scenarios], "csv": [str(c) for c in args.csv or []],
                                 "extra_runs": extra, "total_seconds": time.perf_counter() - t0})
        files = write_report(args.report, res, ws, summary)
        log.info("report: %s", ", ".join(str(f) for f in files))
    return 0
