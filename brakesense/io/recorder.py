"""MCAP recorder in a background thread: raw frames, decoded inputs, estimates, loop diagnostics.

The loop hands plain tuples to :meth:`McapRecorder.put` (a ``deque.append``: no formatting, no I/O,
no lock on the tick path); the recorder thread encodes them (frames, inputs and estimates as compact
protobuf messages, :mod:`.records_pb`, the default; ``[record] encoding = "json"``: JSON text;
diagnostics, health and events always JSON: every channel one Foxglove opens and plots) and writes
them with zstd/lz4-compressed chunks of ``chunk_kib`` (64 KiB by default). Every ``flush_ms`` (100
ms) the open chunk is closed and flushed to the OS, so a killed process loses at most about that
much: the file then lacks its summary, but the stream reader (and
:func:`brakesense.io.logs.read_frames`) recovers every complete chunk. Files rotate by size and
age; :meth:`stop` drains the queue and finishes the file (summary, index) cleanly. When the queue is
full, records are dropped and counted (``dropped``; status frame ``RecorderState = DROPPING``): the
loop never waits for the disk.

Write errors never stop the service. A directory that cannot be created or written at start, a full
disk (``ENOSPC``) or an I/O error while writing: the recorder logs it once, reports ``RecorderState
= ERROR`` (status frame, ``STATUS=``, :attr:`McapRecorder.error`), closes what it can of the current
file (everything up to its last flushed chunk stays readable), drops records while it cannot write
(counted in ``lost``) and tries a new file every ``retry_s``; when that works it logs that it
records again. ``opener`` (a callable path -> binary file) replaces :meth:`pathlib.Path.open` for
tests that simulate a failing disk.

Channels (message encoding ``json``, schema encoding ``jsonschema``; ``t_us`` = data time in
microseconds, also the MCAP log time in ns):

* ``/can/rx``: every frame the service received (id, ext, rtr, err, dlc, data hex)
* ``/can/tx``: every frame it sent
* ``/brakesense/time``: data-time advances during bus silence (replay needs them)
* ``/brakesense/inputs``: the estimator's input each tick, every SensorSample field (SI units,
  NaN -> null, held values with their ages) and the stale mask: :func:`read_inputs` gives them
  back for :func:`~brakesense.estimation.run_offline`, which then gives the estimates
* ``/brakesense/estimate``: the estimate each tick
* ``/brakesense/diagnostics``: loop health once a second (ticks, lateness, frame errors, drops)
* ``/brakesense/health``: every status cycle (data time): bad frames per kind, missed frames, bus
  state, foreign frames on brakesense's IDs, implausible sensors, stale inputs
* ``/brakesense/events``: fault episodes starting and ending (bus, send, receive, recorder, ID
  conflict)
"""

from __future__ import annotations

import json
import logging
import math
import re
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from brakesense.estimation.modes import MODE_NAMES
from brakesense.estimation.pipeline import (
    SAMPLE_FIELDS,
    SAMPLE_FLAG_FIELDS,
    SAMPLE_WHEEL_FIELDS,
    Estimate,
    SensorSample,
)
from brakesense.io import records_pb as pb
from brakesense.io.mcap_writer import ChunkedWriter
from brakesense.io.records_pb import file_descriptor_set
from brakesense.service.codec import DBC_DIR, ERROR_KINDS
from brakesense.service.config import RecordConfig
from brakesense.service.frames import Frame
from brakesense.service.outputs import RecorderState

log = logging.getLogger(__name__)

# One type per field, as Foxglove's JSON Schema parser requires (it rejects a list of types such as
# ["number", "null"]); a value that is not available (NaN, stale) is written as null all the same.
_NUM = {"type": "number", "description": "null: not available"}
_ARR4 = {
    "type": "array",
    "items": {"type": "number"},
    "minItems": 4,
    "maxItems": 4,
    "description": "FL, FR, RL, RR; null: not available",
}
_BOOL4 = {"type": "array", "items": {"type": "boolean"}, "minItems": 4, "maxItems": 4}
FRAME_SCHEMA = {
    "title": "brakesense.CanFrame",
    "type": "object",
    "properties": {
        "t_us": {"type": "integer"},
        "id": {"type": "integer"},
        "ext": {"type": "boolean"},
        "rtr": {"type": "boolean"},
        "err": {"type": "boolean"},
        "fd": {"type": "boolean"},
        "dlc": {"type": "integer"},
        "data": {"type": "string", "description": "hex"},
    },
}
TIME_SCHEMA = {
    "title": "brakesense.TimeAdvance",
    "type": "object",
    "properties": {"t_us": {"type": "integer"}},
}
_WHEEL_INTS = {"type": "array", "items": {"type": "integer"}, "minItems": 4, "maxItems": 4}


