"""The MCAP writer of brakesense's recordings: mcap's ``Writer`` with a cheap ``add_message``.

Recording writes a message per received frame and two per 1 ms tick (up to ~8000 a second of data at
full traffic). mcap's ``Writer.add_message`` builds a ``Message`` record object and writes it field
by field (five ``struct.pack`` calls, two seeks) into the open chunk, which costs as much as
encoding the message's JSON, and writes each chunk's message indexes with two more per message.
:class:`ChunkedWriter` appends the message record to the open chunk with one ``struct.pack``, packs
a chunk's message index per channel in one, and keeps the same bookkeeping (chunk and file time
ranges, per-channel counts); everything else (header, schemas, channels, chunks, message indexes,
metadata, the summary with statistics, chunk and metadata indexes, summary offsets, footer, CRCs) is
written with mcap's own record classes, in mcap's order. The file is the one ``mcap.writer.Writer``
writes for the same calls with its defaults (chunked, every index, repeated schemas and channels,
statistics, summary offsets, CRCs of chunks and summary, no data-section CRC), byte for byte
(``tests/test_recorder_text.py`` checks it against mcap's writer), so every MCAP reader, Foxglove
and ``brakesense recover`` read it as before.
"""

from __future__ import annotations

import struct
import zlib
from collections import OrderedDict, defaultdict
from io import BufferedWriter, RawIOBase
from typing import IO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
# opcode, record length, channel id, sequence, log time, publish time (the Message record, then its
# data)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE = int(Opcode.MESSAGE)
_MESSAGE_FIELDS = 2 + 4 + 8 + 8


