"""CAN frame logs: one reader and one writer per format, chosen by suffix, as python-can's
``can.io`` does (:func:`read_frames`, :func:`open_writer` / :func:`write_frames`). Reading
tolerates damage: everything up to (and around) the damage is kept.

Writers: ``.log`` (``candump -L``, written here), ``.mcap`` (the recording's format,
:class:`~brakesense.io.mcap_log.McapFrameWriter`), ``.asc``, ``.blf``, ``.trc``, ``.csv``, ``.mf4``
(python-can's writers); the text formats also as ``.gz``.

Readers, by suffix: ``.log`` (candump ``-L`` / ``-l``), ``.asc``, ``.blf``, ``.trc``, ``.csv``
(python-can's readers) and ``.mcap`` (frames recorded by ``brakesense serve`` / ``simulate``, read
by mcap's stream reader).

candump lines are checked against the candump format before python-can parses them, because
python-can's parser stops the whole file at the first bad line (a comment, a line cut in half by a
killed writer) and silently mis-reads an odd number of hex digits. Bad lines are skipped and
counted; the report says where.

For replay (:func:`read_frames`), the usual ``candump -L`` line (single spaces, a classic data
frame) is parsed here straight into a :class:`~brakesense.service.frames.Frame` with python-can's
exact semantics (timestamp through ``float``, error-flag IDs as error frames, ID masked to 29 bits):
python-can's parser and the ``can.Message`` it builds cost about four times as much per frame. Every
other line the format check accepts (remote and CAN FD frames, tabs, several spaces) still goes
through python-can, one line at a time, in order.
"""

from __future__ import annotations

import gzip
import importlib.util
import io
import logging
import re
import sqlite3
import sys
import zlib
from collections.abc import Iterator
from contextlib import closing
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import quote

from mcap.reader import make_reader

from brakesense.errors import ConfigError
from brakesense.io.mcap_log import FRAME_TOPIC, TIME_TOPIC, McapFrameWriter, read_mcap_frames
from brakesense.io.read_report import ReadReport
from brakesense.service.frames import (
    CANDUMP_PLAIN,
    Frame,
    candump_frame,
    candump_line,
    frame_from_message,
    frame_to_message,
)

if TYPE_CHECKING:
    import can

log = logging.getLogger(__name__)

SUFFIXES = (".log", ".asc", ".blf", ".trc", ".csv", ".db", ".mf4", ".mcap")
# the text formats also as FILE.SUFFIX.gz (python-can's habit)
GZIPPED = (
    ".log",
    ".asc",
    ".trc",
    ".csv",
)
# not .db: python-can's SqliteWriter wrote 501 of 7761 frames before its stop() returned (it writes
# from a thread of its own); the readers take .db
WRITABLE = (".log", ".asc", ".blf", ".trc", ".csv", ".mf4", ".mcap")
MDF_HINT = (
    "reading and writing ASAM MDF4 (.mf4) needs asammdf: pip install 'brakesense[mdf]' "
    "(tools/setup.sh installs it)"
)


