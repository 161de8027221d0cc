"""``brakesense recover DAMAGED.mcap [--out FIXED.mcap]``: rewrite a damaged MCAP into a valid one.

A recording whose writer was killed has no summary section and may end in a cut chunk. The stream
reader reads every complete record; this rewrites schemas, channels, messages and metadata into a
new file with its summary and index, so seeking readers (Foxglove, ``mcap`` CLI) open it again.
"""

from __future__ import annotations

import logging
from pathlib import Path

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

log = logging.getLogger(__name__)


def recover(src: Path, dst: Path) -> dict:
    """Copy every complete record of ``src`` into a fresh, finished MCAP at ``dst``; returns
    counts."""
    counts = {
        "schemas": 0,
        "channels": 0,
        "messages": 0,
        "metadata": 0,
        "damaged": False,
        "error": None,
    }
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    with src.open("rb") as fin, dst.open("wb") as fout:
        writer = Writer(fout)
        writer.start(profile="", library="brakesense recover")
        try:
            for rec in StreamReader(fin, record_size_limit=None).records:
                if isinstance(rec, Schema) and rec.id not in schema_map:
                    schema_map[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                    counts["schemas"] += 1
                elif isinstance(rec, Channel) and rec.id not in channel_map:
                    channel_map[rec.id] = writer.register_channel(
                        rec.topic,
                        rec.message_encoding,
                        schema_map.get(rec.schema_id, 0),
                        rec.metadata,
                    )
                    counts["channels"] += 1
                elif isinstance(rec, Message) and rec.channel_id in channel_map:
                    writer.add_message(
                        channel_map[rec.channel_id],
                        rec.log_time,
                        rec.data,
                        rec.publish_time,
                        rec.sequence,
                    )
                    counts["messages"] += 1
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, dict(rec.metadata))
                    counts["metadata"] += 1
        except Exception as exc:  # cut or corrupt tail: keep what was complete
            counts["damaged"] = True
            counts["error"] = f"{type(exc).__name__}: {exc}"
        writer.finish()
    return counts
