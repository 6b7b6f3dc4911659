"""The run writer: MCAP with chunks ended on a size, a wall-time and a recording-time bound
(DESIGN.md section 8).

Why not ``mcap.writer.Writer`` as is: it costs ~6 us per message in Python (the logger writes
~8 kHz) and puts schema and channel records inside chunks, where a reader of a truncated file
must decompress to find them. This writer keeps the message path to one ``struct`` call and a
buffer append, writes schemas, channels and metadata as top-level records the moment they are
registered, and ends the chunk in progress when it would hold ``chunk_span_s`` of recording
time, or ``chunk_size`` bytes, and at least every ``flush_interval_s`` of wall time (then also
fsynced) -- so a ``kill -9`` loses at most the chunk in progress (less than a second of
recording and of wall time), and what is on disk is a run of complete records that
:class:`positioner.datasets.reader.Recording` reads up to the last complete chunk. A write
that fails (a full disk) leaves the file at its last complete chunk and the chunk that did not
fit in memory, for :meth:`RunWriter.rescue` to write elsewhere. The rarer
records (summary, indexes, footer) reuse the ``mcap`` package's record classes, and the stock
``mcap`` reader decodes the finished file (a unit test checks this).

Data goes to ``<path>.part``; ``close()`` writes the summary and renames it to ``path``.
"""

from __future__ import annotations

import functools
import json
import os
import struct
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from positioner.datasets.codec import JSON_SCHEMAS
from positioner.datasets.mcap_records import MAGIC, MESSAGE_FIXED, RECORD_HEAD
from positioner.datasets.proto import file_descriptor_set
from positioner.datasets.schema import PACKAGE, SPECS
from positioner.datasets.seq_stats import SeqCounts, SeqStats

LIBRARY = "positioner.datasets"
# a message record's head in one struct call: opcode, record length, then its fixed fields
_MSG = struct.Struct(RECORD_HEAD.format + "HIQQ")
_INDEX_ENTRY = struct.Struct("<QQ")
_MESSAGE = int(Opcode.MESSAGE)  # (a plain int: packed per message)
assert _MSG.size == RECORD_HEAD.size + MESSAGE_FIXED


def schema_for(message_name: str) -> tuple[str, str, bytes, str]:
    """(schema name, schema encoding, schema data, message encoding) of a message name."""
    if message_name in JSON_SCHEMAS:
        name, schema = JSON_SCHEMAS[message_name]
        return name, "jsonschema", json.dumps(schema, sort_keys=True).encode(), "json"
    short = message_name.removeprefix(PACKAGE + ".")
    if short not in SPECS:
        known = ", ".join([*SPECS, *JSON_SCHEMAS])
        raise ValueError(f"unknown message type {message_name!r}; known: {known}")
    return SPECS[short].full_name, "protobuf", file_descriptor_set(), "protobuf"


@functools.cache
def _record_dtype(size: int) -> np.dtype[np.void]:
    """A message record of a ``size``-byte payload, as ``_MSG`` packs its head (numpy)."""
    return np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"),
                     ("log", "<u8"), ("pub", "<u8"), ("data", "u1", (size,))])


_ENTRY_DTYPE = np.dtype([("log", "<u8"), ("off", "<u8")])  # a message index entry


def _part(v: np.ndarray | int, n: int, start: int) -> np.ndarray | int:
    return v if np.ndim(v) == 0 else np.asarray(v)[start:start + n]


