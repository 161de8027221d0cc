"""``brakesense export REC.mcap --to OUT.blf``: a recording's CAN frames for the tools CAN users have.

    brakesense export recording.mcap --to drive.blf          # CANalyzer / CANoe, SavvyCAN
    brakesense export recording.mcap --to drive.asc          # Vector ASCII
    brakesense export recording.mcap --to drive.mf4          # ASAM MDF4 (asammdf, CANape; extra mdf)
    brakesense export recording.mcap --to drive.log.gz       # candump -L, gzip-compressed
    brakesense export recording.mcap --to drive.csv --only rx

Writes the frames of ``/can/rx`` (received) and ``/can/tx`` (sent by brakesense) in data-time order through
python-can's own writers (the format by suffix, as ``can.Logger`` picks it; ``.gz`` compresses), with the
direction (received/transmitted, in formats that keep it) and the channel the service was on (the recording's
``interface`` metadata, else ``can0``). Every format ``brakesense replay`` reads back (test: write, then read).
"""

from __future__ import annotations

import argparse
import json
import logging
import struct
from pathlib import Path

from brakesense.replay.mcap_frames import iter_records
from brakesense.replay.readers import GZIPPED, MDF_HINT, ReadReport, log_format
from brakesense.vehicle import ConfigError

log = logging.getLogger("brakesense.export")

TOPICS = {"rx": "/can/rx", "tx": "/can/tx"}
# not .db: python-can's SqliteWriter wrote 501 of 7761 frames here before its stop() returned (it writes from a
# thread of its own); replay reads .db
WRITABLE = (".log", ".asc", ".blf", ".trc", ".csv", ".mf4")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, help="an MCAP written by serve, replay, demo or simulate")
    p.add_argument("--to", type=Path, required=True, metavar="OUT",
                   help=f"output log; format by suffix: {', '.join(WRITABLE)} (and .gz of {', '.join(GZIPPED)})")
    p.add_argument("--only", choices=("rx", "tx"), help="only the received (rx) or only the sent (tx) frames")
    p.add_argument("--channel", help="channel name to write (default: the recording's, else can0)")


def _channel(path: Path) -> str:
    from mcap.reader import make_reader

    try:
        with path.open("rb") as fh:
            for rec in make_reader(fh).iter_metadata():
                iface = rec.metadata.get("interface")
                if iface:
                    return iface.rpartition(":")[2] or "can0"
    except Exception:  # noqa: BLE001 - no summary (a killed writer): the stream is read below anyway
        pass
    return "can0"


def messages(path: Path, kinds=("rx", "tx"), channel: str | None = None, report: ReadReport | None = None):
    """python-can Messages of a recording's frames, in data-time order."""
    import can

    from brakesense.service.records_pb import decode_frame
    from brakesense.service.recorder import frame_from_json

    report = report if report is not None else ReadReport(path)
    chan = channel or _channel(path)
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
    for t_us, kind, f in rows:
        report.frames += 1
        yield can.Message(timestamp=t_us * 1e-6, arbitration_id=f.can_id, is_extended_id=f.is_extended,
                          is_remote_frame=f.is_remote, is_error_frame=f.is_error, is_fd=f.is_fd,
                          dlc=len(f.data), data=f.data, is_rx=kind == "rx", channel=chan)


def export(src: Path, dst: Path, kinds=("rx", "tx"), channel: str | None = None) -> int:
    """Write ``src``'s frames to ``dst``; returns how many."""
    import can

    if not src.is_file():
        raise ConfigError(f"{src}: no such file; give an MCAP recording")
    if log_format(src) != (".mcap", False):
        raise ConfigError(f"{src}: not an MCAP recording (export reads what serve, replay, demo or simulate wrote)")
    suffix, gz = log_format(dst)
    if suffix not in WRITABLE or (gz and suffix not in GZIPPED):
        raise ConfigError(f"--to {dst}: unknown output format '{dst.suffix}'; use one of {', '.join(WRITABLE)} "
                          f"(.gz for the text formats)")
    if suffix == ".mf4":
        import importlib.util

        if importlib.util.find_spec("asammdf") is None:
            raise ConfigError(MDF_HINT)
    if not dst.parent.is_dir():
        raise ConfigError(f"--to {dst}: folder {dst.parent} does not exist; create it first")
    report = ReadReport(src)
    n = 0
    writer = can.Logger(dst)
    try:
        for msg in messages(src, kinds, channel, report):
            writer.on_message_received(msg)
            n += 1
    finally:
        writer.stop()
    if report.damaged or report.skipped:
        log.warning("%s; first problems: %s", report.summary(), "; ".join(report.problems[:3]))
    if n == 0:
        dst.unlink(missing_ok=True)
        raise ConfigError(f"{src}: no CAN frames on {', '.join(TOPICS[k] for k in kinds)}; nothing written")
    return n


def run(args: argparse.Namespace) -> int:
    kinds = (args.only,) if args.only else ("rx", "tx")
    n = export(args.recording, args.to, kinds, args.channel)
    log.info("wrote %d frames to %s", n, args.to)
    return 0
