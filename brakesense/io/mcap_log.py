"""Frames and ground truth from MCAP files (``brakesense serve`` recordings, ``brakesense simulate``
output).

Read with mcap's stream reader, which needs no summary section: a file whose writer was killed is
read up to its last complete record, and the report says it was damaged.
"""

from __future__ import annotations

import json
import logging
import re
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from brakesense.io.read_report import ReadReport
from brakesense.io.recorder import FRAME_KEYS, FRAME_TEXT, McapFile, frame_from_json, frame_text
from brakesense.io.records_pb import decode_frame
from brakesense.service.frames import Advance, Frame

log = logging.getLogger(__name__)

FRAME_TOPIC = "/can/rx"
TIME_TOPIC = "/brakesense/time"
TRUTH_TOPIC = "/sim/truth"
SENSOR_TOPIC = "/sim/sensors"
# A /can/rx message exactly as brakesense writes it (recorder.FRAME_TEXT, json.dumps' layout): read
# with one match instead of json.loads, which costs as much as the rest of reading a frame. Anything
# else (another writer's layout, extra keys, escapes) goes through json.loads as before; the match
# accepts only what json.loads reads as the same values (JSON integers without leading zeros, the
# literals true/false).
_INT = r"(-?(?:0|[1-9][0-9]*))"
_BOOL = r"(true|false)"
_VALUE = {
    "t_us": _INT,
    "id": _INT,
    "ext": _BOOL,
    "rtr": _BOOL,
    "err": _BOOL,
    "fd": _BOOL,
    "dlc": _INT,
    "data": r"([0-9a-f]*)",
}


def _frame_pattern() -> re.Pattern:
    parts = FRAME_TEXT.split("%s")
    # the reader unpacks by position
    if len(parts) != len(FRAME_KEYS) + 1 or tuple(_VALUE) != FRAME_KEYS:
        raise RuntimeError("recorder.FRAME_TEXT and the frame reader's pattern disagree")
    text = re.escape(parts[0]) + "".join(
        _VALUE[k] + re.escape(p) for k, p in zip(FRAME_KEYS, parts[1:])
    )
    return re.compile(text.encode())


_FRAME_DOC = _frame_pattern()


def iter_records(path: Path, report, encodings: bool = False) -> Iterator[tuple]:
    """(topic, log_time_ns, data) of every complete message, in file order; ``encodings``: (topic,
    log_time_ns, data, the channel's message encoding)."""
    channels: dict[int, tuple[str, str]] = {}
    with path.open("rb") as fh:
        try:
            for rec in StreamReader(fh, record_size_limit=None).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = (rec.topic, rec.message_encoding)
                elif isinstance(rec, Message):
                    topic, enc = channels.get(rec.channel_id, ("?", ""))
                    if encodings:
                        yield topic, rec.log_time, rec.data, enc
                    else:
                        yield topic, rec.log_time, rec.data
        except Exception as exc:  # the mcap reader raises several types on a cut or corrupt file
            report.damaged = True
            report.note(f"at byte {fh.tell()}: {type(exc).__name__}: {exc}")


def read_mcap_frames(path: Path, report) -> Iterator[Frame | Advance]:
    """The input the service saw: received frames and data-time advances (bus silence)."""
    plain = _FRAME_DOC.fullmatch
    for topic, _t, data, enc in iter_records(path, report, encodings=True):
        if topic not in (FRAME_TOPIC, TIME_TOPIC):
            continue
        if enc == "protobuf":  # a protobuf CanFrame (records_pb)
            try:
                f = decode_frame(data)
            except (ValueError, struct.error) as exc:
                report.skipped += 1
                report.note(f"unreadable {topic} message: {exc}")
                continue
            report.frames += 1
            yield f
            continue
        m = plain(data) if topic == FRAME_TOPIC else None
        # an odd number of hex digits: json's path reports it
        if m is not None and not len(m[8]) & 1:
            report.frames += 1
            t_us, can_id, ext, rtr, err, fd, _dlc, hexdata = m.groups()
            # FD kept: live, an FD frame on a classic ID is dropped
            yield Frame(
                int(t_us),
                int(can_id),
                bytes.fromhex(hexdata.decode()),
                ext == b"true",
                rtr == b"true",
                err == b"true",
                fd == b"true",
            )
            continue
        try:
            d = json.loads(data)
            if topic == FRAME_TOPIC:
                report.frames += 1
                yield frame_from_json(d)
            else:
                yield Advance(int(d["t_us"]))
        except (ValueError, KeyError, TypeError) as exc:
            report.skipped += 1
            report.note(f"unreadable {topic} message: {exc}")


class TruthRun:
    """Ground truth a ``simulate`` MCAP carries, shaped like a simulated run (``t_s``, ``truth``,
    ``sensors``)."""

    def __init__(
        self, t_s: np.ndarray, truth: dict[str, np.ndarray], sensors: dict[str, np.ndarray]
    ) -> None:
        self.t_s, self.truth, self.sensors = t_s, truth, sensors

    @property
    def n(self) -> int:
        return len(self.t_s)


def read_truth(path: Path, run: int = 0) -> TruthRun | None:
    """Ground truth (and sensors) of run ``run`` of a ``simulate`` MCAP; None if the file has
    none."""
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

    def arr(d):
        return {k: np.asarray(v[:n], dtype=float) for k, v in d.items() if k not in ("run", "t_s")}

    return TruthRun(np.asarray(truth["t_s"][:n], dtype=float), arr(truth), arr(sensors))


class McapFrameWriter:
    """The MCAP writer of frame logs: frames on ``/can/rx`` / ``/can/tx`` as the service records
    them (the recorder's file, so ``replay`` reads it like a recording), plus any JSON channels a
    caller adds (``simulate``'s truth and sensors)."""

    def __init__(
        self, path: str | Path, metadata: dict | None = None, attachments: tuple = ()
    ) -> None:
        self._file = McapFile(Path(path), 64 * 1024, dict(metadata or {}), attachments=attachments)

    def write(self, frame: Frame, rx: bool = True) -> None:
        self._file.write_text("rx" if rx else "tx", frame.t_us, frame_text(frame))

    def add_json_channel(self, topic: str, schema: dict) -> int:
        """A JSON channel with its JSON schema; returns the id for :meth:`write_json`."""
        w = self._file.writer
        sid = w.register_schema(
            name=schema.get("title", topic), encoding="jsonschema", data=json.dumps(schema).encode()
        )
        return w.register_channel(topic=topic, message_encoding="json", schema_id=sid)

    def write_json(self, channel_id: int, t_ns: int, doc: dict) -> None:
        self._file.writer.add_message(
            channel_id, log_time=t_ns, publish_time=t_ns, data=json.dumps(doc).encode()
        )

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._file.writer.add_metadata(name, data)

    def close(self) -> None:
        self._file.close()
