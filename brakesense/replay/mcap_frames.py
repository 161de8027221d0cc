"""Frames and ground truth from MCAP files (``brakesense serve`` recordings, ``brakesense simulate`` output).

Read with mcap's stream reader, which needs no summary section: a file whose writer was killed is read up
to its last complete record, and the report says it was damaged.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from brakesense.service.frames import Advance, Frame

log = logging.getLogger(__name__)

FRAME_TOPIC = "/can/rx"
TIME_TOPIC = "/brakesense/time"
TRUTH_TOPIC = "/sim/truth"
SENSOR_TOPIC = "/sim/sensors"


def iter_records(path: Path, report) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, data) of every complete message, in file order."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    with path.open("rb") as fh:
        try:
            for rec in StreamReader(fh, record_size_limit=None).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    yield channels.get(rec.channel_id, "?"), rec.log_time, rec.data
        except Exception as exc:  # the mcap reader raises several types on a cut or corrupt file
            report.damaged = True
            report.note(f"at byte {fh.tell()}: {type(exc).__name__}: {exc}")


def read_mcap_frames(path: Path, report) -> Iterator[Frame | Advance]:
    """The input the service saw: received frames and data-time advances (bus silence)."""
    for topic, _t, data in iter_records(path, report):
        if topic not in (FRAME_TOPIC, TIME_TOPIC):
            continue
        try:
            d = json.loads(data)
            if topic == FRAME_TOPIC:
                report.frames += 1
                yield Frame(int(d["t_us"]), int(d["id"]), bytes.fromhex(d["data"]), bool(d["ext"]), bool(d["rtr"]),
                            bool(d["err"]))
            else:
                yield Advance(int(d["t_us"]))
        except (ValueError, KeyError, TypeError) as exc:
            report.skipped += 1
            report.note(f"unreadable {topic} message: {exc}")


class TruthRun:
    """Ground truth a ``simulate`` MCAP carries, shaped like a simulated run (``t_s``, ``truth``, ``sensors``)."""

    def __init__(self, t_s: np.ndarray, truth: dict[str, np.ndarray], sensors: dict[str, np.ndarray]) -> None:
        self.t_s, self.truth, self.sensors = t_s, truth, sensors

    @property
    def n(self) -> int:
        return len(self.t_s)


def read_truth(path: Path, run: int = 0) -> TruthRun | None:
    """Ground truth (and sensors) of run ``run`` of a ``simulate`` MCAP; None if the file has none."""
    from brakesense.replay.readers import ReadReport

    report = ReadReport(path)
    cols: dict[str, dict[str, list]] = {TRUTH_TOPIC: {}, SENSOR_TOPIC: {}}
    for topic, _t, data in iter_records(path, report):
        if topic not in cols:
            continue
        d = json.loads(data)
        if d.get("run", 0) != run:
            continue
        for k, v in d.items():
            cols[topic].setdefault(k, []).append(v)
    truth, sensors = cols[TRUTH_TOPIC], cols[SENSOR_TOPIC]
    if not truth.get("t_s"):
        return None
    n = min(len(truth["t_s"]), len(sensors.get("t_s", truth["t_s"])))
    arr = lambda d: {k: np.asarray(v[:n], dtype=float) for k, v in d.items() if k not in ("run", "t_s")}  # noqa: E731
    return TruthRun(np.asarray(truth["t_s"][:n], dtype=float), arr(truth), arr(sensors))