class RunWriter:
    """Writes one recording; a context manager (``close`` on exit, even after an error)."""

    def __init__(self, path: str | os.PathLike[str], *, flush_interval_s: float = 1.0,
                 chunk_size: int = 4 * 1024 * 1024, chunk_span_s: float = 1.0,
                 compression: str = "zstd", fsync: bool = True,
                 part_path: str | os.PathLike[str] | None = None, profile: str = "") -> None:
        if compression not in ("zstd", ""):
            raise ValueError(f"compression must be 'zstd' or '' (none), not {compression!r}")
        if flush_interval_s <= 0:
            raise ValueError(f"flush_interval_s must be > 0 s, got {flush_interval_s}")
        if chunk_span_s <= 0:
            raise ValueError(f"chunk_span_s must be > 0 s, got {chunk_span_s}")
        self.path = Path(path)
        self.part_path = Path(part_path) if part_path else Path(f"{self.path}.part")
        self.flush_interval_s = flush_interval_s
        self.chunk_size = chunk_size
        self.chunk_span_s = chunk_span_s
        self._span_ns = round(chunk_span_s * 1e9) if chunk_span_s < 1e9 else 1 << 62
        self._compression = compression
        # zstd's fast level -3: 234 MB/s here for a ratio of 1.9 (level 3: 62 MB/s, 2.3), so
        # that compressing a chunk costs less than simulating it
        self._zstd = zstandard.ZstdCompressor(level=-3) if compression else None
        self._fsync = fsync
        # unbuffered: what a write call returns is in the OS, and a write that fails (a full
        # disk) leaves nothing half-buffered behind; records are written whole, a chunk in one
        self._file = open(self.part_path, "wb", buffering=0)  # noqa: SIM115 - the writer's
        self._closed = False
        self._schemas: dict[str, Schema] = {}  # by schema name
        self._channels: dict[int, Channel] = {}
        self._by_topic: dict[str, int] = {}
        self._seq: dict[int, SeqStats] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._metadata_kept: list[tuple[str, dict[str, str]]] = []  # for rescue()
        self._msg_count = 0
        self._start_time: int | None = None
        self._end_time = 0
        # the chunk in progress: its records, index entries by channel, time span, count
        self._buf: bytearray
        self._index: dict[int, bytearray]
        self._chunk_start: int
        self._chunk_end: int
        self._chunk_msgs: int
        self._new_chunk()
        self._flush_due = time.monotonic() + flush_interval_s
        self._write_top(lambda b: Header(profile=profile, library=LIBRARY).write(b), magic=True)

    # -- registration ----------------------------------------------------------------------
    def channel(self, topic: str, message_name: str) -> int:
        """Channel id of a topic, registering its schema and channel on first use."""
        name, encoding, data, message_encoding = schema_for(message_name)
        return self.add_channel(topic, name, encoding, data, message_encoding)

    def add_channel(self, topic: str, schema_name: str, schema_encoding: str,
                    schema_data: bytes, message_encoding: str,
                    metadata: Mapping[str, str] | None = None) -> int:
        """Register a channel with an arbitrary schema (used by ``recover`` to copy files)."""
        self._check_open()
        if topic in self._by_topic:
            cid = self._by_topic[topic]
            old = self._schemas_by_id()[self._channels[cid].schema_id]
            if old.name != schema_name:
                raise ValueError(f"{self.part_path}: topic {topic!r} already has schema "
                                 f"{old.name}, not {schema_name}")
            return cid
        schema = self._schemas.get(schema_name)
        if schema is None:
            schema = Schema(id=len(self._schemas) + 1, name=schema_name,
                            encoding=schema_encoding, data=schema_data)
            self._schemas[schema_name] = schema
            self._write_top(schema.write)
        cid = len(self._channels) + 1
        ch = Channel(id=cid, topic=topic, message_encoding=message_encoding,
                     schema_id=schema.id, metadata=dict(metadata or {}))
        self._channels[cid] = ch
        self._by_topic[topic] = cid
        self._seq[cid] = SeqStats(checked=message_encoding == "protobuf")
        self._write_top(ch.write)
        return cid

    def _schemas_by_id(self) -> dict[int, Schema]:
        return {s.id: s for s in self._schemas.values()}

    # -- the message path ------------------------------------------------------------------
    def write(self, channel_id: int, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None, sequence: int = 0) -> None:
        """Append one message. ``sequence`` is the sample seq (MCAP stores its low 32 bits)."""
        st = self._seq.get(channel_id)
        if st is None or self._closed:
            self._check_open()
            raise ValueError(f"{self.part_path}: unknown channel id {channel_id}")
        if self._chunk_msgs and log_time_ns - self._chunk_start >= self._span_ns:
            self._end_chunk()  # the recording-time bound (written, fsynced on the wall bound)
        buf = self._buf
        offset = len(buf)
        buf += _MSG.pack(_MESSAGE, MESSAGE_FIXED + len(data), channel_id,
                         sequence & 0xFFFFFFFF, log_time_ns,
                         log_time_ns if publish_time_ns is None else publish_time_ns)
        buf += data
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = bytearray()
        index += _INDEX_ENTRY.pack(log_time_ns, offset)
        self._chunk_start = min(self._chunk_start, log_time_ns)
        self._chunk_end = max(self._chunk_end, log_time_ns)
        self._chunk_msgs += 1
        st.add(sequence)
        if len(buf) >= self.chunk_size or time.monotonic() >= self._flush_due:
            self.flush()

    def write_rows(self, channel_id: int, rows: np.ndarray, log_time_ns: np.ndarray,
                   publish_time_ns: np.ndarray | int, sequence: np.ndarray) -> None:
        """Append many messages of one channel at once: ``rows`` (N, size) uint8 payloads of
        one fixed layout, with per-message log times and sample seqs (a time-ordered block).
        The message records and their index entries are built in numpy; the result is the
        file ``write`` would make, message by message."""
        st = self._seq.get(channel_id)
        if st is None or self._closed:
            self._check_open()
            raise ValueError(f"{self.part_path}: unknown channel id {channel_id}")
        n = int(rows.shape[0])
        if n == 0:
            return
        size = int(rows.shape[1])
        log = np.asarray(log_time_ns, dtype=np.int64)
        seq = np.asarray(sequence, dtype=np.int64)
        room = max(1, (self.chunk_size - len(self._buf)) // (_MSG.size + size))
        start = self._chunk_start if self._chunk_msgs else int(log[0])
        if n <= room and int(log[-1]) < start + self._span_ns:
            in_span = n  # the common case (a bus batch): the block fits, in size and span
        else:
            in_span = int(np.searchsorted(log, start + self._span_ns, side="left"))
            if in_span == 0:  # the chunk in progress holds its span already
                self._end_chunk()
                in_span = int(np.searchsorted(log, int(log[0]) + self._span_ns, side="left"))
        room = min(room, max(1, in_span))
        if n > room:  # keep chunks bounded in size and span: fill this one, then the rest
            self.write_rows(channel_id, rows[:room], log[:room], _part(publish_time_ns, room, 0),
                            seq[:room])
            if self._chunk_msgs:
                self._end_chunk()
            self.write_rows(channel_id, rows[room:], log[room:],
                            _part(publish_time_ns, n - room, room), seq[room:])
            return
        rec = np.empty(n, dtype=_record_dtype(size))
        rec["op"], rec["len"], rec["ch"] = _MESSAGE, MESSAGE_FIXED + size, channel_id
        rec["seq"] = (seq & 0xFFFFFFFF).astype(np.uint32)
        rec["log"], rec["pub"], rec["data"] = log, publish_time_ns, rows
        base = len(self._buf)
        self._buf += rec.tobytes()
        entries = np.empty(n, dtype=_ENTRY_DTYPE)
        entries["log"] = log
        entries["off"] = base + np.arange(n, dtype=np.int64) * rec.dtype.itemsize
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = bytearray()
        index += entries.tobytes()
        self._chunk_start = min(self._chunk_start, int(log.min()))
        self._chunk_end = max(self._chunk_end, int(log.max()))
        self._chunk_msgs += n
        st.add_block(seq)
        if len(self._buf) >= self.chunk_size or time.monotonic() >= self._flush_due:
            self.flush()

    def tick(self) -> None:
        """Flush if the time bound has passed; call from a timer when writes may pause."""
        if not self._closed and time.monotonic() >= self._flush_due:
            self.flush()

    def flush(self) -> None:
        """End the chunk in progress, write it and its indexes, flush (and fsync) the file."""
        self._check_open()
        self._end_chunk()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._flush_due = time.monotonic() + self.flush_interval_s

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record (string keys and values only)."""
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise ValueError(f"metadata {name!r}: keys and values must be str; bad keys {bad}")
        offset = self._tell()
        builder = RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(builder)
        raw = builder.end()
        self._write_all(raw)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(raw), name=name))
        self._metadata_kept.append((name, dict(data)))

    def pending(self) -> int:
        """Messages held in memory, not yet in the file (the chunk in progress)."""
        return self._chunk_msgs

    def rescue(self, path: str | os.PathLike[str],
               metadata: Mapping[str, Mapping[str, str]] | None = None) -> tuple[Path, int]:
        """Write what this writer holds and its file does not (the chunk in progress: after a
        full disk, the chunk that did not fit) as a complete recording at ``path``, with the
        same schemas, channels and metadata records, plus ``metadata``; returns the path and
        how many messages it holds. Those messages are then no longer this writer's: the
        recordings' two files together hold every message written to it, each once."""
        self._check_open()
        out = RunWriter(path, flush_interval_s=3600.0, chunk_size=max(self.chunk_size,
                        len(self._buf) + 1), chunk_span_s=float("inf"),
                        compression=self._compression, fsync=self._fsync)
        try:
            schemas = self._schemas_by_id()
            for cid in sorted(self._channels):
                c = self._channels[cid]
                sc = schemas[c.schema_id]
                got = out.add_channel(c.topic, sc.name, sc.encoding, sc.data,
                                      c.message_encoding, c.metadata)
                assert got == cid  # channels registered in the same order get the same ids
            for name, data in [*self._metadata_kept, *(metadata or {}).items()]:
                out.metadata(name, dict(data))
            buf, at, n = memoryview(self._buf), 0, 0
            while at < len(buf):
                _, length, cid, seq, log, pub = _MSG.unpack_from(buf, at)
                body = at + _MSG.size
                end = at + RECORD_HEAD.size + length
                out.write(cid, bytes(buf[body:end]), log, pub, seq)
                at, n = end, n + 1
            done = out.close()
        except BaseException:
            out.abort()
            out.part_path.unlink(missing_ok=True)
            raise
        self._new_chunk()
        return done, n

    def stats(self) -> dict[str, SeqCounts]:
        """Per topic: count, gaps (seq jumps > 1), missing (skipped seqs), first/last seq."""
        return {ch.topic: self._seq[cid].as_dict() for cid, ch in self._channels.items()}

    # -- ending ----------------------------------------------------------------------------
    def close(self) -> Path:
        """Finalise (summary, statistics, footer), fsync and rename ``.part`` to ``path``."""
        if self._closed:
            return self.path
        self._end_chunk()
        self._write_summary()
        os.fsync(self._file.fileno())
        self._file.close()
        self._closed = True
        os.replace(self.part_path, self.path)
        return self.path

    def abort(self) -> Path:
        """Stop without finalising: write what is buffered and leave the ``.part`` file (the
        file closed even where that write fails, which is raised)."""
        if not self._closed:
            self._closed = True
            try:
                self._end_chunk()
            finally:
                self._file.close()
        return self.part_path

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            self.close()
        except Exception:
            self.abort()
            if exc is None:
                raise

    # -- internals -------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.part_path}: writer is closed")

    def _tell(self) -> int:
        return self._file.tell()

    def _write_all(self, data: bytes) -> None:
        """Write all of ``data`` (an unbuffered write may take part of it); where the file
        cannot take it all, cut it back to where this write began and raise."""
        start = self._file.tell()
        view = memoryview(data)
        try:
            while view:
                n = self._file.write(view)
                if not n:
                    raise OSError(28, os.strerror(28))  # ENOSPC: the OS took nothing
                view = view[n:]
        except OSError:
            try:  # the file ends at its last whole record again (a torn one would be read
                os.ftruncate(self._file.fileno(), start)  # as damage)
                self._file.seek(start)
            except OSError:
                pass
            raise

    def _write_top(self, write: Callable[[RecordBuilder], None], magic: bool = False) -> None:
        builder = RecordBuilder()
        write(builder)
        self._write_all((MAGIC if magic else b"") + builder.end())

    def _new_chunk(self) -> None:
        self._buf = bytearray()
        self._index = {}
        self._chunk_start = 2**64 - 1
        self._chunk_end = 0
        self._chunk_msgs = 0

    def _end_chunk(self) -> None:
        if not self._chunk_msgs:
            return
        raw = bytes(self._buf)
        data = self._zstd.compress(raw) if self._zstd else raw
        chunk = Chunk(compression=self._compression, data=data,
                      message_start_time=self._chunk_start, message_end_time=self._chunk_end,
                      uncompressed_crc=zlib.crc32(raw), uncompressed_size=len(raw))
        builder = RecordBuilder()
        chunk.write(builder)
        chunk_start = self._tell()
        chunk_bytes = builder.end()
        index_start = chunk_start + len(chunk_bytes)
        offsets: dict[int, int] = {}
        for cid, entries in self._index.items():
            offsets[cid] = index_start + builder.count
            builder.start_record(Opcode.MESSAGE_INDEX)
            builder.write2(cid)
            builder.write4(len(entries))
            builder.write(entries)
            builder.finish_record()
        index_bytes = builder.end()
        self._write_all(chunk_bytes + index_bytes)  # one write: chunk and its indexes
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end,
            chunk_start_offset=chunk_start, chunk_length=len(chunk_bytes),
            message_index_offsets=offsets, message_index_length=len(index_bytes),
            compression=self._compression, compressed_size=len(data),
            uncompressed_size=len(raw)))
        self._msg_count += self._chunk_msgs
        if self._start_time is None or self._chunk_start < self._start_time:
            self._start_time = self._chunk_start
        self._end_time = max(self._end_time, self._chunk_end)
        self._new_chunk()

    def _write_summary(self) -> None:
        self._write_top(DataEnd(data_section_crc=0).write)
        summary_start = self._tell()
        b = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Sequence[McapRecord]) -> None:
            if not records:
                return
            start = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=b.count - start))

        counts = {cid: st.count for cid, st in self._seq.items() if st.count}
        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        group(Opcode.STATISTICS, [Statistics(
            message_count=self._msg_count, schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0,
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time or 0, message_end_time=self._end_time,
            channel_message_counts=counts)])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start,
                                     summary_offset_start), crc)
        self._write_all(summary)
        self._write_top(Footer(summary_start=summary_start,
                               summary_offset_start=summary_offset_start,
                               summary_crc=crc).write)
        self._write_all(MAGIC)
