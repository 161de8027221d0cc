"""Estimator settings on both plants: the paper's brakings once per plant, then each setting over
them.

    .venv/bin/python tools/config_sweep.py mu_filter_tau_s=0.08 mu_filter_tau_s=0.15 ...
    .venv/bin/python tools/config_sweep.py base --scenario eval_split_mu_08_02_2000kg

Each argument is one variant, ``FIELD=VALUE[,FIELD=VALUE...]`` of
:class:`brakesense.estimation.EstimatorConfig` (``base`` for the shipped settings). Prints per
variant, plant and paper scenario the brake-force correlation per wheel (1 kHz signals) and the
worst mu MAE. brakesense's simulator runs the shipped C-class estimator; the CommonRoad Escort
(parameter set 1) its shipped calibration. Nothing is tuned per plant: a setting is one value for
both. About 3 minutes to simulate, then ~20 s per variant.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from brakesense.estimation import Estimator
from brakesense.evaluation.evaluate import PAPER_FORCE_SCENARIOS, evaluate_run
from brakesense.service.config import load_config
from brakesense.service.core import build_estimator, estimator_config
from brakesense.sim.plants import commonroad_plant, resolve_plants
from brakesense.sim.scenario import load_runs
from brakesense.units import WHEELS


def parse_variant(text: str) -> dict:
    if text == "base":
        return {}
    out: dict = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        default = getattr(estimator_config(load_config("c_class_can")), key)
        if isinstance(default, bool):
            if value not in ("true", "false"):
                raise SystemExit(f"{key}: true or false, got {value!r}")
            out[key] = value == "true"
        else:
            out[key] = type(default)(value)
    return out


def _short(scenario: str) -> str:
    """fig13 for a paper figure's scenario, else the whole name."""
    head = scenario.split("_")[0]
    return head if head.startswith("fig") else scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("variant", nargs="+")
    ap.add_argument(
        "--scenario",
        action="append",
        help="a shipped scenario to run (repeatable; default: the paper's Figs. 13-16)",
    )
    args = ap.parse_args()
    scenarios = args.scenario or list(PAPER_FORCE_SCENARIOS)
    cr, sim = commonroad_plant(1), resolve_plants("sim")[0]
    plants = [
        ("sim", sim, load_config("c_class_can")),
        ("commonroad:1", cr, load_config(cr.calibration)),
    ]
    runs = {
        (name, sc): pl.simulate(load_runs(sc, pl.vehicle_file))[0]
        for name, pl, _ in plants
        for sc in scenarios
    }
    for text in args.variant:
        changes = parse_variant(text)
        for name, _, cfg in plants:
            base = build_estimator(cfg)
            est = Estimator(
                cfg.vehicle,
                replace(estimator_config(cfg), **changes),
                ann=base.ann,
                tire_map=base.tire_map,
            )
            for sc in scenarios:
                m = evaluate_run(runs[(name, sc)], est, scenario=sc, with_baseline=False).metrics
                corr = " / ".join(f"{m[w]['corr']:.3f}" for w in WHEELS)
                print(
                    f"{text:<28} {name:<13} {_short(sc):<6} {corr}  mu MAE "
                    f"{max(m[w]['mu_mae'] for w in WHEELS):.3f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
