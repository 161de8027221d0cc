"""``brakesense export REC.mcap --to OUT.blf``: a recording's CAN frames for the tools CAN users
have.

    brakesense export recording.mcap --to drive.blf          # CANalyzer / CANoe, SavvyCAN
    brakesense export recording.mcap --to drive.asc          # Vector ASCII
    brakesense export recording.mcap --to drive.mf4          # ASAM MDF4 (asammdf, CANape)
    brakesense export recording.mcap --to drive.log.gz       # candump -L, gzip-compressed
    brakesense export recording.mcap --to drive.csv --only rx
    brakesense export recording.mcap --signals signals.csv   # every decoded signal, one row each
    brakesense export recording.mcap --signals signals.parquet   # the same as Parquet (pyarrow)

Writes the frames of ``/can/rx`` (received) and ``/can/tx`` (sent by brakesense) in data-time order
through :mod:`brakesense.io.logs`' writer of the suffix (python-can's writers, a fast candump
writer, the recording's MCAP; ``.gz`` compresses), with the direction (received/transmitted, in
formats that keep it) and the channel the service was on (the recording's ``interface`` metadata,
else ``can0``). Every format ``brakesense replay`` reads back (test: write, then read).
"""

from __future__ import annotations

import csv
import importlib.util
import itertools
import json
import logging
import struct
from pathlib import Path

from mcap.reader import make_reader

from brakesense.errors import ConfigError
from brakesense.io.logs import check_writable, log_format, open_writer
from brakesense.io.mcap_log import iter_records
from brakesense.io.read_report import ReadReport
from brakesense.io.recorder import DBC_MEDIA_TYPE, frame_from_json
from brakesense.io.records_pb import decode_frame

log = logging.getLogger("brakesense.export")

TOPICS = {"rx": "/can/rx", "tx": "/can/tx"}


def _channel(path: Path) -> str:
    try:
        with path.open("rb") as fh:
            for rec in make_reader(fh).iter_metadata():
                iface = rec.metadata.get("interface")
                if iface:
                    return iface.rpartition(":")[2] or "can0"
    # no summary (a killed writer): the stream is read below anyway
    except Exception:
        pass
    return "can0"


def recorded_frames(path: Path, kinds=("rx", "tx"), report: ReadReport | None = None):
    """(frame, received) of a recording's frames on the chosen topics, in data-time order."""
    report = report if report is not None else ReadReport(path)
    wanted = {TOPICS[k]: k for k in kinds}
    rows = []
    for topic, _t, data, enc in iter_records(path, report, encodings=True):
        kind = wanted.get(topic)
        if kind is None:
            continue
        try:
            f = decode_frame(data) if enc == "protobuf" else frame_from_json(json.loads(data))
        except (ValueError, KeyError, TypeError, struct.error) as exc:
            report.skipped += 1
            report.note(f"unreadable {topic} message: {exc}")
            continue
        rows.append((f.t_us, kind, f))
    rows.sort(key=lambda r: r[0])  # stable: a frame's order within one microsecond is kept
    for _t_us, kind, f in rows:
        report.frames += 1
        yield f, kind == "rx"


def export(src: Path, dst: Path, kinds=("rx", "tx"), channel: str | None = None) -> int:
    """Write ``src``'s frames to ``dst``; returns how many."""

    if not src.is_file():
        raise ConfigError(f"{src}: no such file; give an MCAP recording")
    if log_format(src) != (".mcap", False):
        raise ConfigError(
            f"{src}: not an MCAP recording (export reads what serve, replay, demo or simulate "
            "wrote)"
        )
    check_writable(dst, "--to")
    if dst.resolve() == src.resolve():
        raise ConfigError(f"--to {dst}: that is the recording itself; give another file")
    report = ReadReport(src)
    n = 0
    # an MCAP keeps what decodes its frames: the recording's DBCs go with them
    writer = open_writer(dst, channel or _channel(src), attachments=_dbc_attachments(src))
    try:
        for f, rx in recorded_frames(src, kinds, report):
            writer.write(f, rx)
            n += 1
    finally:
        writer.close()
    if report.damaged or report.skipped:
        log.warning("%s; first problems: %s", report.summary(), "; ".join(report.problems[:3]))
    if n == 0:
        dst.unlink(missing_ok=True)
        raise ConfigError(
            f"{src}: no CAN frames on {', '.join(TOPICS[k] for k in kinds)}; nothing written"
        )
    return n


def _dbc_attachments(path: Path) -> tuple[tuple[str, str, bytes], ...]:
    """The DBCs attached to a recording (serve, replay, demo and simulate attach theirs) as
    (name, media type, bytes)."""
    try:
        with path.open("rb") as fh:
            return tuple(
                (a.name, a.media_type, bytes(a.data))
                for a in make_reader(fh).iter_attachments()
                if a.media_type == DBC_MEDIA_TYPE
            )
    except Exception:  # no summary (a killed writer): then --dbc is needed
        return ()