def _field_schema(value) -> dict:
    """The JSON schema of one dataclass field from its default value's type (one type per field)."""
    if isinstance(value, np.ndarray):
        if value.dtype == bool:
            return _BOOL4
        return _WHEEL_INTS if np.issubdtype(value.dtype, np.integer) else _ARR4
    if isinstance(value, bool):
        return {"type": "boolean"}
    return {"type": "integer"} if isinstance(value, int) else _NUM


def _schema_of(instance, title: str, skip=(), **extra: dict) -> dict:
    """A record's schema derived from its dataclass (:class:`SensorSample`, :class:`Estimate`):
    every field, typed by its value, with ``extra`` properties (``t_us``, descriptions) over it."""
    props = {"t_us": {"type": "integer"}}
    props.update(
        {
            f.name: _field_schema(getattr(instance, f.name))
            for f in fields(instance)
            if f.name not in skip
        }
    )
    for name, schema in extra.items():
        props[name] = {**props.get(name, {}), **schema}
    return {"title": title, "type": "object", "properties": props}


# Every SensorSample field in its order (the core puts them so; read_inputs turns a record back into
# samples), then the stale mask.
INPUT_KEYS = (*SAMPLE_FIELDS, "stale")
INPUT_SCHEMA = _schema_of(
    SensorSample(0.0, 0.0, 0.0, 0.0, 0.0, np.zeros(4)),
    "brakesense.Inputs",
    vx_age_s={"description": "how long ago the held vehicle speed was sampled [s]"},
    omega_age_s={"description": "how long ago each held wheel speed was sampled [s]"},
    stale={"type": "integer", "description": "InputStale bitmask"},
)
EST_KEYS = (
    "state",
    "mass_kg",
    "mass_valid",
    "mass_active",
    "brake_active",
    "window_ready",
    "v0_mps",
    "mu",
    "mu_valid",
    "mu_age_s",
    "mu_used",
    "fx_N",
    "fx_valid",
    "fz_N",
    "slip",
    "wheel_flags",
    "input_faults",
)
EST_SCHEMA = _schema_of(
    Estimate(),
    "brakesense.Estimate",
    skip=("t_s",),  # the record's time is t_us
    state_name={"type": "string"},
    input_faults={"description": "InputFault bits: inputs no car produces (0: none)"},
)
DIAG_SCHEMA = {
    "title": "brakesense.Diagnostics",
    "type": "object",
    "additionalProperties": True,
    "properties": {
        "t_us": {"type": "integer"},
        "ticks": {"type": "integer"},
        "late_ticks": {"type": "integer"},
        "lag_max_us": {"type": "integer"},
        "recorder_dropped": {"type": "integer"},
    },
}
HEALTH_SCHEMA = {
    "title": "brakesense.Health",
    "type": "object",
    "additionalProperties": True,
    "properties": {
        "t_us": {"type": "integer"},
        "state": {"type": "string"},
        "frame_errors": {
            "type": "object",
            "properties": {k: {"type": "integer"} for k in ERROR_KINDS},
        },
        "missed_frames": {"type": "integer"},
        "bus_state": {"type": "string"},
        "foreign_frames": {"type": "integer"},
    },
}
EVENT_SCHEMA = {
    "title": "brakesense.Event",
    "type": "object",
    "additionalProperties": True,
    "properties": {
        "t_us": {"type": "integer"},
        "event": {"type": "string"},
        "state": {"type": "string", "description": "start or end of the episode"},
    },
}
CHANNELS = {  # kind -> (topic, schema)
    "rx": ("/can/rx", FRAME_SCHEMA),
    "tx": ("/can/tx", FRAME_SCHEMA),
    "adv": ("/brakesense/time", TIME_SCHEMA),
    "in": ("/brakesense/inputs", INPUT_SCHEMA),
    "est": ("/brakesense/estimate", EST_SCHEMA),
    "diag": ("/brakesense/diagnostics", DIAG_SCHEMA),
    "health": ("/brakesense/health", HEALTH_SCHEMA),
    "event": ("/brakesense/events", EVENT_SCHEMA),
}


