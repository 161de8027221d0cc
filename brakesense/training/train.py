"""Training of the four friction networks, ONNX verification and the training report.

Loss: binary cross-entropy with soft targets, per wheel, averaged over windows and wheels::

    J = -(1/M) sum_s [ mu_s ln(mu_hat_s) + (1 - mu_s) ln(1 - mu_hat_s) ]

The paper's eq. 25 as printed puts the error ``e = mu_hat - mu`` inside the logarithms,
``-e ln(e) - (1-e) ln(1-e)``, which is not a valid loss (undefined for e <= 0, i.e. for every
under-estimate, and maximal rather than minimal at e = 0.5 ...). Its Appendix A gradient,
``dJ/dW4 = sum (a4 - mu) a3``, is exactly the gradient of the cross-entropy above with target mu
through a sigmoid output, so that is what is implemented (``binary_cross_entropy_with_logits``,
numerically stable).

Reproducibility: ``torch.manual_seed(seed)``, ``torch.use_deterministic_algorithms(True)``, one
intra-op thread, all randomness (init, split, shuffling) from seeded generators; two runs with the
same data and seed give bit-identical weights and the same ONNX bytes.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from brakesense.estimation.friction import (
    DEFAULT_FEATURES,
    FrictionANN,
    FrictionFeatures,
    reference_forward,
)
from brakesense.training.dataset import WindowSet, describe
from brakesense.training.model import FrictionNets, export_onnx
from brakesense.units import WHEELS

ONNX_TOL = 1e-5


class TrainingError(RuntimeError):
    """Training or export produced something unusable (e.g. ONNX disagrees with torch)."""


@dataclass
class TrainConfig:
    epochs: int = 60
    batch_size: int = 512
    lr: float = 3e-3  # Adam, cosine-annealed to lr_final
    lr_final: float = 5e-5
    val_fraction: float = 0.15  # share of *runs* held out for validation
    seed: int = 0


@dataclass
class TrainResult:
    model: FrictionNets
    config: TrainConfig
    history: dict[str, list[float]]
    best_epoch: int
    train_mask: np.ndarray
    val_mask: np.ndarray
    seconds: float
    metrics: dict = field(default_factory=dict)


def set_deterministic(seed: int) -> torch.Generator:
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # can only be set once per process, before any parallel work
        pass
    return torch.Generator().manual_seed(seed)


def split_runs(ws: WindowSet, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Hold out whole runs (windows of one braking are strongly correlated)."""
    runs = np.unique(ws.run)
    rng = np.random.default_rng(seed)
    n_val = int(round(val_fraction * len(runs))) if len(runs) > 1 else 0
    n_val = min(n_val, len(runs) - 1)
    val_runs = rng.permutation(runs)[:n_val]
    val = np.isin(ws.run, val_runs)
    return ~val, val


