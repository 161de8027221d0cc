"""One replay job: a log file in, the service's estimates out, on the data's own timeline.

:func:`replay_file` is a pure function of its (picklable) arguments and returns a plain summary, so
a process pool runs many files at once today and a distributed engine could run it tomorrow. It
drives the very same
:class:`~brakesense.service.core.ServiceCore` as ``brakesense serve``, so replaying the MCAP the
service recorded gives exactly the frames the service sent.
"""

from __future__ import annotations

import csv
import itertools
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Generator, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from brakesense.evaluation.metrics import score_frames
from brakesense.io.logs import expected_items, formats_text, read_frames
from brakesense.io.mcap_log import read_truth
from brakesense.io.read_report import ReadReport
from brakesense.io.recorder import SyncRecorder, dbc_attachments
from brakesense.progress import bar
from brakesense.replay.events import SampleCollector, braking_events, status_figures
from brakesense.replay.report import write_report
from brakesense.service.codec import EXT_FLAG
from brakesense.service.config import load_config
from brakesense.service.core import MAX_GAP_S, ServiceCore
from brakesense.service.frames import Frame
from brakesense.service.outputs import OutputDecoder
from brakesense.units import WHEELS

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplayOptions:
    config: str = "c_class_can"  # service configuration (vehicle, DBC, signal mapping, output IDs)
    out_dir: str | None = None  # where outputs go (one sub-folder per input file when several)
    mcap: bool = True  # write an MCAP of inputs, estimates, sent frames and diagnostics
    csv: bool = True  # write a CSV of the decoded estimate frames
    # write PNG plots and a summary here (with ground truth: the accuracy table)
    report_dir: str | None = None
    progress: bool = False
    # derive the braking events and the status figures (brakesense.replay.events)
    events: bool = False


@dataclass
class ReplaySummary:
    path: str
    frames_in: int = 0
    skipped: int = 0
    damaged: bool = False
    problems: list[str] = field(default_factory=list)
    data_s: float = 0.0
    # the first frame's data time (the log's own clock: epoch on candump -t a)
    t_first_us: int | None = None
    wall_s: float = 0.0
    realtime_factor: float = 0.0
    frames_out: int = 0
    estimates: dict = field(default_factory=dict)
    accuracy: dict | None = None
    outputs: list[str] = field(default_factory=list)
    diagnostics: dict = field(default_factory=dict)
    # the file gave nothing to estimate from (one line naming the problem and the fix)
    error: str | None = None
    # estimated, but the user must know this (one line each)
    warnings: list[str] = field(default_factory=list)
    # with ReplayOptions.events: one row per braking event
    events: list[dict] = field(default_factory=list)
    # with ReplayOptions.events: state and stale shares (BS_Status)
    status: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def replay_file(
    path: str, options: ReplayOptions = ReplayOptions(), live=None, speed: float | None = None
) -> ReplaySummary:
    """Replay one file through the service core; never raises for a damaged file (see the summary).
    ``live``: a
    :class:`~brakesense.io.foxglove_live.FoxgloveLive` fed the ticks, the frames paced to data
    time at ``speed`` (x real time)."""
    src = Path(path)
    summary = ReplaySummary(str(src))
    out_dir = Path(options.out_dir) if options.out_dir else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    cfg = load_config(options.config)
    recorder = None
    if out_dir is not None and options.mcap:
        mcap_path = out_dir / f"{src.stem}.replay.mcap"
        recorder = _open_recorder(mcap_path, src, options.config, cfg)
        summary.outputs.append(str(mcap_path))
    seen, sample = _input_sampler(cfg.tick_ms * 1000)
    collector = SampleCollector(cfg.tick_ms * 1000) if options.events else None
    sinks = [
        f for f in (sample if options.report_dir is not None else None, collector) if f is not None
    ]
    core = ServiceCore(cfg, recorder=recorder, tick_sink=_fan_out(sinks))
    out: list = []
    report = ReadReport(src)
    t_first, t_last, summary.wall_s = _read_through(
        core, src, report, out, recorder, options.progress, live, speed
    )
    _read_figures(summary, report, t_first, t_last)
    summary.frames_out = len(out)
    summary.diagnostics = core.diagnostics()
    _verdict(summary, core, cfg, report, src)
    if summary.error:  # nothing estimated: no output file that looks like a result
        for p in summary.outputs:
            Path(p).unlink(missing_ok=True)
        summary.outputs = []
        return summary
    decoded = _decode(out, cfg)
    summary.estimates = _estimate_summary(decoded)
    truth = _score(summary, decoded, src)
    if collector is not None:
        summary.events = braking_events(decoded, collector.samples(), truth)
        summary.status = status_figures(decoded)
    if out_dir is not None and options.csv:
        csv_path = out_dir / f"{src.stem}.estimates.csv"
        _write_csv(decoded, csv_path)
        summary.outputs.append(str(csv_path))
    if options.report_dir is not None:
        summary.outputs += _write_report(decoded, summary, truth, Path(options.report_dir), seen)
    return summary


