"""``brakesense simulate SCENARIO --out run.csv|run.mcap|run.log [--plot run.png] [--plant
commonroad:N]``.

``--plant commonroad:N`` runs the scenario on the CommonRoad multi-body plant instead of
brakesense's simulator (:mod:`brakesense.sim.plants`; a shipped scenario's masses scaled to that
car), e.g. to replay a log of a car brakesense was not built on: ``brakesense simulate
fig13_mu_transition_1800kg --plant commonroad:1 --out escort.log`` then ``brakesense replay
escort.log --config brakesense/data/calibrations/commonroad_ford_escort/ brakesense.toml``."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from brakesense.errors import ConfigError
from brakesense.sim.engine import simulate
from brakesense.sim.io import write_csv, write_mcap
from brakesense.sim.plants import resolve_plants
from brakesense.sim.plot import plot_run
from brakesense.sim.scenario import load_runs, load_scenario
from brakesense.sim.traffic import play_on_bus, write_traffic

log = logging.getLogger("brakesense.simulate")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenario",
        help="scenario TOML file, or the name of a shipped scenario (e.g. "
        "fig13_mu_transition_1800kg)",
    )
    p.add_argument("--out", type=Path, help="write sensors + ground truth: .csv or .mcap")
    p.add_argument("--plot", type=Path, help="write an overview plot (PNG) of the first run")
    p.add_argument(
        "--to",
        metavar="INTERFACE:CHANNEL",
        help="play the run onto a CAN bus in real time (see `serve`)",
    )
    p.add_argument(
        "--plant",
        default="sim",
        metavar="PLANT",
        help="sim (brakesense's simulator, default) or commonroad:1 / commonroad:3 (the "
        "independent CommonRoad plant, Ford Escort / VW Vanagon; needs the plant extra)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.out is not None and args.out.suffix not in (".csv", ".mcap", ".log"):
        raise ConfigError(f"--out {args.out}: use a .csv, .mcap or .log (candump) file name")
    if args.out is None and args.plot is None and not args.to:
        raise ConfigError(
            "nothing to do: give --out FILE (.csv, .mcap, .log), --plot FILE.png or --to "
            "INTERFACE:CHANNEL"
        )
    for flag, path in (("--out", args.out), ("--plot", args.plot)):
        if path is not None and not path.parent.is_dir():
            raise ConfigError(
                f"{flag} {path}: folder {path.parent} does not exist; create it or choose another"
            )
    t0 = time.perf_counter()
    if args.plant == "sim":
        results = simulate(load_scenario(args.scenario), progress=not args.quiet)
    else:
        plants = resolve_plants(args.plant)
        if len(plants) != 1:
            raise ConfigError(f"--plant {args.plant}: name one car, e.g. --plant commonroad:1")
        results = plants[0].simulate(load_runs(args.scenario, plants[0].vehicle_file))
    log.info(
        "simulated %d run(s), %.1f s of data in %.1f s",
        len(results),
        sum(r.t_s[-1] for r in results),
        time.perf_counter() - t0,
    )
    if args.out is not None:
        if args.out.suffix == ".csv":
            write_csv(results, args.out)
        elif args.out.suffix == ".mcap":
            write_mcap(results, args.out)
        else:  # the CAN frames of the DBC, as a log of the suffix's format
            write_traffic(results, args.out)
        log.info("wrote %s", args.out)
    if args.plot is not None:
        plot_run(results[0], args.plot)
        log.info("wrote %s%s", args.plot, f" (run 1 of {len(results)})" if len(results) > 1 else "")
    if args.to:
        play_on_bus(results[0], args.to)
    return 0
