"""Figures like the paper's Figs. 12-16: estimate vs truth (mass; per-wheel friction and brake
force)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from brakesense.units import BAR, WHEELS

COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def _span(ev, margin_s: float = 0.7) -> tuple[float, float]:
    t = ev.result.t_s
    idx = np.flatnonzero(ev.phase)
    if idx.size == 0:
        return float(t[0]), float(t[-1])
    return max(float(t[0]), float(t[idx[0]]) - margin_s), min(
        float(t[-1]), float(t[idx[-1]]) + margin_s
    )


def plot_mass(ev, path: Path) -> Path:
    import matplotlib.pyplot as plt

    r, est = ev.result, ev.est
    t = r.t_s
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    ax[0].plot(t, r.truth["vx_mps"] * 3.6, "k")
    ax[0].axhline(10.0, color="gray", ls=":", lw=1)
    ax[0].set_ylabel("Vx [km/h]")
    for i, w in enumerate(WHEELS):
        ax[1].plot(t, r.sensors["defl_m"][:, i] * 1e3, color=COLORS[i], lw=0.8, label=w)
    ax[1].set_ylabel("spring deflection [mm]")
    ax[1].legend(ncol=4, fontsize=8)
    m = ev.metrics["vehicle"]
    ax[2].plot(t, r.truth["mass_kg"], "k", label="true")
    ax[2].plot(t, est["mass_kg"], "r", label="estimated")
    ax[2].fill_between(
        t,
        0.99 * m["mass_true_kg"],
        1.01 * m["mass_true_kg"],
        color="gray",
        alpha=0.2,
        label="+/-1 %",
    )
    ax[2].set_ylabel("mass [kg]")
    ax[2].set_xlabel("time [s]")
    conv = m["mass_conv_s"]
    ax[2].set_title(f"error {m['mass_err_pct']:+.2f} %, within 1 % after {conv:.3f} s", fontsize=9)
    ax[2].legend(fontsize=8)
    fig.suptitle(f"{ev.scenario}: mass estimation (cf. paper Fig. 12)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_braking(ev, path: Path) -> Path:
    import matplotlib.pyplot as plt

    r, est = ev.result, ev.est
    t = r.t_s
    lo, hi = _span(ev)
    sel = (t >= lo) & (t <= hi)
    fig, ax = plt.subplots(6, 1, figsize=(10, 15), sharex=True)
    ax[0].plot(t[sel], r.truth["vx_mps"][sel] * 3.6, "k", label="Vx [km/h]")
    ax0b = ax[0].twinx()
    ax0b.plot(t[sel], r.sensors["p_master_Pa"][sel] / BAR, color="tab:purple", lw=0.8)
    ax0b.set_ylabel("master pressure [bar]", color="tab:purple")
    ax[0].set_ylabel("Vx [km/h]")
    ax[0].set_title("(a) speed and brake")
    for i, w in enumerate(WHEELS):
        ax[1].plot(t[sel], r.truth["mu"][sel, i], color=COLORS[i], lw=1.5, alpha=0.5)
        ax[1].plot(t[sel], est["mu"][sel, i], color=COLORS[i], lw=0.8, ls="--", label=f"{w} est.")
    ax[1].set_ylabel("mu")
    ax[1].set_ylim(0, 1.15)
    ax[1].set_title("(b) road friction: true (solid, wide) and estimated (dashed)")
    ax[1].legend(ncol=4, fontsize=8)
    for i, w in enumerate(WHEELS):
        a = ax[2 + i]
        m = ev.metrics[w]
        a.plot(t[sel], r.truth["fx_N"][sel, i], "k", lw=1.2, label="true")
        a.plot(
            t[sel],
            est["fx_N"][sel, i],
            "r",
            lw=0.7,
            label=f"estimated, 1 kHz signals (corr {m['corr']:.3f})",
        )
        if ev.can is not None:
            a.plot(
                t[sel],
                ev.can.est["fx_N"][sel, i],
                color="tab:blue",
                lw=0.6,
                alpha=0.8,
                label=f"estimated, CAN frames (corr {m['can_corr']:.3f})",
            )
        if "wheel" in ev.baseline:
            a.plot(
                t[sel],
                ev.baseline["wheel"][sel, i],
                color="tab:green",
                lw=0.6,
                alpha=0.7,
                label=f"WDO, wheel pressure (corr {m['wdo_corr']:.3f})",
            )
        a.set_ylabel(f"Fx {w} [N]")
        lo_f = float(np.nanmin(r.truth["fx_N"][sel, i]))
        a.set_ylim(min(-500.0, 1.6 * lo_f), max(300.0, -0.3 * lo_f))
        a.legend(fontsize=7, loc="lower right")
        a.grid(True, alpha=0.3)
    ax[-1].set_xlabel("time [s]")
    ax[-1].set_xlim(lo, hi)
    fig.suptitle(f"{ev.scenario}: friction and brake force estimation (cf. paper Figs. 13-16)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_plots(evals, out_dir) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    files = []
    for ev in evals:
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in ev.scenario)
        if ev.has_braking:
            files.append(plot_braking(ev, d / f"{safe}.png"))
        else:
            files.append(plot_mass(ev, d / f"{safe}.png"))
    return files