def _open_recorder(mcap_path: Path, src: Path, config: str, cfg):
    """The replay's MCAP: inputs, estimates, sent frames and diagnostics, as ``serve`` records
    them."""
    return SyncRecorder(
        mcap_path,
        {"source": str(src), "config": config, "tool": "brakesense replay"},
        attachments=dbc_attachments(cfg),
    )


def _input_sampler(tick_us: int) -> tuple[dict[str, list], Callable[[int, Any, Any], None]]:
    """A tick sink keeping the log's own speed and pressure every 10 ms for the report, and the
    lists it fills."""
    seen: dict[str, list] = {"t_s": [], "vx_mps": [], "p_Pa": []}

    def sample(t_us: int, s, _e) -> None:
        if t_us % 10_000 < tick_us:
            seen["t_s"].append(t_us * 1e-6)
            seen["vx_mps"].append(s.vx_mps)
            seen["p_Pa"].append(s.brake_pressure_Pa)

    return seen, sample


def _read_through(
    core, src: Path, report: ReadReport, out: list, recorder, progress: bool, live, speed
) -> tuple[int | None, int | None, float]:
    """Every frame of ``src`` through ``core`` (see :func:`_feed`), paced to data time for
    ``live``; the file, the progress bar and the recording are closed after, also after an error.
    Returns the first and last frame's data time and the wall time the reading took [s]."""
    frames = reader = read_frames(src, report)
    if live is not None:
        live.attach(core)  # (the report's sampler, if any, gives way to it)
        frames = _paced(frames, speed or 1.0)
    items = _progress(frames, progress, src.name, expected_items(src) if progress else None)
    # timed from here: estimating the progress bar's total is no part of the replay
    wall0 = time.perf_counter()
    try:
        t_first, t_last = _feed(core, items, out, recorder)
    finally:
        if items is not frames:
            items.close()  # the progress bar (it does not close what it wraps)
        frames.close()
        reader.close()  # the reader's generator: its file is closed now, also after an error
        if recorder is not None:
            recorder.close()
    return t_first, t_last, round(time.perf_counter() - wall0, 3)


def _read_figures(
    summary: ReplaySummary, report: ReadReport, t_first: int | None, t_last: int | None
) -> None:
    """What was read, how much data time it spans and how fast (``summary.wall_s`` set before)."""
    summary.frames_in, summary.skipped, summary.damaged = (
        report.frames,
        report.skipped,
        report.damaged,
    )
    summary.problems = report.problems[:10]
    summary.data_s = round((t_last - t_first) * 1e-6, 3) if t_first is not None else 0.0
    summary.t_first_us = t_first
    summary.realtime_factor = (
        round(summary.data_s / summary.wall_s, 1) if summary.wall_s > 0 else 0.0
    )


def _score(summary: ReplaySummary, decoded: list, src: Path):
    """The accuracy against the file's ground truth (an MCAP from ``simulate``), with a warning
    where the truth covers only part of the estimates; returns the truth (None: the file has
    none)."""
    if src.suffix.lower() != ".mcap":
        return None

    truth = read_truth(src)
    if truth is None:
        return None

    acc = summary.accuracy = score_frames(decoded, truth)
    cov = acc.get("truth_coverage")
    if cov is not None and cov < 0.99:
        summary.warnings.append(
            f"the ground truth covers {100 * cov:.0f} % of the estimates' time "
            f"({acc['truth_s']:.1f} s of "
            f"{acc['estimates_s']:.1f} s): the accuracy is scored on the covered part only"
        )
    return truth


