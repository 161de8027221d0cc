"""Braking events and per-file figures of one replay, from what the car sends and what it measured.

A braking event is a run of ``BS_Mass`` frames with ``BrakeActive = 1`` (the estimator's own brake
detection, switch or pressure), gaps of less than :data:`MERGE_GAP_S` closed (one lost or flickering
frame does not split a stop in two). Everything an event says comes from the estimate frames of that
time (``BS_Mass``, ``BS_Mu``, ``BS_BrakeForce``: what a consumer on the car's bus sees) and from the
car's own measured speed and longitudinal acceleration, sampled every :data:`SAMPLE_US` from the
estimator's inputs. The same rows come from two places:

* :func:`braking_events` on a replay's decoded frames and samples (what ``brakesense fleet`` does in
  each task);
* :func:`events_from_recording` on the MCAP ``brakesense replay`` wrote (its ``/can/tx`` and
  ``/brakesense/inputs``), so the fleet's table can be checked against per-file replays.

Forces are brake forces: positive magnitudes of the DBC's (negative) ``Fx``; decelerations positive
when slowing. Ground-truth columns (``truth_*``) are filled where the log carries truth
(``brakesense simulate`` MCAPs) and null elsewhere.
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from brakesense.estimation.pipeline import Mode
from brakesense.evaluation.metrics import frame_series
from brakesense.io.mcap_log import read_truth
from brakesense.io.recorder import frame_from_json, iter_messages, read_inputs
from brakesense.service.config import INPUT_GROUPS, STALE_GROUP_NAMES, load_config
from brakesense.service.outputs import OutputDecoder, ServiceState
from brakesense.units import WHEELS

MERGE_GAP_S = 0.1  # BrakeActive dropouts shorter than this belong to the same event
SAMPLE_US = 10_000  # the measured speed and acceleration, one sample per 10 ms of data
# data time beyond this (2001-09-09) is a wall-clock time stamp (candump -t a, python-can)
EPOCH_MIN_US = 10**15
assert len(STALE_GROUP_NAMES) == len(INPUT_GROUPS)


@dataclass
class Samples:
    """The car's measured speed and longitudinal acceleration, one row per :data:`SAMPLE_US` of
    data."""

    t_us: np.ndarray  # [N] int64
    vx_mps: np.ndarray  # [N]
    ax_mps2: np.ndarray  # [N] > 0 forward


class SampleCollector:
    """A tick sink (``ServiceCore(tick_sink=...)``) that keeps one tick of each :data:`SAMPLE_US` of
    data (``tick_us``: the service's tick)."""

    def __init__(self, tick_us: int = 1000) -> None:
        self.tick_us = tick_us
        self.t_us: list[int] = []
        self.vx: list[float] = []
        self.ax: list[float] = []

    def __call__(self, t_us: int, s, _e) -> None:
        if t_us % SAMPLE_US < self.tick_us:  # one tick of each 10 ms
            self.t_us.append(t_us)
            self.vx.append(s.vx_mps)
            self.ax.append(s.ax_mps2)

    def samples(self) -> Samples:
        return Samples(
            np.asarray(self.t_us, np.int64), np.asarray(self.vx, float), np.asarray(self.ax, float)
        )


def _spans(t_us: np.ndarray, active: np.ndarray) -> list[tuple[int, int]]:
    """[first, last] frame times of each run of ``active`` frames, runs closer than MERGE_GAP_S
    merged."""
    out: list[list[int]] = []
    for t, a in zip(t_us.tolist(), active.tolist(), strict=True):
        if not a:
            continue
        if out and t - out[-1][1] <= MERGE_GAP_S * 1e6:
            out[-1][1] = t
        else:
            out.append([t, t])
    return [(a, b) for a, b in out]


def _r(x: float, nd: int = 4) -> float | None:
    """JSON/Parquet-friendly: None for NaN, rounded (the frames carry no more resolution than
    this)."""
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def _mean(x: np.ndarray) -> float:
    return float(x.mean()) if len(x) else math.nan


def _max(x: np.ndarray) -> float:
    return float(x.max()) if len(x) else math.nan


def wall_time(t_us: int) -> _dt.datetime | None:
    """The UTC time of a data time stamp, when the log's clock is the wall clock (else None)."""
    if t_us < EPOCH_MIN_US:
        return None
    return _dt.datetime.fromtimestamp(t_us * 1e-6, tz=_dt.UTC)


def braking_events(decoded: Sequence, samples: Samples, truth=None) -> list[dict]:
    """One row per braking event (module doc) of a replay's decoded estimate frames and measured
    samples; ``truth``: a :class:`~brakesense.io.mcap_log.TruthRun` for the ``truth_*``
    columns."""
    tm, mass = frame_series(
        decoded, "BS_Mass", ("BrakeActive", "Mode", "Mass", "MassValid", "MassNominal", "V0")
    )
    tf, fx = frame_series(
        decoded, "BS_BrakeForce", [f"Fx_{w}" for w in WHEELS] + [f"FxValid_{w}" for w in WHEELS]
    )
    tu, mu = frame_series(
        decoded, "BS_Mu", [f"Mu_{w}" for w in WHEELS] + [f"MuValid_{w}" for w in WHEELS]
    )
    rows = []
    for n, (t0, t1) in enumerate(_spans(tm, mass["BrakeActive"] > 0.5)):
        row: dict = {
            "event": n,
            "t_start_s": round(t0 * 1e-6, 6),
            "t_end_s": round(t1 * 1e-6, 6),
            "wall_start": wall_time(t0),
            "duration_s": round((t1 - t0) * 1e-6, 6),
        }
        im = (tm >= t0) & (tm <= t1)
        v0 = mass["V0"][im]
        v0 = v0[np.isfinite(v0) & (v0 > 0)]
        ks = (samples.t_us >= t0) & (samples.t_us <= t1)
        vx = samples.vx_mps[ks]
        row["v0_kmh"] = _r(v0[0] if len(v0) else (vx[0] * 3.6 if len(vx) else math.nan), 2)
        row["v_end_kmh"] = _r(vx[-1] * 3.6 if len(vx) else math.nan, 2)
        decel = -samples.ax_mps2[ks]
        decel = decel[np.isfinite(decel)]
        row["decel_peak_mps2"], row["decel_mean_mps2"] = _r(_max(decel), 3), _r(_mean(decel), 3)
        last = np.flatnonzero(im)[-1]
        m_kg = mass["Mass"][last]
        row["mass_kg"] = _r(m_kg, 1)
        measured = mass["MassValid"][last] > 0.5 and not mass["MassNominal"][last] > 0.5
        row["mass_source"] = "measured" if measured else "nominal"
        row["modes"] = sorted({Mode(int(m)).name for m in mass["Mode"][im] if math.isfinite(m)})
        jf = (tf >= t0) & (tf <= t1)
        force_total = np.zeros(int(jf.sum()))
        all_valid = np.ones(int(jf.sum()), bool)
        for w in WHEELS:
            f = -fx[f"Fx_{w}"][jf]
            ok = (fx[f"FxValid_{w}"][jf] > 0.5) & np.isfinite(f)
            row[f"fx_peak_N_{w}"] = _r(_max(f[ok]), 1)
            row[f"fx_mean_N_{w}"] = _r(_mean(f[ok]), 1)
            row[f"fx_valid_share_{w}"] = _r(_mean(ok.astype(float)), 4)
            force_total += np.where(ok, f, 0.0)
            all_valid &= ok
        # what the estimated forces imply for the deceleration (next to the measured one: a car
        # braking harder or softer than the estimator expects shows as a gap between the two)
        implied = force_total[all_valid] / m_kg if math.isfinite(m_kg) and m_kg > 0 else np.empty(0)
        row["decel_from_fx_mean_mps2"] = _r(_mean(implied), 3)
        ju = (tu >= t0) & (tu <= t1)
        for w in WHEELS:
            m = mu[f"Mu_{w}"][ju]
            ok = (mu[f"MuValid_{w}"][ju] > 0.5) & np.isfinite(m)
            row[f"mu_mean_{w}"] = _r(_mean(m[ok]), 4)
            row[f"mu_valid_share_{w}"] = _r(_mean(ok.astype(float)), 4)
        row.update(_truth_columns(truth, tf[jf], t0, t1))
        rows.append(row)
    return rows


TRUTH_COLUMNS = (
    "truth_mass_kg",
    *(f"truth_fx_peak_N_{w}" for w in WHEELS),
    *(f"truth_fx_mean_N_{w}" for w in WHEELS),
    *(f"truth_mu_mean_{w}" for w in WHEELS),
)


def _truth_columns(truth, t_frames: np.ndarray, t0: int, t1: int) -> dict:
    """The truth over the event, sampled at the brake-force frames' instants (as the estimates
    are)."""
    out: dict = dict.fromkeys(TRUTH_COLUMNS)
    if truth is None or truth.n < 2:
        return out
    dt = float(truth.t_s[1] - truth.t_s[0])
    t = t_frames if len(t_frames) else np.array([t0, t1], np.int64)
    inside = (t * 1e-6 >= truth.t_s[0] - 0.5 * dt) & (t * 1e-6 <= truth.t_s[-1] + 0.5 * dt)
    if not inside.any():
        return out
    k = np.clip(np.round((t[inside] * 1e-6 - truth.t_s[0]) / dt).astype(int), 0, truth.n - 1)
    out["truth_mass_kg"] = _r(float(truth.truth["mass_kg"][k[-1]]), 1)
    for i, w in enumerate(WHEELS):
        f = -truth.truth["fx_N"][k, i]
        out[f"truth_fx_peak_N_{w}"] = _r(_max(f), 1)
        out[f"truth_fx_mean_N_{w}"] = _r(_mean(f), 1)
        out[f"truth_mu_mean_{w}"] = _r(_mean(truth.truth["mu"][k, i]), 4)
    return out


def status_figures(decoded: Sequence) -> dict:
    """Per file, from ``BS_Status``: the share of status cycles in each service state and with each
    input group stale."""
    _t, st = frame_series(decoded, "BS_Status", ("ServiceState", "InputStale"))
    n = len(st["ServiceState"])
    out: dict = {"status_frames": n}
    for s in ServiceState:
        out[f"state_share_{s.name.lower()}"] = _r(
            float(np.mean(st["ServiceState"] == s)) if n else math.nan, 4
        )
    stale = np.nan_to_num(st["InputStale"]).astype(np.int64)
    for bit, name in enumerate(STALE_GROUP_NAMES):
        out[f"stale_share_{name}"] = _r(float(np.mean((stale >> bit) & 1)) if n else math.nan, 4)
    return out


def events_from_recording(
    replay_mcap: str | Path, config: str = "c_class_can", source: str | Path | None = None
) -> list[dict]:
    """The braking events of an MCAP written by ``brakesense replay`` (its sent frames and recorded
    inputs), with the ``config`` it was replayed with; ``source``: the replayed log, for its ground
    truth if it has one."""
    cfg = load_config(config)
    dec = OutputDecoder(cfg)
    decoded = [
        d
        for d in (
            dec.decode(frame_from_json(doc))
            for _topic, _t, doc in iter_messages(replay_mcap, {"/can/tx"})
        )
        if d is not None
    ]
    rec = read_inputs(replay_mcap, cfg.tick_ms)
    t_us = np.round(rec.t_s * 1e6).astype(np.int64)
    keep = t_us % SAMPLE_US < int(round(cfg.tick_ms * 1000))
    samples = Samples(t_us[keep], rec.samples["vx_mps"][keep], rec.samples["ax_mps2"][keep])
    truth = (
        read_truth(Path(source))
        if source is not None and Path(source).suffix.lower() == ".mcap"
        else None
    )
    return braking_events(decoded, samples, truth)