class ChunkedWriter:
    """Writes one MCAP file to ``stream``; the subset of ``mcap.writer.Writer``'s API the recorder
    uses.

    ``compression``: "zstd", "lz4" or "" (none), as mcap's ``CompressionType`` ZSTD, LZ4, NONE;
    ``level``: zstd's compression level (None: ``zstandard.compress``'s, 3, as mcap's writer).
    ``indexes=False`` writes no chunk and no message indexes (statistics, metadata and attachment
    indexes stay): mcap's ``Writer(index_types=IndexType.ATTACHMENT | IndexType.METADATA)``. At
    full CAN traffic the message indexes are 16 bytes per message, uncompressed, more than a third
    of the file; a reader then reads the chunks in order (python's mcap, Foxglove's unindexed
    source, ``brakesense replay``). Both or neither: Foxglove's indexed reader refuses chunk indexes
    without message indexes."""

    def __init__(
        self,
        stream: IO[bytes],
        chunk_size: int = 1024 * 1024,
        compression: str = "zstd",
        indexes: bool = True,
        level: int | None = None,
    ) -> None:
        self._stream = BufferedWriter(stream) if isinstance(stream, RawIOBase) else stream
        self._chunk_size = chunk_size
        self._indexes = indexes
        self._compress = _compressor(compression, level)
        self._compression = compression
        # records outside chunks, written to the stream on each _flush
        self._records = RecordBuilder()
        self._schemas: OrderedDict[int, Schema] = OrderedDict()
        self._channels: OrderedDict[int, Channel] = OrderedDict()
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._stats = Statistics(
            attachment_count=0,
            channel_count=0,
            channel_message_counts=defaultdict(int),
            chunk_count=0,
            message_count=0,
            metadata_count=0,
            message_start_time=0,
            message_end_time=0,
            schema_count=0,
        )
        # the open chunk: its records and message index (channel -> log time, offset in the chunk,
        # log time, ...)
        self._chunk = bytearray()
        self._chunk_index: dict[int, list[int]] = {}

    # --- the mcap Writer API
    # --------------------------------------------------------------------------
    def start(self, profile: str = "", library: str = "brakesense") -> None:
        self._stream.write(MAGIC)
        Header(profile, library).write(self._records)
        self._flush()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        schema = Schema(id=sid, data=data, encoding=encoding, name=name)
        self._schemas[sid] = schema
        self._stats.schema_count += 1
        self._chunk += _record_bytes(schema)
        self._maybe_finish_chunk()
        return sid

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        cid = len(self._channels) + 1
        channel = Channel(
            id=cid,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels[cid] = channel
        self._stats.channel_count += 1
        self._chunk += _record_bytes(channel)
        self._maybe_finish_chunk()
        return cid

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        # the chunk's message index (log time, offset, ...) per channel is all the bookkeeping:
        # counts and time ranges are derived from it when the chunk closes
        chunk = self._chunk
        index = self._chunk_index.get(channel_id)
        if index is None:
            index = self._chunk_index[channel_id] = []
        index += (log_time, len(chunk))
        chunk += _MESSAGE_HEAD.pack(
            _MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, sequence, log_time, publish_time
        )
        chunk += data
        if len(chunk) > self._chunk_size:
            self._finish_chunk()

    def add_attachment(
        self, create_time: int, log_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        """As ``mcap.writer.Writer.add_attachment`` (the record and its index, outside chunks)."""
        self._flush()
        offset = self._stream.tell()
        self._stats.attachment_count += 1
        att = Attachment(
            create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data
        )
        att.write(self._records)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=self._records.count,
                create_time=create_time,
                log_time=log_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )
        self._flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._flush()
        offset = self._stream.tell()
        self._stats.metadata_count += 1
        Metadata(name=name, metadata=data).write(self._records)
        self._metadata_indexes.append(
            MetadataIndex(offset=offset, length=self._records.count, name=name)
        )
        self._flush()

    def flush(self) -> None:
        """Close the open chunk (if it has messages), write everything, flush the stream (no
        fsync)."""
        self._finish_chunk()
        self._flush()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, the data end, the summary and the footer; the stream stays open."""
        self._finish_chunk()
        DataEnd(0).write(self._records)
        self._flush()
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []
        groups = (
            (Opcode.SCHEMA, list(self._schemas.values())),
            (Opcode.CHANNEL, list(self._channels.values())),
            (Opcode.STATISTICS, [self._stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        )
        for opcode, records in groups:
            if opcode == Opcode.CHUNK_INDEX and not self._indexes:
                continue  # as mcap's writer without IndexType.CHUNK: no group, no offset
            group_start = summary.count
            for rec in records:
                rec.write(summary)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + group_start,
                    group_length=summary.count - group_start,
                )
            )
        offsets_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        data = summary.end()
        start = 0 if not data else summary_start
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, start, offsets_start), zlib.crc32(data)
        )
        self._stream.write(data)
        Footer(summary_start=start, summary_offset_start=offsets_start, summary_crc=crc).write(
            self._records
        )
        self._flush()
        self._stream.write(MAGIC)

    # --- chunks
    # ---------------------------------------------------------------------------------------
    def _maybe_finish_chunk(self) -> None:
        if len(self._chunk) > self._chunk_size:
            self._finish_chunk()

    def _finish_chunk(self) -> None:
        """Write the open chunk and its message indexes (nothing while it holds no message: schema
        and channel records wait in it for the first one, as in mcap's writer)."""
        if not self._chunk_index:
            return
        self._stats.chunk_count += 1
        start, end = self._count_chunk()
        raw = bytes(self._chunk)
        packed = self._compress(raw)
        chunk = Chunk(
            compression=self._compression,
            data=packed,
            message_start_time=start,
            message_end_time=end,
            uncompressed_crc=zlib.crc32(raw),
            uncompressed_size=len(raw),
        )
        self._flush()
        chunk_offset = self._stream.tell()
        chunk.write(self._records)
        index = ChunkIndex(
            message_start_time=start,
            message_end_time=end,
            chunk_start_offset=chunk_offset,
            chunk_length=self._records.count,
            message_index_offsets={},
            message_index_length=0,
            compression=self._compression,
            compressed_size=len(packed),
            uncompressed_size=len(raw),
        )
        self._flush()
        index_start = self._stream.tell()
        if self._indexes:
            for cid, entries in self._chunk_index.items():
                index.message_index_offsets[cid] = index_start + self._records.count
                self._records.write(_message_index(cid, entries))
            index.message_index_length = self._records.count
            self._flush()
            self._chunk_indexes.append(index)
        self._chunk = bytearray()
        self._chunk_index = {}

    def _count_chunk(self) -> tuple[int, int]:
        """The open chunk's messages into the statistics; its (first, last) log time."""
        st = self._stats
        start = end = -1
        count = 0
        for cid, entries in self._chunk_index.items():
            times = entries[0::2]
            n = len(times)
            st.channel_message_counts[cid] += n
            count += n
            first, last = min(times), max(times)
            start = first if start < 0 or first < start else start
            end = last if last > end else end
        if st.message_count == 0 or start < st.message_start_time:
            st.message_start_time = start
        st.message_end_time = max(st.message_end_time, end)
        st.message_count += count
        return start, end

    def _flush(self) -> None:
        self._stream.write(self._records.end())


def _message_index(channel_id: int, entries: list[int]) -> bytes:
    """The MessageIndex record of one channel in one chunk (``entries``: log time, offset, ...), as
    ``mcap.records.MessageIndex.write`` writes it, in one pack instead of two per message."""
    n = len(entries)
    return struct.pack(
        f"<BQHI{n}Q", Opcode.MESSAGE_INDEX, 2 + 4 + 8 * n, channel_id, 8 * n, *entries
    )


def _record_bytes(record) -> bytes:
    """One record as mcap writes it."""
    b = RecordBuilder()
    record.write(b)
    return b.end()


def _compressor(compression: str, level: int | None = None):
    if compression == "zstd":
        import zstandard

        if level is None:
            return zstandard.compress  # what mcap's writer calls (level 3)
        # zstandard.compress(data, level) is ZstdCompressor(level=level).compress(data); one
        # compressor object, not one per chunk
        return zstandard.ZstdCompressor(level=level).compress
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.compress
    if compression == "":
        return bytes
    raise ValueError(f"MCAP chunk compression {compression!r}: use 'zstd', 'lz4' or ''")