# json.dumps writes non-finite floats as these bare tokens; no key or string value of ours contains
# them
_NON_FINITE = re.compile(r"-?Infinity|NaN")


def _clean(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, list):
        return [_clean(x) for x in v]
    return v


def _clean_dict(d: dict) -> dict:
    return {k: (_clean_dict(v) if isinstance(v, dict) else _clean(v)) for k, v in d.items()}


def frame_json(f: Frame) -> dict:
    return {
        "t_us": f.t_us,
        "id": f.can_id,
        "ext": f.is_extended,
        "rtr": f.is_remote,
        "err": f.is_error,
        "fd": f.is_fd,
        "dlc": len(f.data),
        "data": f.data.hex(),
    }


def frame_from_json(d: dict) -> Frame:
    """Inverse of :func:`frame_json` (``fd`` optional: recordings from before it existed); raises
    KeyError, ValueError or TypeError for a document that is not one."""
    return Frame(
        int(d["t_us"]),
        int(d["id"]),
        bytes.fromhex(d["data"]),
        bool(d["ext"]),
        bool(d["rtr"]),
        bool(d["err"]),
        bool(d.get("fd", False)),
    )


FRAME_KEYS = ("t_us", "id", "ext", "rtr", "err", "fd", "dlc", "data")  # frame_json's, in its order


# --- per-record JSON text
# --------------------------------------------------------------------------- The records that come
# at bus rate or every tick (rx/tx frames, inputs, estimates: ~8000 a second of data at full
# traffic) are written from a text template made once from their keys in json.dumps' layout (dict
# order, ", " and ": " separators, a list as str() writes it), filled by one %-format; then the few
# tokens str() spells differently from JSON are replaced: True/False -> true/false, None -> null,
# nan/inf/-inf -> null (JSON has no NaN; Foxglove expects null). That is byte for byte the document
# json.dumps writes for the record's dict with non-finite values as null, without building the dict
# or walking it. It holds because no literal part of a template and no string value contains those
# tokens (checked when a template is made; mode names are upper case), and str() of a Python int,
# bool or float (numpy's float64 too) is json.dumps' text once they are replaced. A value inside a
# list prints its repr: a numpy scalar there ("np.float64(1.5)") or any other type shows a "(" in
# the text, and such a record takes the json.dumps path instead.
_TOKENS = (
    ("True", "true"),
    ("False", "false"),
    ("None", "null"),
    ("nan", "null"),
    ("-inf", "null"),
    ("inf", "null"),
)


def json_template(keys: tuple[str, ...], strings: tuple[str, ...] = ()) -> str:
    """A %-template of the JSON object with ``keys`` in order, one ``%s`` per value (``"%s"`` for
    the keys in ``strings``, whose values must be plain ASCII without quotes or backslashes)."""
    parts = [f'{json.dumps(k)}: "%s"' if k in strings else f"{json.dumps(k)}: %s" for k in keys]
    text = "{" + ", ".join(parts) + "}"
    literal = text.replace("%s", "")
    bad = [tok for tok, _ in _TOKENS if tok in literal] + (
        ["%"] if "%" in literal or "(" in literal else []
    )
    if bad:
        raise ValueError(
            f"JSON template keys {keys} contain {bad}, which the text encoding would rewrite"
        )
    return text


def json_tokens(text: str) -> str:
    """str() spellings -> JSON: True/False -> true/false, None and nan/inf/-inf -> null
    (``_TOKENS``, in its order: "-inf" before "inf"; see the comment above)."""
    for tok, rep in _TOKENS:
        text = text.replace(tok, rep)
    return text


FRAME_TEXT = json_template(FRAME_KEYS, strings=("data",))
_IN_TEXT = json_template((*INPUT_KEYS, "t_us"))
_EST_TEXT = json_template((*EST_KEYS, "t_us", "state_name"), strings=("state_name",))
# they go into est as strings
if any(tok in name for name in MODE_NAMES for tok in (*dict(_TOKENS), "(")):
    raise ValueError("a mode name contains a token the text encoding would rewrite")


def frame_text(f: Frame) -> str:
    """:func:`frame_json`'s document as JSON text."""
    return json_tokens(
        FRAME_TEXT
        % (
            f.t_us,
            f.can_id,
            f.is_extended,
            f.is_remote,
            f.is_error,
            f.is_fd,
            len(f.data),
            f.data.hex(),
        )
    )


