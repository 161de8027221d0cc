"""``brakesense replay FILE|DIR ... [--out DIR] [--report DIR] [--json] [--to INTERFACE:CHANNEL
[--speed X]]``.

Offline (default): each file runs through the service's estimation pipeline on its own data
timeline, as fast as the machine allows; outputs go to ``--out`` (MCAP of inputs/estimates/sent
frames/diagnostics, CSV of the decoded estimate frames). Several files or a folder use all cores,
one independent job per file. ``--to``: put the recorded frames back on a bus with their original
timing (like canplayer), for HIL.
"""

from __future__ import annotations

import argparse
import glob
import json
import logging
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

from brakesense.errors import ConfigError
from brakesense.io.bus import open_bus, parse_bus_spec, play_frames
from brakesense.io.foxglove_live import FoxgloveLive, parse_address
from brakesense.io.logs import formats_text, is_log, read_frames
from brakesense.progress import bar
from brakesense.replay.job import ReplayOptions, ReplaySummary, replay_file
from brakesense.replay.report import summary_markdown
from brakesense.service.config import load_config
from brakesense.service.frames import Frame

log = logging.getLogger("brakesense.replay")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "inputs", nargs="+", type=Path, help=f"log files ({formats_text()}) or folders of them"
    )
    p.add_argument(
        "--out", type=Path, default=Path("replay-out"), help="output folder (default ./replay-out)"
    )
    p.add_argument(
        "--report", type=Path, metavar="DIR", help="write PNG plots and a summary per file into DIR"
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument(
        "--config", default="c_class_can", help="service configuration (name or TOML path)"
    )
    p.add_argument("--no-mcap", action="store_true", help="do not write the replay MCAP")
    p.add_argument("--no-csv", action="store_true", help="do not write the estimates CSV")
    p.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="parallel files (default: all cores)"
    )
    p.add_argument(
        "--to", metavar="INTERFACE:CHANNEL", help="play the frames onto a bus in real time instead"
    )
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="playback speed factor with --to or --foxglove (default 1.0: real time)",
    )
    p.add_argument(
        "--foxglove",
        metavar="[HOST:]PORT",
        help="stream the estimates and inputs to Foxglove while replaying at --speed (one file; "
        "e.g. 8765; needs the foxglove extra)",
    )


def expand_inputs(inputs: list[Path], recursive: bool = False) -> list[Path]:
    """Files and folders (``recursive``: and their sub-folders; quoted globs such as
    ``logs/**/*.mcap``) -> the log files, in a stable order; anything else is one ConfigError naming
    it."""
    files: list[Path] = []
    for p in inputs:
        if recursive and not p.exists() and any(c in str(p) for c in "*?["):
            hits = [
                Path(h)
                for h in sorted(glob.glob(str(p), recursive=True))
                if is_log(h) and Path(h).is_file()
            ]
            if not hits:
                raise ConfigError(f"{p}: matches no log files ({formats_text()})")
            files += hits
        elif p.is_dir():
            found = sorted(
                f for f in (p.rglob("*") if recursive else p.iterdir()) if is_log(f) and f.is_file()
            )
            if not found:
                raise ConfigError(
                    f"{p}: no log files ({formats_text()}) in this folder"
                    + (" or below it" if recursive else "")
                )
            files += found
        elif p.is_file():
            if not is_log(p):
                raise ConfigError(
                    f"{p}: unknown log format '{p.suffix}'; use one of {formats_text()}"
                )
            files.append(p)
        else:
            raise ConfigError(f"{p}: no such file or folder")
    return files


def replay_many(
    files: list[Path], options: ReplayOptions, jobs: int, report_dir: Path | None = None
) -> list[ReplaySummary]:
    """One job per file, in a process pool when there are several; results in input order."""

    def opts(f: Path) -> ReplayOptions:
        if len(files) == 1:
            return options
        sub = f.name.replace(".", "_")  # run.log and run.mcap must not share a folder
        return replace(
            options,
            out_dir=str(Path(options.out_dir) / sub) if options.out_dir else None,
            report_dir=str(Path(options.report_dir) / sub) if options.report_dir else None,
        )

    if len(files) == 1 or jobs <= 1:
        results = [replay_file(str(f), opts(f)) for f in files]
    else:
        with ProcessPoolExecutor(max_workers=min(jobs, len(files))) as pool:
            futures = [
                pool.submit(replay_file, str(f), replace(opts(f), progress=False)) for f in files
            ]
            results = [fu.result() for fu in _progress(futures, options.progress)]
    if report_dir is not None:
        _reports(results, report_dir)
    return results