def _write_report(
    decoded: list, summary: ReplaySummary, truth, report_dir: Path, seen: dict[str, list]
) -> list[str]:
    """The plots and the summary files (:func:`brakesense.replay.report.write_report`); returns
    their paths."""
    inputs = {k: np.asarray(v, dtype=float) for k, v in seen.items()}
    return write_report(decoded, summary, truth, report_dir, inputs)


def _fan_out(sinks: list):
    """One tick sink calling each of ``sinks`` (None without any: the core then calls nothing per
    tick)."""
    if len(sinks) <= 1:
        return sinks[0] if sinks else None

    def sink(t_us: int, s, e) -> None:
        for f in sinks:
            f(t_us, s, e)

    return sink


def _verdict(summary: ReplaySummary, core, cfg, report: ReadReport, src: Path) -> None:
    """Whether the file gave the estimator anything (else ``summary.error``), and what a user must
    be told."""
    agg = core.agg
    dec = agg.decoder
    if report.frames == 0:
        why = (
            f"nothing readable in it: not a log ({formats_text()}), or damaged from the start"
            if report.damaged or report.skipped
            else "it is empty"
        )
        summary.error = f"{src.name}: no CAN frames ({why}); check the file"
        return
    keys = {name: dec.by_name[spec.message] for name, spec in cfg.inputs.items()}
    errs = dec.errors
    bad = errs["dlc"] + errs["range"] + errs["nan"] + errs["fd"] + errs["e2e"]
    kinds = ", ".join(f"{k} {errs[k]}" for k in ("range", "nan", "dlc", "fd", "e2e") if errs[k])
    if dec.decoded == 0 and bad:
        summary.error = (
            f"{src.name}: every one of its {bad} input frames was dropped as bad ({kinds}): check "
            f"the DBC's signal ranges, the configuration's [inputs] range / check_range and [e2e]"
        )
        return
    if dec.decoded == 0:
        wanted = sorted({(mc.frame_id, mc.name) for mc in keys.values()})
        seen = _ids_in(src)
        summary.error = (
            f"{src.name}: none of its {report.frames} frames match the inputs of configuration "
            f"{cfg.source} (it reads {', '.join(f'{n} {i:#x}' for i, n in wanted)}; the file has "
            f"{len(seen)} other ID(s)"
            + (f", e.g. {', '.join(f'{i:#x}' for i in seen[:6])}" if seen else "")
            + "); replay it with the "
            "configuration of the car that recorded it: --config FILE (see `brakesense calibrate`)"
        )
        return
    never = [
        f"{name} ({mc.name})"
        for name, mc in keys.items()
        if (mc.frame_id | (EXT_FLAG if mc.is_extended else 0)) not in agg.ever_rx
    ]
    if never:
        summary.warnings.append(
            "inputs never received: " + ", ".join(never) + ": their estimates are invalid "
            "throughout (check the configuration's [inputs] against the log)"
        )
    if bad > 0.05 * (bad + dec.decoded):
        summary.warnings.append(
            f"{bad} of {bad + dec.decoded} input frames dropped as bad ({kinds}): check the DBC's "
            f"signal ranges, the configuration's [inputs] range / check_range and [e2e]"
        )
    # damage: the reader has said where it starts and how much was read (one warning, printable)


def _ids_in(src: Path) -> list[int]:
    """The CAN IDs of a file, most frequent first (read again: only when nothing in it matched)."""
    counts: Counter = Counter()
    frames = read_frames(src)
    try:
        for f in frames:
            if isinstance(f, Frame) and not f.is_error:
                counts[f.can_id] += 1
    finally:
        frames.close()
    return [i for i, _ in counts.most_common()]


def _feed(core, items: Iterable, out: list, recorder) -> tuple[int | None, int | None]:
    """Every item through the core, output frames appended to ``out`` (and recorded, as the live
    loop records what it sends); returns the first and last item's data time. The loops carry no
    per-item bookkeeping beyond that: at full bus load they run 6000 times per second of data."""
    items = iter(items)
    first = next(items, None)
    if first is None:
        return None, None
    process = core.process
    last = first
    if recorder is None:
        process(first, out)
        for last in items:
            process(last, out)
        return first.t_us, last.t_us
    put = recorder.put
    for last in itertools.chain((first,), items):
        n = len(out)
        process(last, out)
        if len(out) > n:
            for f in out[n:]:
                put(("tx", f))
    return first.t_us, last.t_us