def inputs_text(rec: tuple) -> str | None:
    """The ``in`` record's document as JSON text; None when it needs the json.dumps path."""
    if len(rec) != len(INPUT_KEYS) + 2:
        return None
    text = _IN_TEXT % (*rec[2:], rec[1])
    return None if "(" in text else json_tokens(text)


def estimate_text(rec: tuple) -> str | None:
    """The ``est`` record's document as JSON text; None when it needs the json.dumps path."""
    if len(rec) != len(EST_KEYS) + 2 or type(rec[2]) is not int:
        return None
    state = rec[2]
    name = MODE_NAMES[state] if 0 <= state < len(MODE_NAMES) else str(state)
    text = _EST_TEXT % (*rec[2:], rec[1], name)
    return None if "(" in text else json_tokens(text)


# the record kinds written as protobuf (records_pb)
PB_MESSAGES = {
    "rx": "brakesense.pb.CanFrame",
    "tx": "brakesense.pb.CanFrame",
    "in": "brakesense.pb.Inputs",
    "est": "brakesense.pb.Estimate",
}


def record_bytes(rec: tuple) -> tuple[str, int, bytes]:
    """(kind, data time in us, message bytes) of one record for a protobuf recording: frames, inputs
    and estimates as protobuf (:mod:`.records_pb`), the rest (diagnostics, health, events, time) as
    JSON text."""
    if len(rec) == 3 and rec[2].__class__ is bytes:
        return rec  # encoded at the tick (records_pb.TickRecords)
    kind = rec[0]
    if kind == "rx" or kind == "tx":
        f = rec[1]
        if f.__class__ is Frame:
            return kind, f.t_us, pb.encode_frame(f)
    elif kind == "in" and len(rec) == 15:
        return kind, rec[1], pb.encode_inputs(rec)
    elif kind == "est" and len(rec) == 19:
        return kind, rec[1], pb.encode_estimate(rec)
    kind, t_us, text = record_text(rec)
    # a record of another shape (a numpy value, an old tuple): no such message
    if kind in PB_MESSAGES:
        raise ValueError(f"recorder: a {kind!r} record of {len(rec)} values has no protobuf layout")
    return kind, t_us, text.encode()


def _record_json_bytes(rec: tuple) -> tuple[str, int, bytes]:
    kind, t_us, text = record_text(rec)
    return kind, t_us, text.encode()


def record_text(rec: tuple) -> tuple[str, int, str]:
    """(kind, data time in us, JSON text) of one recorder record: :func:`_to_json`'s document,
    non-finite values as null; the text encoders above where they apply, json.dumps otherwise."""
    kind = rec[0]
    if kind == "rx" or kind == "tx":
        f = rec[1]
        if f.__class__ is Frame:
            return kind, f.t_us, frame_text(f)
    elif kind == "in":
        text = inputs_text(rec)
        if text is not None:
            return kind, rec[1], text
    elif kind == "est":
        text = estimate_text(rec)
        if text is not None:
            return kind, rec[1], text
    kind, t_us, payload = _to_json(rec)
    return kind, t_us, dumps_null(payload)


def dumps_null(payload: dict) -> str:
    """json.dumps with NaN/inf written as null."""
    text = json.dumps(payload)
    if "NaN" in text or "Infinity" in text:  # JSON has no NaN/inf: null, as Foxglove expects
        text = _NON_FINITE.sub("null", text)
    return text


def _to_json(rec: tuple) -> tuple[str, int, dict]:
    kind = rec[0]
    if kind in ("rx", "tx"):
        f = rec[1]
        return kind, f.t_us, frame_json(f)
    if kind == "adv":
        return kind, rec[1], {"t_us": rec[1]}
    if kind in _PB_DECODERS and rec[2].__class__ is bytes:  # encoded at the tick
        d = _PB_DECODERS[kind](rec[2])
        d["t_us"] = rec[1]
        return kind, rec[1], d
    # Per-tick records (1 kHz) are not walked value by value for NaN/inf: dumps_null turns the
    # non-finite tokens of the encoded text into null (and record_text writes them without a dict at
    # all).
    if kind == "in":
        d = dict(zip(INPUT_KEYS, rec[2:]))
        d["t_us"] = rec[1]
        return kind, rec[1], d
    if kind == "est":
        d = dict(zip(EST_KEYS, rec[2:]))
        d["t_us"] = rec[1]
        d["state_name"] = (
            MODE_NAMES[d["state"]] if 0 <= d["state"] < len(MODE_NAMES) else str(d["state"])
        )
        return kind, rec[1], d
    if kind in ("diag", "health", "event"):
        d = _clean_dict(rec[2])
        d["t_us"] = rec[1]
        return kind, rec[1], d
    raise ValueError(f"unknown record kind {kind!r}")


