"""Overview plot of one simulated run: what a vehicle engineer checks first."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from brakesense.sim.engine import RunResult
from brakesense.units import BAR, WHEELS

COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def plot_run(r: RunResult, path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, s, tr = r.t_s, r.sensors, r.truth
    fig, ax = plt.subplots(4, 2, figsize=(14, 13), sharex=True)
    fig.suptitle(
        f"{r.spec.name} — {r.spec.mass_kg:.0f} kg, ABS {'on' if r.spec.abs_enabled else 'off'}"
    )
    a = ax[0, 0]
    a.plot(t, tr["vx_mps"] * 3.6, "k", lw=2, label="Vx")
    for j, w in enumerate(WHEELS):
        a.plot(
            t,
            s["omega_radps"][:, j] * r.spec.vehicle.r_eff_m * 3.6,
            color=COLORS[j],
            lw=0.7,
            label=f"r·ω {w}",
        )
    a.set_ylabel("speed [km/h]")
    a.legend(fontsize=7, ncol=3)
    b = a.twinx()
    b.plot(t, s["p_master_Pa"] / BAR, "m--", lw=0.8)
    b.set_ylabel("master pressure [bar]", color="m")
    a = ax[0, 1]
    a.plot(t, tr["ax_mps2"] / 9.80665, label="ax (true)")
    a.plot(t, s["ax_mps2"] / 9.80665, lw=0.4, alpha=0.6, label="ax (IMU)")
    a.plot(t, tr["ay_mps2"] / 9.80665, label="ay (true)")
    a.set_ylabel("acceleration [g]")
    a.legend(fontsize=7)
    for (row, col), key, label, scale in (
        ((1, 0), "mu", "road μ", 1.0),
        ((1, 1), "fx_N", "Fx [kN]", 1e-3),
        ((2, 0), "fz_N", "Fz [kN]", 1e-3),
        ((2, 1), "slip", "slip ratio (eq. 2)", 1.0),
    ):
        for j, w in enumerate(WHEELS):
            ax[row, col].plot(t, tr[key][:, j] * scale, color=COLORS[j], lw=0.9, label=w)
        ax[row, col].set_ylabel(label)
        ax[row, col].legend(fontsize=7, ncol=4)
    for j, w in enumerate(WHEELS):
        ax[3, 0].plot(t, s["defl_m"][:, j] * 1e3, color=COLORS[j], lw=0.9, label=w)
        ax[3, 1].plot(t, s["p_wheel_Pa"][:, j] / BAR, color=COLORS[j], lw=0.7, label=w)
    ax[3, 0].set_ylabel("strut deflection [mm]")
    ax[3, 0].legend(fontsize=7, ncol=4)
    ax[3, 1].set_ylabel("wheel pressure [bar]")
    ax[3, 1].legend(fontsize=7, ncol=4)
    c = ax[3, 1].twinx()
    swa_deg = np.degrees(s["swa_rad"])
    c.plot(t, swa_deg, "k:", lw=0.8)
    lim = max(10.0, float(np.abs(swa_deg).max()) * 1.2)
    c.set_ylim(-lim, lim)
    c.set_ylabel("SWA [deg]")
    for a in ax[-1]:
        a.set_xlabel("time [s]")
    for a in ax.flat:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