def _progress(futures, enabled: bool):
    if not enabled:
        return futures

    return bar(futures, unit="file", desc="replay")


def _reports(results: list[ReplaySummary], report_dir: Path) -> None:
    """One index of every file's summary beside the per-file report folders."""
    report_dir.mkdir(parents=True, exist_ok=True)
    index = ["# brakesense replay", ""] + [summary_markdown(s) for s in results]
    (report_dir / "index.md").write_text("\n".join(index))


def run(args: argparse.Namespace) -> int:
    files = expand_inputs(args.inputs)
    if args.to:
        return _play(files, args.to, args.speed)
    if args.jobs < 1:
        raise ConfigError("--jobs must be >= 1")

    cfg = load_config(args.config)  # a bad configuration is one clear error before any job starts
    if getattr(args, "foxglove", None):
        return _foxglove(files, args, cfg)
    for d in cfg.degradations:  # as serve says them
        log.warning("degraded: %s", d)
    options = ReplayOptions(
        config=args.config,
        out_dir=str(args.out),
        mcap=not args.no_mcap,
        csv=not args.no_csv,
        report_dir=str(args.report) if args.report else None,
        progress=True,
    )
    results = replay_many(files, options, args.jobs, args.report)
    total_frames = sum(r.frames_in for r in results)
    if args.json:
        print(
            json.dumps(
                {"files": [r.as_dict() for r in results], "frames_in": total_frames},
                indent=2,
                default=str,
            )
        )
    else:
        for r in results:
            if r.error:
                log.error("%s", r.error)
                continue
            state = " DAMAGED (read up to the damage)" if r.damaged else ""
            log.info(
                "%s: %d frames, %.1f s of data in %.2f s (%.0fx real time), %d frames out%s",
                Path(r.path).name,
                r.frames_in,
                r.data_s,
                r.wall_s,
                r.realtime_factor,
                r.frames_out,
                state,
            )
            for w in r.warnings:
                log.warning("%s: %s", Path(r.path).name, w)
            if r.accuracy and r.accuracy.get("wheels"):
                cells = ", ".join(
                    f"{w} {m.get('fx_corr', float('nan')):.3f}"
                    for w, m in r.accuracy["wheels"].items()
                )
                log.info("  brake-force correlation vs ground truth: %s", cells)
        for p in (o for r in results if not r.error for o in r.outputs):
            log.info("wrote %s", p)
        if len(results) > 1 and any(r.error for r in results):
            log.error(
                "%d of %d files gave nothing to estimate from",
                sum(1 for r in results if r.error),
                len(results),
            )
    return 1 if any(r.error for r in results) else 0


def _foxglove(files: list[Path], args, cfg) -> int:
    """One file through the same pipeline, paced at ``--speed`` and streamed live to Foxglove."""
    if len(files) != 1:
        raise ConfigError(f"--foxglove replays one file at a time (got {len(files)}); give one log")
    if args.speed <= 0:
        raise ConfigError(f"--speed {args.speed}: must be > 0")
    host, port = parse_address(args.foxglove)
    live = FoxgloveLive(host, port, every_ms=cfg.output.cycle_ms, tick_us=cfg.tick_ms * 1000)
    try:
        options = ReplayOptions(
            config=args.config,
            out_dir=str(args.out),
            mcap=not args.no_mcap,
            csv=not args.no_csv,
            progress=True,
        )
        r = replay_file(str(files[0]), options, live=live, speed=args.speed)
    finally:
        live.stop()
    if r.error:
        log.error("%s", r.error)
        return 1
    log.info("%s: %.1f s of data streamed to Foxglove at %gx", files[0].name, r.data_s, args.speed)
    return 0


def _play(files: list[Path], spec: str, speed: float) -> int:
    if speed <= 0:
        raise ConfigError(f"--speed {speed}: must be > 0")
    bus = open_bus(*parse_bus_spec(spec))
    try:
        for f in files:
            frames = [x for x in read_frames(f) if isinstance(x, Frame) and not x.is_error]
            log.info("%s: playing %d frames onto %s at %.2gx", f.name, len(frames), spec, speed)
            play_frames(frames, spec, realtime=True, speed=speed, bus=bus)
    finally:
        bus.shutdown()
    return 0