_PB_DECODERS = {"in": pb.decode_inputs, "est": pb.decode_estimate}


def tick_records(encoding: str, estimator) -> pb.TickRecords | None:
    """What the service core makes its per-tick records with for a recording of ``encoding``:
    protobuf encodes them at the tick (:class:`.records_pb.TickRecords`); JSON takes the tuples."""
    return pb.TickRecords(estimator) if encoding == "protobuf" else None


class McapFile:
    """One MCAP file being written."""

    def __init__(
        self,
        path: Path,
        chunk_size: int,
        metadata: dict[str, str],
        opener=None,
        attachments: tuple = (),
        encoding: str = "json",
        indexes: bool = True,
        level: int | None = None,
    ) -> None:
        self.path = path
        self.encoding = encoding
        self.fh = path.open("wb") if opener is None else opener(path)
        try:
            self._start(chunk_size, metadata, attachments, indexes, level)
        except BaseException:
            self.fh.close()
            raise

    def _start(
        self,
        chunk_size: int,
        metadata: dict[str, str],
        attachments: tuple,
        indexes: bool,
        level: int | None,
    ) -> None:
        try:
            import zstandard  # noqa: F401

            comp = "zstd"
        except ImportError:
            comp = "lz4"
        self.writer = ChunkedWriter(
            self.fh, chunk_size=chunk_size, compression=comp, indexes=indexes, level=level
        )
        self.writer.start(profile="", library="brakesense")
        self.channels: dict[str, int] = {}
        binary = self.encoding == "protobuf"
        fds = None
        for kind, (topic, schema) in CHANNELS.items():
            if binary and kind in PB_MESSAGES:
                if fds is None:
                    fds = file_descriptor_set()
                sid = self.writer.register_schema(
                    name=PB_MESSAGES[kind], encoding="protobuf", data=fds
                )
                self.channels[kind] = self.writer.register_channel(
                    topic=topic, message_encoding="protobuf", schema_id=sid
                )
                continue
            sid = self.writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            self.channels[kind] = self.writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid
            )
        self.encode = record_bytes if binary else _record_json_bytes
        self._add = self.writer.add_message
        if metadata:
            self.writer.add_metadata("brakesense", {k: str(v) for k, v in metadata.items()})
        for name, media_type, data in attachments:
            self.writer.add_attachment(
                create_time=time.time_ns(), log_time=0, name=name, media_type=media_type, data=data
            )
        self.opened = time.monotonic()
        self.seq = 0

    def write_text(self, kind: str, t_us: int, text: str) -> None:
        """One message of JSON text (see :func:`record_text`) on the channel of record kind
        ``kind``."""
        self.write(kind, t_us, text.encode())

    def write(self, kind: str, t_us: int, data: bytes) -> None:
        ns = t_us * 1000 if t_us > 0 else 0
        self.seq = seq = self.seq + 1
        self._add(self.channels[kind], ns, data, ns, seq)

    def put(self, rec: tuple) -> None:
        """One recorder record, encoded as this file's channels are (protobuf or JSON)."""
        kind, t_us, data = self.encode(rec)
        # write's body, inline: one Python call less per record (up to ~8000 a second of data)
        ns = t_us * 1000 if t_us > 0 else 0
        self.seq = seq = self.seq + 1
        self._add(self.channels[kind], ns, data, ns, seq)

    def size(self) -> int:
        return self.fh.tell()

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        try:
            self.writer.finish()
        finally:
            self.fh.close()

    def abort(self) -> None:
        """After a write error: close the file as it is (readable up to its last complete chunk)."""
        try:
            self.fh.close()
        except OSError:
            pass