def log_format(path: str | Path) -> tuple[str, bool]:
    """(format suffix, gzip-compressed) of a log file name: ``run.asc.gz`` -> (".asc", True)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".gz":
        inner = Path(p.stem).suffix.lower()
        return inner, True
    return suffix, False


def is_log(path: str | Path) -> bool:
    """A file name of a format :func:`read_frames` reads."""
    suffix, gz = log_format(path)
    return suffix in (GZIPPED if gz else SUFFIXES)


def formats_text() -> str:
    return ", ".join(SUFFIXES) + " (and .gz of " + ", ".join(GZIPPED) + ")"


# (timestamp) interface frame [flag], frame = ID#data | ID#R[len] | ID##<flags><data> (CAN FD)
_CANDUMP = re.compile(
    r"^\(\d+\.\d+\)\s+\S+\s+"
    r"(?:[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
    r"(?:#(?:[0-9A-Fa-f]{2})*|#R\d{0,2}|##[0-9A-Fa-f](?:[0-9A-Fa-f]{2})*)"
    r"(?:\s+[TR])?\s*$"
)
_CHUNK_LINES = 20000


def read_frames(path: str | Path, report: ReadReport | None = None) -> Iterator:
    """Yield the service's input records (:class:`~brakesense.service.frames.Frame`, and for
    recordings
    :class:`~brakesense.service.frames.Advance`) of one log file in file order. Problems go to
    ``report`` and the log; nothing raises once the file is open."""
    path = Path(path)
    suffix, gz = log_format(path)
    if suffix == ".mcap" and not gz:
        report = report if report is not None else ReadReport(path)
        _require_file(path)
        yield from read_mcap_frames(path, report)
        if report.damaged or report.skipped:
            log.warning("%s; first problems: %s", report.summary(), "; ".join(report.problems[:3]))
        return
    if suffix == ".log":
        _require_file(path)
        yield from _read_candump_frames(path, report if report is not None else ReadReport(path))
        return
    for msg in read_messages(path, report):
        yield frame_from_message(msg)


_SAMPLE_BYTES = 1 << 18  # text read to learn a log's mean line length


def expected_items(path: str | Path) -> int | None:
    """About how many items :func:`read_frames` yields for ``path``, for a progress total and ETA,
    without reading the file: exact for an MCAP with its summary (message counts) and SQLite (a
    count), a BLF's header object count (its CAN frames and whatever other objects the logger
    wrote); estimated for text logs from the file size and the mean length of the first lines (a .gz
    by its trailer's uncompressed size); None where the format says nothing cheaply (MF4,
    damage)."""
    import can

    path = Path(path)
    try:
        suffix, gz = log_format(path)
        if suffix == ".mcap" and not gz:
            return _mcap_count(path)
        # the header's object count: CAN frames, and any other objects the logger wrote
        if suffix == ".blf":
            reader = can.BLFReader(str(path))
            try:
                return int(reader.object_count) or None
            finally:
                reader.stop()
        if suffix == ".db":
            with closing(
                sqlite3.connect(f"file:{quote(str(path.resolve()))}?mode=ro", uri=True)
            ) as db:
                return int(db.execute("SELECT COUNT(*) FROM messages").fetchone()[0])
        if suffix in (".log", ".asc", ".trc", ".csv"):
            return _text_lines(path, gz)
    # a damaged or odd file: no total, the replay says what is wrong
    except Exception:
        return None
    return None


def _mcap_count(path: Path) -> int | None:
    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None or summary.statistics is None:
        return None
    ids = [cid for cid, ch in summary.channels.items() if ch.topic in (FRAME_TOPIC, TIME_TOPIC)]
    return sum(summary.statistics.channel_message_counts.get(cid, 0) for cid in ids)


def _text_lines(path: Path, gz: bool) -> int | None:
    with gzip.open(path, "rb") if gz else path.open("rb") as fh:
        head = fh.read(_SAMPLE_BYTES)
    if not head:
        return 0
    if gz:  # the gzip trailer: uncompressed size modulo 2**32 (right for logs under 4 GiB)
        with path.open("rb") as fh:
            fh.seek(-4, 2)
            size = int.from_bytes(fh.read(4), "little")
    else:
        size = path.stat().st_size
    return max(1, round(size * head.count(b"\n") / len(head)))


def read_messages(path: str | Path, report: ReadReport | None = None) -> Iterator[can.Message]:
    """python-can Messages of a candump/ASC/BLF/TRC/CSV log in file order (damage-tolerant, see
    module doc)."""
    path = Path(path)
    report = report if report is not None else ReadReport(path)
    _require_file(path)
    suffix, _ = log_format(path)
    if not is_log(path) or suffix == ".mcap":
        raise ConfigError(
            f"{path}: unknown log format '{path.suffix}'; use one of {formats_text()}"
        )
    if suffix == ".mf4":
        _require_asammdf()
    gen = _read_candump(path, report) if suffix == ".log" else _read_python_can(path, report)
    for msg in gen:
        report.frames += 1
        yield msg
    if report.damaged or report.skipped:
        log.warning("%s; first problems: %s", report.summary(), "; ".join(report.problems[:3]))


def _require_file(path: Path) -> None:
    if not path.is_file():
        raise ConfigError(f"{path}: no such file; give a log file: {formats_text()}")


def _require_asammdf() -> None:
    if importlib.util.find_spec("asammdf") is None:
        raise ConfigError(MDF_HINT)
    mf4 = sys.modules.get("can.io.mf4")
    if mf4 is not None and getattr(mf4, "asammdf", True) is None:
        # `serve` imports python-can without it (commands/serve.py): python-can keeps MF4 off
        raise ConfigError(
            "this process imported python-can without its MF4 support (brakesense serve does); "
            "read or write MF4 files in another process (brakesense replay / export)"
        )


def _open_text(path: Path):
    """A candump log as text, gzip-compressed or not."""
    if log_format(path)[1]:
        return gzip.open(path, "rt", encoding="ascii", errors="replace", newline="")
    return path.open("r", encoding="ascii", errors="replace", newline="")


def _lines(path: Path, report: ReadReport) -> Iterator[tuple[int, str]]:
    """(line number, line) of a candump log; a .gz that is not gzip, or is cut off, ends the lines
    there as damage (noted in ``report``) instead of raising: the lines before it are kept."""
    with _open_text(path) as fh:
        try:
            yield from enumerate(fh, 1)
        except (OSError, EOFError, zlib.error) as exc:  # gzip.BadGzipFile is an OSError
            report.damaged = True
            report.note(
                f"after line {report.frames + report.skipped + report.comments}: the compressed "
                f"stream is damaged ({type(exc).__name__}: {exc})"
            )


def _frame_line(line: str, stripped: str, lineno: int, report: ReadReport) -> bool:
    """Whether a non-empty candump line is a frame to parse; a comment or a damaged line is counted
    (and noted) in ``report`` instead."""
    if stripped.startswith("#"):
        report.comments += 1
        return False
    if not _CANDUMP.match(stripped):
        report.skipped += 1
        cut = not line.endswith("\n")
        report.damaged |= cut
        report.note(
            f"line {lineno}: {'cut off' if cut else 'not a candump frame'}: {stripped[:60]!r}"
        )
        return False
    return True


def _read_candump(path: Path, report: ReadReport) -> Iterator[can.Message]:
    import can

    chunk: list[str] = []
    for lineno, line in _lines(path, report):
        stripped = line.strip()
        if not stripped:
            continue
        if not _frame_line(line, stripped, lineno, report):
            continue
        chunk.append(stripped)
        if len(chunk) >= _CHUNK_LINES:
            yield from can.CanutilsLogReader(io.StringIO("\n".join(chunk)))
            chunk = []
    if chunk:
        yield from can.CanutilsLogReader(io.StringIO("\n".join(chunk)))


def _read_candump_frames(path: Path, report: ReadReport) -> Iterator[Frame]:
    """Frames of a candump log: the same lines, checks, report and frames as ``read_messages``
    followed by ``frame_from_message``, with the common line shape parsed without python-can (module
    doc)."""
    plain = CANDUMP_PLAIN.fullmatch
    fast = candump_frame
    for lineno, line in _lines(path, report):
        stripped = line.strip()
        if not stripped:
            continue
        m = plain(stripped)
        if m is not None and not len(m[3]) & 1:
            report.frames += 1
            yield fast(*m.groups())
            continue
        if not _frame_line(line, stripped, lineno, report):
            continue
        f = _python_can_frame(stripped, lineno, report)
        if f is not None:
            report.frames += 1
            yield f
    if report.damaged or report.skipped:
        log.warning("%s; first problems: %s", report.summary(), "; ".join(report.problems[:3]))


def _python_can_frame(stripped: str, lineno: int, report: ReadReport) -> Frame | None:
    """A line the format check accepts but the plain pattern does not (remote, CAN FD, odd spacing),
    parsed by python-can as before; None (skipped, noted) where python-can cannot parse it (an FD
    flag digit A-F)."""
    import can

    try:
        msg = next(iter(can.CanutilsLogReader(io.StringIO(stripped))))
    except (ValueError, StopIteration) as exc:
        report.skipped += 1
        report.note(f"line {lineno}: python-can cannot parse it ({exc}): {stripped[:60]!r}")
        return None
    return frame_from_message(msg)


def _read_python_can(path: Path, report: ReadReport) -> Iterator[can.Message]:
    import can

    try:
        reader = can.LogReader(path)
    except Exception as exc:  # python-can raises many types for unreadable headers
        report.damaged = True
        report.note(f"cannot open: {exc}")
        log.warning("%s: cannot read (%s)", path, exc)
        return
    try:
        yield from reader
    except (
        Exception
    ) as exc:  # a truncated BLF/ASC ends python-can's generator with an error: keep what came
        report.damaged = True
        report.note(f"after frame {report.frames}: {type(exc).__name__}: {exc}")
    finally:
        try:
            reader.stop()
        except Exception:  # closing a damaged file must not hide the frames already read
            pass


# --- writing ----------------------------------------------------------------------------------
class _CandumpWriter:
    """``candump -L`` lines (python-can's ``CanutilsLogReader`` reads them back). A received classic
    data frame is written as candump writes it (fast, the bulk of any log); error, remote and CAN FD
    frames and transmitted ones by python-can's writer, which marks them (``#R``, ``##``, `` T``).
    A ``.gz`` has no time or name in its header: the same frames give the same bytes."""

    def __init__(self, path: Path, gz: bool, channel: str) -> None:
        import can

        self._raw = path.open("wb") if gz else None
        self._fh = (
            io.TextIOWrapper(gzip.GzipFile(fileobj=self._raw, mode="wb", mtime=0, filename=""))
            if self._raw is not None
            else path.open("w")
        )
        self._channel = channel
        self._marked = can.CanutilsLogWriter(self._fh, channel=channel)

    def write(self, frame: Frame, rx: bool = True) -> None:
        if rx and not (frame.is_error or frame.is_remote or frame.is_fd):
            self._fh.write(candump_line(frame, self._channel) + "\n")
            return
        self._marked.on_message_received(_message(frame, rx, self._channel))

    def close(self) -> None:
        self._fh.close()
        if self._raw is not None:
            self._raw.close()


def _message(frame: Frame, rx: bool, channel: str):
    """The python-can message a writer logs: the frame with its direction and channel."""
    msg = frame_to_message(frame)
    msg.is_rx = rx
    msg.channel = channel
    return msg


class _PythonCanWriter:
    """python-can's writer of the suffix (``can.Logger``), with direction and channel."""

    def __init__(self, path: Path, channel: str) -> None:
        import can

        self._writer = can.Logger(path)
        self._channel = channel

    def write(self, frame: Frame, rx: bool = True) -> None:
        self._writer.on_message_received(_message(frame, rx, self._channel))

    def close(self) -> None:
        self._writer.stop()


def check_writable(path: Path, option: str = "output") -> tuple[str, bool]:
    """(suffix, gzipped) of a log to write, or a one-line :class:`ConfigError` naming the
    formats."""
    suffix, gz = log_format(path)
    if suffix not in WRITABLE or (gz and suffix not in GZIPPED):
        raise ConfigError(
            f"{option} {path}: unknown output format '{path.suffix}'; use one of "
            f"{', '.join(WRITABLE)} (.gz for the text formats)"
        )
    if suffix == ".mf4":
        _require_asammdf()
    if not path.parent.is_dir():
        raise ConfigError(f"{option} {path}: folder {path.parent} does not exist; create it first")
    return suffix, gz


def open_writer(
    path: str | Path,
    channel: str = "can0",
    metadata: dict | None = None,
    attachments: tuple[tuple[str, str, bytes], ...] = (),
):
    """The writer of ``path``'s format: ``write(frame, rx=True)``, ``close()``. ``metadata`` and
    ``attachments`` ((name, media type, bytes), e.g. the DBCs) go into an MCAP (other formats have
    nowhere to keep them)."""
    path = Path(path)
    suffix, gz = check_writable(path)
    if suffix == ".log":
        return _CandumpWriter(path, gz, channel)
    if suffix == ".mcap":
        return McapFrameWriter(path, metadata, attachments)
    return _PythonCanWriter(path, channel)


def write_frames(
    path: str | Path, frames, channel: str = "can0", metadata: dict | None = None
) -> int:
    """Write received frames to a log of ``path``'s format; returns how many."""
    writer = open_writer(path, channel, metadata)
    n = 0
    try:
        for f in frames:
            writer.write(f)
            n += 1
    finally:
        writer.close()
    return n