def _paced(items, speed: float):
    """``items`` no faster than their data time at ``speed`` x real time (a viewer follows it
    live)."""
    t0 = first = last = None
    for x in items:
        # a jump in the log: start again
        if first is None or x.t_us < last or x.t_us - last > MAX_GAP_S * 1e6:
            first, t0 = x.t_us, time.monotonic()
        last = x.t_us
        wait = (x.t_us - first) * 1e-6 / speed - (time.monotonic() - t0)
        if wait > 0:
            time.sleep(wait)
        yield x


def _progress(items: Generator, enabled: bool, name: str, total: int | None = None):
    """``items`` with progress when enabled (a bar on a terminal, plain lines elsewhere, with the
    share done and the time left where ``total`` is known); either way iterable and with
    ``close()``."""
    if enabled:
        return bar(items, total=total, unit="frame", desc=name)
    return items


def _decode(frames: list, cfg) -> list:
    dec = OutputDecoder(cfg)
    return [d for d in (dec.decode(f) for f in frames) if d is not None]


_CSV_SIGNALS = {
    "BS_Mass": ("Mode", "Mass", "MassValid", "BrakeActive"),
    "BS_Mu": tuple(f"Mu_{w}" for w in WHEELS) + tuple(f"MuValid_{w}" for w in WHEELS) + ("MuAge",),
    "BS_BrakeForce": tuple(f"Fx_{w}" for w in WHEELS) + tuple(f"FxValid_{w}" for w in WHEELS),
}


def _write_csv(decoded: list, path: Path) -> None:
    """One row per output cycle: the estimate frames of that cycle side by side (SI units as in the
    DBC)."""
    rows: dict[int, dict] = {}
    for d in decoded:
        keys = _CSV_SIGNALS.get(d.name)
        if keys is None:
            continue
        row = rows.setdefault(d.t_us, {"t_s": d.t_us * 1e-6})
        for k in keys:
            row[k] = d.values.get(k, math.nan)
        row[f"{d.name}_crc_ok"] = int(d.crc_ok)
    header = (
        ["t_s"]
        + [k for keys in _CSV_SIGNALS.values() for k in keys]
        + [f"{n}_crc_ok" for n in _CSV_SIGNALS]
    )
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=header, restval="")
        w.writeheader()
        for t in sorted(rows):
            # the time to the frames' microsecond (6 significant digits lost it past 1000 s and for
            # epoch stamps)
            w.writerow(
                {
                    k: (f"{v:.6f}" if k == "t_s" else f"{v:.6g}" if isinstance(v, float) else v)
                    for k, v in rows[t].items()
                }
            )


def _estimate_summary(decoded: list) -> dict:
    """Last valid mass, and per wheel the mean/min/max of valid mu and the peak braking force."""
    out: dict = {"output_frames": len(decoded), "crc_errors": sum(not d.crc_ok for d in decoded)}
    mass = [
        d.values["Mass"] for d in decoded if d.name == "BS_Mass" and d.values.get("MassValid") == 1
    ]
    out["mass_kg"] = round(mass[-1], 1) if mass else None
    for w in WHEELS:
        mu = [
            d.values[f"Mu_{w}"]
            for d in decoded
            if d.name == "BS_Mu"
            and d.values.get(f"MuValid_{w}") == 1
            and math.isfinite(d.values[f"Mu_{w}"])
        ]
        fx = [
            d.values[f"Fx_{w}"]
            for d in decoded
            if d.name == "BS_BrakeForce" and math.isfinite(d.values[f"Fx_{w}"])
        ]
        out[w] = {
            "mu_mean": round(sum(mu) / len(mu), 3) if mu else None,
            "mu_min": round(min(mu), 3) if mu else None,
            "mu_max": round(max(mu), 3) if mu else None,
            "fx_peak_N": round(min(fx), 1) if fx else None,
        }
    return out