class McapRecorder:
    """Background MCAP writer (see the module doc). ``put`` is safe to call from the loop thread."""

    def __init__(
        self,
        directory: str | Path,
        cfg=None,
        *,
        metadata: dict | None = None,
        prefix: str = "brakesense",
        opener=None,
        attachments: tuple = (),
    ) -> None:
        self.cfg = cfg or RecordConfig()
        self.dir = Path(directory)
        self.prefix = prefix
        self.metadata = dict(metadata or {})
        self.attachments = tuple(attachments)  # (name, media type, bytes): in every file (the DBCs)
        self.opener = opener
        self.q: deque = deque()
        self.maxlen = int(self.cfg.queue_size)
        self.dropped = 0  # records dropped because the queue was full (the disk too slow)
        self.lost = 0  # records dropped because the recorder could not write (error state)
        self.written = 0
        # records written when the last chunk was flushed: on disk even after a SIGKILL
        self.flushed = 0
        self.write_errors = 0  # write errors (episodes) since start
        self.files: list[Path] = []
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._file: McapFile | None = None
        self._dropping_since = 0.0
        self._next_retry = 0.0
        # a new file after an error: recovered once data has been flushed to it
        self._recovering = False

    # --- loop side -----------------------------------------------------------------------------
    def put(self, rec: tuple) -> None:
        q = self.q
        if len(q) >= self.maxlen:
            self.dropped += 1
            return
        q.append(rec)

    def tick_records(self, estimator) -> pb.TickRecords | None:
        return tick_records(getattr(self.cfg, "encoding", "protobuf"), estimator)

    @property
    def state(self) -> int:
        if self.error is not None:
            return RecorderState.ERROR
        if self._thread is None:
            return RecorderState.OFF
        if self.dropped and time.monotonic() - self._dropping_since < 1.0:
            return RecorderState.DROPPING
        return RecorderState.RECORDING

    # --- control -------------------------------------------------------------------------------
    def start(self) -> McapRecorder:
        """Open the first file and start the writer thread. Never raises: a directory that cannot be
        written is reported (``error``, state ERROR, logged once) and retried every ``retry_s``."""
        try:
            self._open()
        # OSError, mcap errors: the service runs on without a file
        except Exception as exc:
            self._failed(exc, "cannot start recording")
        self._thread = threading.Thread(target=self._run, name="brakesense-recorder", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 30.0) -> None:
        """Drain the queue, finish the file cleanly."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._thread = None

    def __enter__(self) -> McapRecorder:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- thread --------------------------------------------------------------------------------
    def _open(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        n = len(self.files) + 1
        path = self.dir / f"{self.prefix}-{stamp}-{n:04d}.mcap"
        while path.exists():  # a restart within the same second
            n += 1
            path = self.dir / f"{self.prefix}-{stamp}-{n:04d}.mcap"
        self._file = McapFile(
            path,
            int(self.cfg.chunk_kib) * 1024,
            self.metadata,
            self.opener,
            self.attachments,
            getattr(self.cfg, "encoding", "protobuf"),
            indexes=getattr(self.cfg, "indexes", True),
            level=getattr(self.cfg, "compression_level", None),
        )
        self.files.append(path)
        log.info("recording to %s", path)
        try:
            self._prune()
        except OSError as exc:
            log.warning("cannot prune old recordings in %s: %s", self.dir, exc)

    def _failed(self, exc: BaseException, what: str) -> None:
        """A write error: report once per episode, drop the file, retry later."""
        f = self._file
        self._file = None
        if f is not None:
            f.abort()
        first = self.error is None
        self.error = f"{what}: {type(exc).__name__}: {exc}"
        if first:
            self.write_errors += 1
            log.error(
                "recorder: %s; estimation goes on without recording, retrying every %g s",
                self.error,
                self.cfg.retry_s,
            )
        self._next_retry = time.monotonic() + self.cfg.retry_s

    def _retry(self) -> None:
        try:
            self._open()
        except Exception as exc:  #
            self._failed(exc, "cannot open a new recording")
            return
        # still ERROR until data is on disk (a nearly full disk takes a header only)
        self._recovering = True

    def _recovered(self) -> None:
        self._recovering = False
        log.info(
            "recorder: recording again to %s (after: %s; %d records lost so far)",
            self._file.path,
            self.error,
            self.lost,
        )
        self.error = None

    def _prune(self) -> None:
        """Delete the oldest finished recordings of this directory beyond ``keep_mib`` in total."""
        keep = self.cfg.keep_mib * 1024 * 1024
        if keep <= 0:
            return
        old = sorted(
            (p for p in self.dir.glob(f"{self.prefix}-*.mcap") if p != self._file.path),
            key=lambda p: p.stat().st_mtime,
        )
        total = sum(p.stat().st_size for p in old)
        while old and total > keep:
            p = old.pop(0)
            total -= p.stat().st_size
            try:
                p.unlink()
                log.info("deleted old recording %s (keep_mib = %g)", p, self.cfg.keep_mib)
            except OSError as exc:
                log.warning("cannot delete %s: %s", p, exc)

    def _rotate_due(self) -> bool:
        f = self._file
        return (
            f.size() >= self.cfg.rotate_mib * 1024 * 1024
            or time.monotonic() - f.opened >= self.cfg.rotate_min * 60.0
        )

    def _run(self) -> None:
        q = self.q
        flush_s = self.cfg.flush_ms * 1e-3
        last_flush = time.monotonic()
        last_dropped = 0
        while True:
            stopping = self._stop.is_set()
            n = 0
            if self._file is None:  # write error: drop what comes in (counted), retry now and then
                n = len(q)
                for _ in range(n):
                    q.popleft()
                self.lost += n
                now = time.monotonic()
                if not stopping and now >= self._next_retry:
                    self._retry()
                if stopping:
                    break
                self._stop.wait(0.02)
                continue
            try:
                put = self._file.put
                while q and n < 5000:
                    put(q.popleft())
                    n += 1
                self.written += n
                now = time.monotonic()
                if now - last_flush >= flush_s:
                    self._file.flush()
                    last_flush = now
                    self.flushed = self.written
                    if self._recovering and self._file.seq:  # data of the new file is on disk
                        self._recovered()
                    if self._rotate_due():
                        self._file.close()
                        self._file = None
                        self._open()
            # disk full, I/O error: report, keep the service running
            except Exception as exc:
                self._failed(exc, "write failed")
                continue
            if self.dropped != last_dropped:
                if last_dropped == 0 or now - self._dropping_since > 1.0:
                    log.warning("recorder queue full: %d records dropped so far", self.dropped)
                last_dropped = self.dropped
                self._dropping_since = now
            if stopping and not q:
                break
            if n == 0:
                self._stop.wait(0.005)
        if self._file is not None:
            try:
                self._file.close()
            except Exception as exc:  #
                log.error("could not finish %s: %s", self._file.path, exc)
                self._file.abort()
            self._file = None


# --- reading back ---------------------------------------------------------------------------------
def iter_messages(path: str | Path, topics: set[str] | None = None):
    """(topic, log_time_ns, document) in file order, the document as the JSON channel has it (a
    protobuf record decoded to the same keys, NaN where JSON has null); tolerant of a truncated file
    (killed writer)."""
    # the JSON channel's doc
    decoders = {
        "brakesense.pb.Inputs": pb.decode_inputs,
        "brakesense.pb.Estimate": pb.decode_estimate,
        "brakesense.pb.CanFrame": lambda data: frame_json(pb.decode_frame(data)),
    }

    channels: dict[int, tuple[str, object]] = {}
    schemas: dict[int, str] = {}
    with Path(path).open("rb") as fh:
        reader = StreamReader(fh, record_size_limit=None)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    decode = (
                        decoders.get(schemas.get(rec.schema_id, ""))
                        if rec.message_encoding == "protobuf"
                        else json.loads
                    )
                    channels[rec.id] = (rec.topic, decode or _undecodable)
                elif isinstance(rec, Message):
                    topic, decode = channels.get(rec.channel_id, (None, json.loads))
                    if topics is None or topic in topics:
                        try:
                            doc = decode(rec.data)
                        except (
                            ValueError,
                            struct.error,
                        ) as exc:  # one bad message, not the end of the file
                            log.warning(
                                "%s: unreadable %s message at %d ns skipped (%s)",
                                path,
                                topic,
                                rec.log_time,
                                exc,
                            )
                            continue
                        yield topic, rec.log_time, doc
        except (McapError, EOFError, ValueError, struct.error):
            return  # truncated: everything up to the last complete record was yielded


def _undecodable(data: bytes):
    raise ValueError("a protobuf schema this reader does not know")


# recorded since 2026-12: older files lack them
_LATER_INPUTS = (
    "brake_valid",
    "vx_age_s",
    "omega_age_s",
)
_ROWS_PER_PART = 65536


@dataclass
class RecordedInputs:
    """A recording's ``/brakesense/inputs`` (:func:`read_inputs`)."""

    # run_offline's samples: SensorSample field -> [T] or [T, 4], null -> NaN
    samples: dict[str, np.ndarray]
    t_s: np.ndarray  # [T] data time of each tick [s]
    stale: np.ndarray  # [T] the InputStale bitmask
    # indices i where tick i does not follow tick i - 1 (a data-time jump, lost records)
    breaks: np.ndarray