def train(ws: WindowSet, cfg: TrainConfig | None = None, log=None) -> TrainResult:
    cfg = cfg or TrainConfig()
    gen = set_deterministic(cfg.seed)
    train_mask, val_mask = split_runs(ws, cfg.val_fraction, cfg.seed)
    x_all = torch.from_numpy(np.ascontiguousarray(ws.x, dtype=np.float32))
    y_all = torch.from_numpy(np.ascontiguousarray(ws.y, dtype=np.float32))
    xt, yt = x_all[torch.from_numpy(train_mask)], y_all[torch.from_numpy(train_mask)]
    xv, yv = x_all[torch.from_numpy(val_mask)], y_all[torch.from_numpy(val_mask)]
    mean = xt.double().mean(dim=0)
    std = xt.double().std(dim=0).clamp_min(1e-3)
    model = FrictionNets(mean.numpy(), std.numpy(), generator=gen)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    n = len(xt)
    bs = max(1, min(cfg.batch_size, n))
    steps_per_epoch = math.ceil(n / bs)
    total = max(1, cfg.epochs * steps_per_epoch)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt,
        lambda k: (
            (
                cfg.lr_final
                + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * min(k, total) / total))
            )
            / cfg.lr
        ),
    )
    history: dict[str, list[float]] = {"epoch": [], "train_loss": [], "val_loss": [], "lr": []}
    best = (math.inf, -1, None)
    t0 = time.perf_counter()
    for epoch in range(1, cfg.epochs + 1):
        model.train()
        perm = torch.randperm(n, generator=gen)
        for j in range(steps_per_epoch):
            idx = perm[j * bs : (j + 1) * bs]
            loss = F.binary_cross_entropy_with_logits(model.logits(xt[idx]), yt[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        with torch.no_grad():
            tl = float(F.binary_cross_entropy_with_logits(model.logits(xt), yt))
            vl = (
                float(F.binary_cross_entropy_with_logits(model.logits(xv), yv))
                if len(xv)
                else math.nan
            )
        history["epoch"].append(epoch)
        history["train_loss"].append(tl)
        history["val_loss"].append(vl)
        history["lr"].append(float(opt.param_groups[0]["lr"]))
        score = vl if len(xv) else tl
        if score < best[0]:
            best = (score, epoch, {k: v.detach().clone() for k, v in model.state_dict().items()})
        if log is not None and (epoch % max(1, cfg.epochs // 10) == 0 or epoch == 1):
            log(f"epoch {epoch:4d}/{cfg.epochs}: train BCE {tl:.5f}  val BCE {vl:.5f}")
    model.load_state_dict(best[2])
    model.eval()
    res = TrainResult(model, cfg, history, best[1], train_mask, val_mask, time.perf_counter() - t0)
    res.metrics = fit_metrics(model, ws, train_mask, val_mask)
    return res


def predict(model: FrictionNets, x: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))).numpy()


def fit_metrics(
    model: FrictionNets, ws: WindowSet, train_mask: np.ndarray, val_mask: np.ndarray
) -> dict:
    """Per wheel and split: RMSE, MAE, R^2 and BCE of the network output against the true mu."""
    pred = predict(model, ws.x).astype(float)
    out: dict = {}
    for split, mask in (("train", train_mask), ("val", val_mask)):
        if not mask.any():
            continue
        d = {}
        for i, w in enumerate(WHEELS):
            p, y = pred[mask, i], ws.y[mask, i]
            err = p - y
            ss = float(((y - y.mean()) ** 2).sum())
            pc = np.clip(p, 1e-7, 1 - 1e-7)
            d[w] = {
                "rmse": float(np.sqrt(np.mean(err**2))),
                "mae": float(np.mean(np.abs(err))),
                "r2": float(1.0 - (err**2).sum() / ss) if ss > 0 else math.nan,
                "bce": float(-np.mean(y * np.log(pc) + (1 - y) * np.log(1 - pc))),
                "max_abs_err": float(np.abs(err).max()),
            }
        out[split] = d
    return out


# --- ONNX
# ---------------------------------------------------------------------------------------------
def verify_onnx(
    path: str | Path, model: FrictionNets, x: np.ndarray, tol: float = ONNX_TOL
) -> dict:
    """Run the exported file with onnxruntime on every window of ``x [W,4,4]`` and compare with
    torch (and with the estimator's numpy :func:`reference_forward`). Raises :class:`TrainingError`
    above ``tol``."""
    # also checks the contract the estimator enforces (names, shapes, metadata)
    ann = FrictionANN(path, runtime="onnxruntime")  # the file as onnxruntime runs it
    x = np.ascontiguousarray(x, dtype=np.float32)
    ort_out = np.empty((len(x), 4), dtype=np.float32)
    for k in range(len(x)):
        ort_out[k] = ann.run(x[k])
    torch_out = predict(model, x)
    ref = reference_forward(model.paper_weights(), x.astype(np.float64))
    d_torch = float(np.max(np.abs(ort_out.astype(np.float64) - torch_out))) if len(x) else 0.0
    d_ref = float(np.max(np.abs(ort_out.astype(np.float64) - ref))) if len(x) else 0.0
    result = {
        "windows": int(len(x)),
        "max_abs_diff_onnx_vs_torch": d_torch,
        "max_abs_diff_onnx_vs_numpy_reference": d_ref,
        "tolerance": tol,
    }
    if not (d_torch <= tol and d_ref <= tol):
        raise TrainingError(
            f"ONNX model {path} disagrees with the trained network: max |onnx - torch| = "
            f"{d_torch:.3g}, max |onnx - numpy reference| = {d_ref:.3g} (tolerance {tol:g}); "
            "the export is wrong, do not ship it"
        )
    return result


def export_and_verify(
    res: TrainResult,
    ws: WindowSet,
    out: str | Path,
    window_s: float,
    v0_mode: str,
    metadata: dict[str, str],
    features: FrictionFeatures = DEFAULT_FEATURES,
    decel_source: str = "ax",
) -> dict:
    """Export to a temporary file next to ``out``, verify it, then move it into place (never leaves
    an unverified model at ``out``)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    export_onnx(res.model.paper_weights(), tmp, features, window_s, v0_mode, metadata, decel_source)
    try:
        check = verify_onnx(tmp, res.model, ws.x)
    except Exception:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(out)
    return check


# --- report
# --------------------------------------------------------------------------------------------
def write_report(
    report_dir: str | Path, res: TrainResult, ws: WindowSet, summary: dict
) -> list[Path]:
    """Loss curve, Fig. 11-like fit plots per wheel, scatter plots, ``summary.json`` and
    ``report.md``."""
    import matplotlib

    matplotlib.use("Agg")  # before pyplot is imported (by the plots below): no display needed

    d = Path(report_dir)
    d.mkdir(parents=True, exist_ok=True)
    files = [_write_loss_plot(res, d / "loss.png")]
    pred = predict(res.model, ws.x)
    files.append(_write_fit_per_wheel_plot(res, ws, pred, d / "fit_per_wheel.png"))
    files.append(_write_scatter_plot(res, ws, pred, d / "scatter_per_wheel.png"))
    files.append(d / "summary.json")
    files[-1].write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    files.append(d / "report.md")
    files[-1].write_text(_markdown(summary))
    return files


def _write_loss_plot(res: TrainResult, path: Path) -> Path:
    """Training (and validation) loss per epoch, with the kept epoch marked."""
    import matplotlib.pyplot as plt

    h = res.history
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.semilogy(h["epoch"], h["train_loss"], label="train")
    if not all(math.isnan(v) for v in h["val_loss"]):
        ax.semilogy(h["epoch"], h["val_loss"], label="validation (held-out runs)")
    ax.axvline(res.best_epoch, color="k", ls=":", lw=1, label=f"kept: epoch {res.best_epoch}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("binary cross-entropy (soft targets)")
    ax.set_title("Friction ANN training loss (4 wheels)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return _save_figure(fig, path)


def _write_fit_per_wheel_plot(
    res: TrainResult, ws: WindowSet, pred: np.ndarray, path: Path
) -> Path:
    """True mu and the network's output over all windows, one panel per wheel (cf. Fig. 11)."""
    import matplotlib.pyplot as plt

    order = np.lexsort((ws.t_s, ws.run))  # windows in run/time order, like Fig. 11's sample axis
    fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    idx = np.arange(len(order))
    for i, (ax, w) in enumerate(zip(axes, WHEELS)):
        ax.plot(idx, ws.y[order, i], "k-", lw=1.2, label="true reference")
        ax.plot(idx, pred[order, i], "r.", ms=1.2, alpha=0.5, label="ANN output")
        val = res.val_mask[order]
        if val.any():
            ax.fill_between(
                idx,
                0,
                1.1,
                where=val,
                color="tab:blue",
                alpha=0.08,
                step="mid",
                label="validation runs",
            )
        ax.set_ylabel(f"mu {w}")
        ax.set_ylim(0, 1.1)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", ncol=3, fontsize=8)
    axes[-1].set_xlabel("window (runs in order)")
    fig.suptitle("True road friction vs trained ANN output per wheel (cf. paper Fig. 11)")
    fig.tight_layout()
    return _save_figure(fig, path)


def _write_scatter_plot(res: TrainResult, ws: WindowSet, pred: np.ndarray, path: Path) -> Path:
    """Network output against true mu per wheel, training and validation windows apart."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(14, 3.8), sharey=True)
    for i, (ax, w) in enumerate(zip(axes, WHEELS)):
        for mask, c, lab in (
            (res.train_mask, "tab:gray", "train"),
            (res.val_mask, "tab:blue", "validation"),
        ):
            if mask.any():
                ax.plot(ws.y[mask, i], pred[mask, i], ".", ms=1.5, alpha=0.3, color=c, label=lab)
        ax.plot([0, 1], [0, 1], "k--", lw=1)
        m = res.metrics.get("val", res.metrics["train"])[w]
        ax.set_title(f"{w}: val RMSE {m['rmse']:.3f}, R2 {m['r2']:.3f}", fontsize=9)
        ax.set_xlabel("true mu")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("ANN mu")
    axes[0].legend(fontsize=8, markerscale=6)
    fig.tight_layout()
    return _save_figure(fig, path)


def _save_figure(fig, path: Path) -> Path:
    """Write ``fig`` (a matplotlib figure) to ``path`` and close it, so that the report's figures
    do not pile up in pyplot's registry."""
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _markdown(s: dict) -> str:
    lines = [
        "# Friction ANN training report",
        "",
        f"Command: `{s['command']}`",
        "",
        f"Output model: `{s['model_path']}`",
        "",
        "## Data",
        "",
    ]
    for k, v in s["data"].items():
        lines.append(f"- {k}: {v}")
    lines += ["", "## Training", ""]
    for k, v in s["train_config"].items():
        lines.append(f"- {k}: {v}")
    lines += [
        f"- best epoch (lowest validation BCE, kept): {s['best_epoch']}",
        f"- training time: {s['train_seconds']:.1f} s",
        "",
        "## Fit (network output vs true mu)",
        "",
        "| split | wheel | RMSE | MAE | R^2 | max abs err |",
        "|---|---|---|---|---|---|",
    ]
    for split, d in s["metrics"].items():
        for w, m in d.items():
            lines.append(
                f"| {split} | {w} | {m['rmse']:.4f} | {m['mae']:.4f} | {m['r2']:.4f} | "
                f"{m['max_abs_err']:.3f} |"
            )
    o = s["onnx_check"]
    lines += [
        "",
        "## ONNX check",
        "",
        f"onnxruntime vs torch on all {o['windows']} windows: max abs diff "
        f"{o['max_abs_diff_onnx_vs_torch']:.2e} (numpy reference: "
        f"{o['max_abs_diff_onnx_vs_numpy_reference']:.2e}), tolerance {o['tolerance']:g}.",
        "",
        "Figures: `loss.png`, `fit_per_wheel.png` (cf. paper Fig. 11), `scatter_per_wheel.png`.",
        "",
    ]
    return "\n".join(lines)


def build_summary(
    res: TrainResult, ws: WindowSet, command: str, model_path: str, onnx_check: dict, sources: dict
) -> dict:
    data = describe(ws)
    data["train_windows"] = int(res.train_mask.sum())
    data["val_windows"] = int(res.val_mask.sum())
    data["val_runs"] = sorted({ws.names[r] for r in np.unique(ws.run[res.val_mask])})
    data.update(sources)
    return {
        "command": command,
        "model_path": model_path,
        "data": data,
        "train_config": asdict(res.config),
        "best_epoch": res.best_epoch,
        "train_seconds": res.seconds,
        "metrics": res.metrics,
        "onnx_check": onnx_check,
        "final_train_bce": res.history["train_loss"][-1],
        "final_val_bce": res.history["val_loss"][-1],
    }
