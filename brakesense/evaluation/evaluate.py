"""Evaluation: simulate scenarios, run the integrated estimator over them, score against the truth.

Per run, the sensor signals go through a *sample source* (:mod:`brakesense.evaluation.sources`,
default
:func:`~brakesense.evaluation.sources.samples_from_sim`) into a fresh
:class:`~brakesense.estimation.Estimator` (:func:`~brakesense.estimation.run_offline`); the outputs
are compared with the simulator's truth:

per wheel (runs with braking), over the braking phase
(:func:`~brakesense.evaluation.metrics.braking_phase`):

* ``corr``, ``nrmse``: brake force ``Estimate.fx_N`` against the true tire force ``fx_N`` (eq. 29
  and range-normalised RMSE). Every tick counts with what the estimator output, whatever its state;
* ``paper_corr``: the paper's Table 2/3 value for that scenario and wheel (where there is one);
* ``wdo_corr``/``wdo_nrmse``: the wheel-dynamics observer with wheel-cylinder pressures;
  ``wdo_pm_corr``/``wdo_pm_nrmse``: the same observer fed the master pressure through the hydraulic
  lag model (:mod:`brakesense.evaluation.baseline`);
* ``mu_mae``: mean ``|mu - mu_true|`` over the braking ticks on which the estimator reports a valid
  ANN friction (``mu_valid``); ``mu_coverage``: the share of braking ticks with a valid friction;
  ``mu_mae_used``: the same over *all* braking ticks using the friction the brake force used
  (``mu_used``: the prior ``EstimatorConfig.mu_prior`` before the first window, or a value held from
  an earlier braking);

through the CAN frames (``via_can``, :mod:`brakesense.evaluation.can_path`: the run's sensor frames
of the shipped service configuration at their DBC cycle times, through the service core, same
estimator):

* ``can_corr``, ``can_nrmse``, ``can_mu_mae``: as above (an invalid force, e.g. on stale inputs,
  counts as 0 N); ``can_ceiling``: the correlation of the true force sampled where the held wheel
  speeds were taken and held (the ceiling for an estimator that does not predict between frames);
  ``can_mass_est_kg``, ``can_mass_err_pct``, ``can_mass_conv_s`` in ``"vehicle"``;

per run (key ``"vehicle"``): ``mass_true_kg``, ``mass_est_kg`` (the estimate at the end of the run),
``mass_err_pct``, ``mass_conv_s`` (time from the first Algorithm 1 update until the estimate stays
within 1 % of the truth; NaN if the car never stood still or it never converged), ``mass_measured``
(whether Algorithm 1 ran at all), ``mass_braking_kg``/``mass_braking_err_pct`` (mean estimate over
the braking phase: what the loads and the ANN used; the nominal mass when the run starts at speed),
``braking_s``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from brakesense.errors import ConfigError
from brakesense.estimation import Estimator, EstimatorConfig, run_offline
from brakesense.evaluation.baseline import baseline_forces
from brakesense.evaluation.can_path import can_path_applies, estimates_via_can
from brakesense.evaluation.metrics import (
    convergence_time,
    correlation,
    force_score,
    friction_score,
    nrmse,
    run_braking_phase,
)
from brakesense.evaluation.sources import samples_from_sim
from brakesense.service.core import build_estimator
from brakesense.sim.plants import resolve_plants
from brakesense.sim.scenario import SCENARIO_DIR, load_runs
from brakesense.units import WHEELS

PAPER_MASS_SCENARIOS = ("fig12_mass_1780", "fig12_mass_1980", "fig12_mass_2180")
PAPER_FORCE_SCENARIOS = (
    "fig13_mu_transition_1800kg",
    "fig14_mu_transition_2100kg",
    "fig15_split_mu_07_05",
    "fig16_split_mu_03_05",
)
PAPER_SCENARIOS = PAPER_MASS_SCENARIOS + PAPER_FORCE_SCENARIOS
# Tables 2 and 3 of the paper: brake-force correlation coefficient per wheel (fraction, not %)
PAPER_CORRELATION = {
    "fig13_mu_transition_1800kg": {"FL": 0.9293, "FR": 0.9350, "RL": 0.9008, "RR": 0.9202},
    "fig14_mu_transition_2100kg": {"FL": 0.8985, "FR": 0.8860, "RL": 0.8795, "RR": 0.8709},
    "fig15_split_mu_07_05": {"FL": 0.9303, "FR": 0.9621, "RL": 0.9308, "RR": 0.9212},
    "fig16_split_mu_03_05": {"FL": 0.9085, "FR": 0.9360, "RL": 0.9105, "RR": 0.9509},
}
PAPER_MIN_CORRELATION = 0.87  # "the braking force coincides with the actual one by more than 87 %"
TARGETS = {"corr_min": 0.95, "mass_err_pct": 1.0, "mass_conv_s": 0.3, "mu_mae": 0.08}
MASS_TOL = 0.01
log = logging.getLogger(__name__)


def extra_scenarios() -> list[str]:
    """Shipped scenarios not used for training: ``eval_*.toml`` and ``patch_front_before_rear``."""
    names = sorted(p.stem for p in SCENARIO_DIR.glob("eval_*.toml"))
    if (SCENARIO_DIR / "patch_front_before_rear.toml").is_file():
        names.append("patch_front_before_rear")
    return names


def default_scenarios() -> list[str]:
    return list(PAPER_SCENARIOS) + extra_scenarios()


@dataclass
class RunEvaluation:
    """One evaluated run: inputs, estimator outputs, baseline forces, phase mask and metrics."""

    name: str
    scenario: str
    result: object  # brakesense.sim.engine.RunResult
    est: dict[str, np.ndarray]
    baseline: dict[str, np.ndarray]
    phase: np.ndarray
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)
    seconds: float = 0.0
    # brakesense.evaluation.can_path.CanRun when evaluated through the CAN frames
    can: object = None

    @property
    def has_braking(self) -> bool:
        return bool(self.phase.any())


def make_estimator(
    vehicle,
    dt_s: float,
    model_path=None,
    tire_map_path=None,
    config: EstimatorConfig | None = None,
    **kw,
) -> Estimator:
    cfg = config or EstimatorConfig(dt_s=dt_s)
    return Estimator(vehicle, cfg, model_path=model_path, tire_map_path=tire_map_path, **kw)


def evaluate_run(
    result,
    estimator: Estimator,
    source: Callable = samples_from_sim,
    scenario: str | None = None,
    with_baseline: bool = True,
    via_can: bool = False,
    can_config=None,
    can_cycles_ms: dict[str, float] | None = None,
) -> RunEvaluation:
    """Run ``estimator`` (reset first) over one simulated run and compute the metrics of the module
    doc; ``via_can``: also through the CAN frames of ``can_config`` (default: the shipped service
    configuration), each message at its DBC cycle time or at ``can_cycles_ms[message name]``."""
    t0 = time.perf_counter()
    estimator.reset()
    est = run_offline(estimator, source(result))
    seconds = time.perf_counter() - t0
    can = None
    if via_can:
        if can_path_applies(result, can_config):
            can = estimates_via_can(result, estimator, can_config, can_cycles_ms)
        else:
            log.warning(
                "%s: time step %g s is not the service's tick: not evaluated through the CAN "
                "frames",
                result.spec.name,
                result.spec.dt_s,
            )
    s, tr = result.sensors, result.truth
    dt = float(result.spec.dt_s)
    phase = run_braking_phase(tr, s)
    base = baseline_forces(result.spec.vehicle, s, dt) if with_baseline else {}
    ev = RunEvaluation(
        name=result.spec.name,
        scenario=scenario or result.spec.name,
        result=result,
        est=est,
        baseline=base,
        phase=phase,
        seconds=seconds,
        can=can,
    )
    ev.metrics = compute_metrics(ev)
    return ev


def compute_metrics(ev: RunEvaluation) -> dict[str, dict[str, float]]:
    r, est, ph = ev.result, ev.est, ev.phase
    tr = r.truth
    out: dict[str, dict[str, float]] = {}
    if ph.any():
        fx_true = np.asarray(tr["fx_N"], dtype=float)
        mu_true = np.asarray(tr["mu"], dtype=float)
        paper = PAPER_CORRELATION.get(ev.scenario, {})
        for i, w in enumerate(WHEELS):
            x = fx_true[ph, i]
            corr, err = force_score(fx_true[:, i], est["fx_N"][:, i], ph)
            m: dict[str, float] = {"corr": corr, "nrmse": err, "paper_corr": paper.get(w, math.nan)}
            if "wheel" in ev.baseline:
                m["wdo_corr"] = correlation(x, ev.baseline["wheel"][ph, i])
                m["wdo_nrmse"] = nrmse(x, ev.baseline["wheel"][ph, i])
            m["wdo_pm_corr"] = (
                correlation(x, ev.baseline["master"][ph, i]) if ev.baseline else math.nan
            )
            m["wdo_pm_nrmse"] = nrmse(x, ev.baseline["master"][ph, i]) if ev.baseline else math.nan
            m["mu_mae"], m["mu_coverage"] = friction_score(
                mu_true[:, i], est["mu"][:, i], est["mu_valid"][:, i], ph
            )
            m["mu_mae_used"] = float(np.mean(np.abs(est["mu_used"][ph, i] - mu_true[ph, i])))
            if ev.can is not None:
                ce = ev.can.est
                m["can_corr"], m["can_nrmse"] = force_score(fx_true[:, i], ce["fx_N"][:, i], ph)
                m["can_ceiling"] = correlation(x, ev.can.held_fx[ph, i])
                m["can_mu_mae"], _ = friction_score(
                    mu_true[:, i], ce["mu"][:, i], ce["mu_valid"][:, i], ph
                )
            out[w] = m
    mass_true = float(r.spec.mass_kg)
    mass_est, measured, conv = _mass(r.t_s, est, mass_true)
    v = {
        "mass_true_kg": mass_true,
        "mass_est_kg": float(mass_est[-1]),
        "mass_err_pct": float(100.0 * (mass_est[-1] - mass_true) / mass_true),
        "mass_measured": measured,
        "mass_conv_s": conv,
        "braking_s": float(ph.sum() * float(r.spec.dt_s)),
    }
    if ev.can is not None:
        m_can, _, conv_can = _mass(r.t_s, ev.can.est, mass_true)
        v["can_mass_est_kg"] = float(m_can[-1])
        v["can_mass_err_pct"] = float(100.0 * (m_can[-1] - mass_true) / mass_true)
        v["can_mass_conv_s"] = conv_can
    if ph.any():  # the mass the loads (eqs. 7-10) and the ANN actually used while braking
        mb = float(np.mean(mass_est[ph]))
        v["mass_braking_kg"] = mb
        v["mass_braking_err_pct"] = float(100.0 * (mb - mass_true) / mass_true)
    out["vehicle"] = v
    return out


def _mass(
    t_s: np.ndarray, est: dict[str, np.ndarray], mass_true: float
) -> tuple[np.ndarray, bool, float]:
    """(mass estimate [T], whether Algorithm 1 ran, time from its first update to staying within 1
    %)."""
    mass_est = est["mass_kg"]
    active = np.flatnonzero(est["mass_active"])
    if active.size == 0:
        return mass_est, False, math.nan
    return (
        mass_est,
        True,
        convergence_time(t_s, mass_est, mass_true, MASS_TOL, t0=float(t_s[active[0]])),
    )


def evaluate(
    scenarios: Sequence[str | Path] | None = None,
    model_path=None,
    tire_map_path=None,
    source: Callable = samples_from_sim,
    progress: bool = False,
    with_baseline: bool = True,
    config: EstimatorConfig | None = None,
    via_can: bool = False,
    can_config=None,
    can_cycles_ms: dict[str, float] | None = None,
    sensor_seed: int | None = None,
    plant=None,
    service_config=None,
) -> list[RunEvaluation]:
    """Simulate the scenarios (default :func:`default_scenarios`) and evaluate every run
    (``via_can``: also through the CAN frames, :mod:`brakesense.evaluation.can_path`);
    ``sensor_seed``: draw every run's sensor noise from this seed instead of its scenario's (the
    same manoeuvre with other noise: how much a figure owes to one draw).

    ``plant``: a :class:`~brakesense.sim.plants.Plant` (default: brakesense's simulator);
    ``service_config``: a :class:`~brakesense.service.config.ServiceConfig` whose estimator
    (vehicle, friction model, tire map, [estimator] table) is evaluated and whose DBC the CAN path
    uses; the shipped scenarios are then retargeted to the plant's car, or to the configuration's
    car on brakesense's simulator."""
    scenarios = list(scenarios) if scenarios else default_scenarios()
    if plant is None:
        plant = resolve_plants("sim")[0]
    vehicle_file = plant.vehicle_file
    if vehicle_file is None and service_config is not None and service_config.vehicle.source:
        vehicle_file = Path(service_config.vehicle.source)
    results, labels = _simulate_scenarios(scenarios, plant, vehicle_file, sensor_seed, progress)
    out = []
    estimators: dict = {}
    for label, res in zip(labels, results):
        estimator = _estimator_for(
            estimators, label, res, service_config, model_path, tire_map_path, config
        )
        out.append(
            evaluate_run(
                res,
                estimator,
                source,
                scenario=label,
                with_baseline=with_baseline,
                via_can=via_can,
                can_config=can_config if can_config is not None else service_config,
                can_cycles_ms=can_cycles_ms,
            )
        )
        if progress:
            log.info("%s: evaluated", label)
    return out


def _simulate_scenarios(
    scenarios: Sequence[str | Path],
    plant,
    vehicle_file: Path | None,
    sensor_seed: int | None,
    progress: bool,
) -> tuple[list, list[str]]:
    """Every scenario's runs simulated on ``plant``, with the label each run is evaluated under
    (the scenario's name, or the run's where a scenario has several)."""
    results: list = []
    labels: list[str] = []
    for sc in scenarios:
        runs = load_runs(sc, vehicle_file)
        if sensor_seed is not None:
            runs = [replace(r, sensors=replace(r.sensors, seed=sensor_seed)) for r in runs]
        label = Path(str(sc)).stem
        if progress:
            log.info("%s: simulating %s on %s", label, f"{len(runs)} run(s)", plant.description)
        # one simulate() call per scenario file: the simulator seeds a run's sensor noise with
        # (scenario seed, index of the run in the call), so this keeps a scenario's data independent
        # of which other scenarios are evaluated with it
        results += plant.simulate(runs, progress=False)  # one log line per scenario instead of bars
        labels += [label if len(runs) == 1 else r.name for r in runs]
    return results, labels


def _estimator_for(
    estimators: dict,
    label: str,
    res,
    service_config,
    model_path,
    tire_map_path,
    config: EstimatorConfig | None,
) -> Estimator:
    """The estimator for run ``res``, built on first use and cached in ``estimators``: one per car
    and time step, or the service configuration's one (which must run at its tick)."""
    key = (id(res.spec.vehicle), res.spec.dt_s)
    if service_config is not None:
        key = ("config", res.spec.dt_s)
    if key not in estimators:
        if service_config is not None:
            if abs(res.spec.dt_s - service_config.tick_ms * 1e-3) > 1e-12:
                raise ConfigError(
                    f"{label}: time step {res.spec.dt_s:g} s is not the tick of "
                    f"{service_config.source} ({service_config.tick_ms} ms); set dt_s = "
                    f"{service_config.tick_ms * 1e-3:g} in the scenario"
                )
            estimators[key] = build_estimator(service_config)
        else:
            estimators[key] = make_estimator(
                res.spec.vehicle,
                res.spec.dt_s,
                model_path,
                tire_map_path,
                config=config if config is None else _with_dt(config, res.spec.dt_s),
            )
    return estimators[key]


def _with_dt(cfg: EstimatorConfig, dt: float) -> EstimatorConfig:
    return replace(cfg, dt_s=dt)


# --- reporting
# ----------------------------------------------------------------------------------------
def to_json(evals: Sequence[RunEvaluation]) -> dict:
    """``{scenario: {wheel: {metric: value}, "vehicle": {...}}}``; NaN becomes null."""

    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    return {
        ev.scenario: {k: {mk: clean(mv) for mk, mv in d.items()} for k, d in ev.metrics.items()}
        for ev in evals
    }


def _f(v, fmt="{:.3f}", width=6) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-".rjust(width)
    return fmt.format(v).rjust(width)


def format_table(
    evals: Sequence[RunEvaluation],
    ours: str = "integrated estimator (ANN friction and friction "
    "observer + tire map + force balance)",
) -> str:
    """Plain-text tables: brake force (cf. paper Tables 2-3) with the baseline, mass, and the
    targets; ``ours`` says what the ``corr`` column is."""
    lines = []
    force = [ev for ev in evals if ev.has_braking]
    if force:
        lines += _force_table(force, ours)
        lines.append("")
    lines += _mass_table(evals)
    lines.append("")
    lines += format_targets(evals)
    return "\n".join(lines)


def _force_table(force: Sequence[RunEvaluation], ours: str) -> list[str]:
    """The brake force table of the runs that brake: legend, header and one row per wheel."""
    w_sc = max(26, max(len(ev.scenario) for ev in force))
    can = any(ev.can is not None for ev in force)
    lines = [
        "Brake force over the braking phase: correlation coefficient (eq. 29) and NRMSE; mu "
        "MAE while braking",
        f"  corr = {ours}, fed the simulator's 1 kHz sensor signals (the paper's setting); "
        "paper = Tables 2/3; WDO = wheel-dynamics observer (pw: wheel pressures, pm: master "
        "pressure + lag model)",
    ]
    if can:
        lines.append(
            "  CAN = the same estimator fed the run's CAN frames (the service configuration's "
            "DBC at its cycle times) through the service core; ceil = the truth sampled at "
            "those frames' instants and held: the ceiling for an estimator that does not "
            "predict between frames"
        )
    head = (
        f"{'scenario':<{w_sc}} {'wheel':<5} {'corr':>6} {'paper':>6} {'NRMSE':>6} | "
        + (f"{'CAN':>6} {'ceil':>6} {'NRMSE':>6} | " if can else "")
        + f"{'WDOpw':>6} {'NRMSE':>6} | {'WDOpm':>6} {'NRMSE':>6} | {'muMAE':>6} {'cover':>6} "
        f"{'MAEall':>6}"
    )
    lines.append(head)
    lines.append("-" * len(head))
    for ev in force:
        for w in WHEELS:
            # the scenario is named on its first wheel's row only
            lines.append(_force_row(ev.scenario if w == "FL" else "", w, ev.metrics[w], w_sc, can))
    return lines


def _force_row(scenario: str, wheel: str, m: dict[str, float], w_sc: int, can: bool) -> str:
    cols = (
        " ".join(_f(m.get(k)) for k in ("can_corr", "can_ceiling", "can_nrmse")) + " | "
        if can
        else ""
    )
    return (
        f"{scenario:<{w_sc}} {wheel:<5} {_f(m['corr'])} "
        f"{_f(m['paper_corr'])} {_f(m['nrmse'])} | {cols}{_f(m.get('wdo_corr'))} "
        f"{_f(m.get('wdo_nrmse'))} | {_f(m['wdo_pm_corr'])} {_f(m['wdo_pm_nrmse'])} | "
        f"{_f(m['mu_mae'])} {_f(m['mu_coverage'], '{:.2f}')} {_f(m['mu_mae_used'])}"
    )


def _mass_table(evals: Sequence[RunEvaluation]) -> list[str]:
    """The mass table of all runs: legend, header and one row per run."""
    w_sc = max(26, max(len(ev.scenario) for ev in evals))
    can = any(ev.can is not None for ev in evals)
    lines = [
        "Mass (Algorithm 1): estimate at the end of the run, time to stay within 1 %, mean while "
        "braking" + ("; CAN: through the CAN frames" if can else "")
    ]
    head = (
        f"{'scenario':<{w_sc}} {'true kg':>8} {'est kg':>8} {'err %':>7} {'t(1%) s':>8} | "
        f"{'braking kg':>10} {'err %':>7}"
        + (f" | {'CAN kg':>8} {'err %':>7} {'t(1%) s':>8}" if can else "")
    )
    lines.append(head)
    lines.append("-" * len(head))
    lines += [_mass_row(ev.scenario, ev.metrics["vehicle"], w_sc, can) for ev in evals]
    return lines


def _mass_row(scenario: str, v: dict[str, float], w_sc: int, can: bool) -> str:
    br = (
        f"{v['mass_braking_kg']:10.1f} {v['mass_braking_err_pct']:+7.2f}"
        if "mass_braking_kg" in v
        else f"{'-':>10} {'-':>7}"
    )
    cm = (
        f" | {_f(v.get('can_mass_est_kg'), '{:.1f}', 8)} "
        f"{_f(v.get('can_mass_err_pct'), '{:+.2f}', 7)} "
        f"{_f(v.get('can_mass_conv_s'), '{:.3f}', 8)}"
        if can
        else ""
    )
    return (
        f"{scenario:<{w_sc}} {v['mass_true_kg']:8.1f} {v['mass_est_kg']:8.1f} "
        f"{v['mass_err_pct']:+7.2f} {_f(v['mass_conv_s'], '{:.3f}', 8)} | {br}{cm}"
    )


def target_summary(evals: Sequence[RunEvaluation]) -> dict:
    paper_force = [ev for ev in evals if ev.scenario in PAPER_FORCE_SCENARIOS and ev.has_braking]
    paper_mass = [ev for ev in evals if ev.scenario in PAPER_MASS_SCENARIOS]
    res: dict = {}
    if paper_force:
        maes = [ev.metrics[w]["mu_mae"] for ev in paper_force for w in WHEELS]
        v, ev, w = _worst(paper_force, "corr")
        res["corr_min"], res["corr_worst"] = v, f"{ev.scenario} {w}"
        res["mu_mae_max"] = float(np.nanmax(maes)) if maes else math.nan
        if all(ev.can is not None for ev in paper_force):
            v, ev, w = _worst(paper_force, "can_corr")
            res["can_corr_min"], res["can_worst"] = v, f"{ev.scenario} {w}"
            res["can_ceiling_at_min"] = ev.metrics[w]["can_ceiling"]
            res["can_ceiling_min"] = float(
                np.nanmin([ev.metrics[w]["can_ceiling"] for ev in paper_force for w in WHEELS])
            )
            res["can_mu_mae_max"] = float(
                np.nanmax([ev.metrics[w]["can_mu_mae"] for ev in paper_force for w in WHEELS])
            )
    if paper_mass:
        res["mass_err_pct_max"] = float(
            max(abs(ev.metrics["vehicle"]["mass_err_pct"]) for ev in paper_mass)
        )
        res["mass_conv_s_max"] = float(
            max(ev.metrics["vehicle"]["mass_conv_s"] for ev in paper_mass)
        )
    return res


def _worst(evals: Sequence[RunEvaluation], metric: str) -> tuple[float, RunEvaluation, str]:
    """The lowest ``metric`` over every wheel of ``evals``, with the run and wheel it is on; a NaN
    counts as the worst (a wheel whose correlation is undefined has met no target)."""
    v, i, w = min(
        ((ev.metrics[w][metric], i, w) for i, ev in enumerate(evals) for w in WHEELS),
        key=lambda c: c[0] if math.isfinite(c[0]) else -math.inf,
    )
    return float(v), evals[i], w


def format_targets(evals: Sequence[RunEvaluation]) -> list[str]:
    s = target_summary(evals)
    lines = ["Targets (paper scenarios)"]
    if "corr_min" in s:
        ok = s["corr_min"] >= TARGETS["corr_min"]
        lines.append(
            f"  brake-force correlation, worst wheel: {s['corr_min']:.4f}  ({s['corr_worst']}; "
            f"target >= {TARGETS['corr_min']}, paper >= {PAPER_MIN_CORRELATION})  "
            f"{'met' if ok else 'MISSED'}"
        )
        ok = (
            s["mu_mae_max"] <= TARGETS["mu_mae"]
            and not s.get("can_mu_mae_max", 0.0) > TARGETS["mu_mae"]
        )
        can = f"; through the CAN frames {s['can_mu_mae_max']:.3f}" if "can_mu_mae_max" in s else ""
        lines.append(
            f"  mu MAE while braking, worst wheel:   {s['mu_mae_max']:.3f}  (target <= "
            f"{TARGETS['mu_mae']}{can})  "
            f"{'met' if ok else 'MISSED'}"
        )
    if "can_corr_min" in s:
        ok = s["can_corr_min"] >= TARGETS["corr_min"]
        lines.append(
            f"  through the CAN frames, worst wheel: {s['can_corr_min']:.4f}  ({s['can_worst']}; "
            f"the frames' sampling allows {s['can_ceiling_at_min']:.3f} there, "
            f"{s['can_ceiling_min']:.3f} at worst)  {'met' if ok else 'MISSED'}"
        )
    if "mass_err_pct_max" in s:
        ok = (
            s["mass_err_pct_max"] <= TARGETS["mass_err_pct"]
            and s["mass_conv_s_max"] < TARGETS["mass_conv_s"]
        )
        lines.append(
            f"  mass: worst error {s['mass_err_pct_max']:.2f} %, worst time to 1 % "
            f"{s['mass_conv_s_max']:.3f} s  "
            f"(target within 1 % in < {TARGETS['mass_conv_s']} s)  {'met' if ok else 'MISSED'}"
        )
    return lines


def format_plant_summary(by_plant: dict[str, Sequence[RunEvaluation]]) -> str:
    """One line per plant: the paper scenarios' worst wheels (the targets' view), side by side."""
    lines = [
        "Plants side by side (paper scenarios; worst wheel)",
        f"  {'plant':<14} {'corr 1 kHz':>22} {'corr CAN':>22} {'mu MAE':>7} {'mass err %':>10}",
    ]
    for name, evals in by_plant.items():
        s = target_summary(evals)
        corr = f"{s['corr_min']:.3f} ({_short_where(s['corr_worst'])})" if "corr_min" in s else "-"
        can = (
            f"{s['can_corr_min']:.3f} ({_short_where(s['can_worst'])})"
            if "can_corr_min" in s
            else "-"
        )
        lines.append(
            f"  {name:<14} {corr:>22} {can:>22} {_f(s.get('mu_mae_max'), width=7)} "
            f"{_f(s.get('mass_err_pct_max'), '{:.2f}', 10)}"
        )
    return "\n".join(lines)


def _short_where(where: str) -> str:
    """``"fig16_split_mu_03_05 RR"`` -> ``"fig16 RR"``."""
    sc, _, wheel = where.rpartition(" ")
    return f"{sc.split('_')[0]} {wheel}"