def read_inputs(path: str | Path, tick_ms: float = 1.0) -> RecordedInputs:
    """The estimator's inputs a recording holds, one row per tick (``tick_ms``: the service's tick).
    Fed to
    :func:`~brakesense.estimation.run_offline`, a fresh estimator built like the service's
    (:func:`~brakesense.service.core.build_estimator` with the recording's configuration) gives the
    recorded estimates bit for bit, segment by segment: the service restarts its estimator after a
    jump in data time, so reset it at each of ``breaks`` (also where the recorder lost records), and
    a rotated file's later parts start from the state the previous part left. A recording made
    before the ages were recorded leaves them and ``brake_valid`` out (run_offline then takes every
    value as sampled on its tick and the brake signals as valid)."""
    parts: dict[str, list[np.ndarray]] = {}
    rows: list[dict] = []

    # rows -> arrays every _ROWS_PER_PART rows: an hour's file stays arrays, not objects
    def flush() -> None:
        if not parts:  # one recording, one writer: the first row says which fields it has
            keys = [k for k in SAMPLE_FIELDS if k not in _LATER_INPUTS or not rows or k in rows[0]]
            parts.update((k, []) for k in (*keys, "t_us", "stale"))
        n = len(rows)
        for k, out in parts.items():
            col = [d.get(k) for d in rows]
            if k in ("t_us", "stale"):
                out.append(np.array([0 if v is None else v for v in col], dtype=np.int64))
            elif k in SAMPLE_FLAG_FIELDS:
                out.append(np.array(col, dtype=bool))
            else:  # None (JSON null) -> NaN
                out.append(
                    np.array(col, dtype=float).reshape((n, 4) if k in SAMPLE_WHEEL_FIELDS else (n,))
                )
        rows.clear()

    for _topic, _t, d in iter_messages(path, {"/brakesense/inputs"}):
        rows.append(d)
        if len(rows) >= _ROWS_PER_PART:
            flush()
    flush()
    samples = {k: np.concatenate(v) for k, v in parts.items()}
    t = samples.pop("t_us")
    stale = samples.pop("stale")
    breaks = np.flatnonzero(np.diff(t) != int(round(tick_ms * 1000))) + 1
    return RecordedInputs(samples, t * 1e-6, stale, breaks)