def _attached_dbcs(path: Path) -> list[str]:
    """The DBC texts attached to a recording."""
    return [data.decode("utf-8", "replace") for _, _, data in _dbc_attachments(path)]


SIGNAL_FORMATS = (".csv", ".parquet")
_PARQUET_BATCH = 65536  # rows per row group: a long recording is written in parts, never held whole


def export_signals(src: Path, dst: Path, kinds=("rx", "tx"), dbc: Path | None = None) -> int:
    """Every frame's decoded signals, one row per value (t_s, dir, id, message, signal, value), as
    CSV or Parquet by ``dst``'s suffix; returns the rows."""
    suffix = dst.suffix.lower()
    if suffix not in SIGNAL_FORMATS:
        raise ConfigError(
            f"--signals {dst}: unknown format '{dst.suffix}'; use {' or '.join(SIGNAL_FORMATS)}"
        )
    if suffix == ".parquet" and importlib.util.find_spec("pyarrow") is None:
        raise ConfigError(
            "--signals OUT.parquet needs pyarrow: pip install 'brakesense[fleet]' (or pyarrow)"
        )
    if not src.is_file():
        raise ConfigError(f"{src}: no such file; give an MCAP recording")
    if log_format(src) != (".mcap", False):
        raise ConfigError(
            f"{src}: not an MCAP recording (export reads what serve, replay, demo or simulate "
            "wrote)"
        )
    if not dst.parent.is_dir():
        raise ConfigError(f"--signals {dst}: folder {dst.parent} does not exist; create it first")
    if dbc is not None and not dbc.is_file():
        raise ConfigError(f"--dbc {dbc}: no such file")
    rows = _signal_rows(src, kinds, _signal_dbcs(src, dbc))
    n = _write_parquet(rows, dst) if suffix == ".parquet" else _write_signal_csv(rows, dst)
    if n == 0:
        dst.unlink(missing_ok=True)
        raise ConfigError(
            f"{src}: no frame decodes with the DBC ({', '.join(TOPICS[k] for k in kinds)}); "
            "nothing written (give the car's DBC with --dbc)"
        )
    return n


def _signal_dbcs(src: Path, dbc: Path | None) -> dict:
    """(frame id, extended) -> cantools message, from ``dbc`` or the DBCs attached to the
    recording."""
    import cantools

    texts = [dbc.read_text()] if dbc is not None else _attached_dbcs(src)
    if not texts:
        raise ConfigError(
            f"{src}: no DBC attached (a recording from before they were, or a killed writer); "
            f"give one with --dbc FILE"
        )
    dbs = []
    for text in texts:
        try:
            dbs.append(cantools.database.load_string(text, database_format="dbc", strict=False))
        except Exception as exc:  # cantools raises several types for a bad DBC
            raise ConfigError(
                f"the DBC for --signals does not parse ({exc}); give another with --dbc"
            ) from None
    by_id = {}
    for db in reversed(dbs):  # the first (the inputs') wins where both define an ID
        by_id.update({(m.frame_id, bool(m.is_extended_frame)): m for m in db.messages})
    return by_id


def _signal_rows(src: Path, kinds, by_id: dict):
    """(t_s, dir, id, message, signal, value) of every decodable frame, in data-time order."""
    for f, rx in recorded_frames(src, kinds):
        m = by_id.get((f.can_id, f.is_extended))
        if m is None or f.is_error or f.is_remote:
            continue
        try:
            values = m.decode(f.data, decode_choices=False)
        except Exception:  # a frame of the wrong length for its DBC message: skipped
            continue
        d = "rx" if rx else "tx"
        for name, v in values.items():
            yield f.t_us * 1e-6, d, f.can_id, m.name, name, v


def _write_signal_csv(rows, dst: Path) -> int:
    n = 0
    with dst.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("t_s", "dir", "id", "message", "signal", "value"))
        for t, d, i, msg, sig, v in rows:
            w.writerow((f"{t:.6f}", d, f"0x{i:x}", msg, sig, v))
            n += 1
    return n


def _write_parquet(rows, dst: Path) -> int:
    """The rows as Parquet (zstd; ``id`` an integer, ``dir``, ``message`` and ``signal``
    dictionary-encoded: a signal name repeats on every frame), row group by row group."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema(
        [
            ("t_s", pa.float64()),
            ("dir", pa.string()),
            ("id", pa.int64()),
            ("message", pa.string()),
            ("signal", pa.string()),
            ("value", pa.float64()),
        ]
    )
    n = 0
    with pq.ParquetWriter(dst, schema, compression="zstd") as writer:
        while True:
            batch = list(itertools.islice(rows, _PARQUET_BATCH))
            if not batch:
                break
            cols = list(zip(*batch, strict=True))
            writer.write_table(
                pa.table(
                    [pa.array(c, type=f.type) for c, f in zip(cols, schema, strict=True)],
                    schema=schema,
                )
            )
            n += len(batch)
    return n