class SyncRecorder:
    """The recorder's file format written synchronously, same ``put`` as :class:`McapRecorder`: for
    offline replay, which must not drop records and has no loop to protect from the disk."""

    dropped = 0
    state = RecorderState.RECORDING

    def __init__(
        self,
        path: str | Path,
        metadata: dict | None = None,
        chunk_size: int = 64 * 1024,
        attachments: tuple = (),
        encoding: str = "protobuf",
    ) -> None:
        self.file = McapFile(
            Path(path),
            chunk_size,
            {k: str(v) for k, v in (metadata or {}).items()},
            attachments=attachments,
            encoding=encoding,
        )

    def put(self, rec: tuple) -> None:
        self.file.put(rec)

    def tick_records(self, estimator) -> pb.TickRecords | None:
        return tick_records(self.file.encoding, estimator)

    def close(self) -> None:
        self.file.close()


DBC_MEDIA_TYPE = "text/x-dbc"


def dbc_attachments(cfg) -> tuple[tuple[str, str, bytes], ...]:
    """The configuration's DBCs (inputs, and outputs where they differ) as MCAP attachments, so a
    recording carries what decodes its frames (Foxglove lists them; ``mcap get attachment`` extracts
    them)."""
    paths = [Path(cfg.dbc_path)]
    out_dbc = cfg.output.dbc_path or DBC_DIR / "brakesense.dbc"
    if Path(out_dbc).resolve() != paths[0].resolve():
        paths.append(Path(out_dbc))
    return tuple((p.name, DBC_MEDIA_TYPE, p.read_bytes()) for p in paths if p.is_file())
