"""MCAP's file layer: one forward scan of a recording's top-level records, and its chunks'
data on demand (DESIGN.md sections 3 and 8).

The scan reads the records from the start of the file: schemas, channels, metadata, chunks
and the message indexes that follow each chunk. It stops cleanly at the first incomplete
record, so a truncated ``.part`` file of a killed logger reads up to its last complete chunk
(``truncated`` is then True); the summary section is not needed. A chunk whose message
indexes are not known complete (the last chunk of a truncated file, files whose writers put
no indexes or put schemas and channels inside chunks) is walked record by record.

Every chunk holds every channel (the logger interleaves them), so an analysis reading several
channels would decompress each chunk once per channel: ``raw(chunk, keep=True)`` keeps the
chunks it decompresses up to ``cache_bytes`` of them (the first that fit, none evicted: for
repeated front-to-back passes that keeps a fixed share hot, where least-recently-used would
keep none), and each chunk's CRC is checked once, the first time it is decompressed.
:class:`Prefetch` decompresses some of them in a helper thread.
"""

from __future__ import annotations

import dataclasses
import os
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from positioner.datasets.mcap_records import (
    FOOTER_LENGTH,
    HEAD,
    KNOWN_OPCODES,
    MAGIC,
    MESSAGE_INDEX_ENTRY,
    RECORD_HEAD,
    RECORD_NAMES,
    ChannelRecord,
    Chunk,
    ChunkError,
    MetadataRecord,
    Opcode,
    SchemaRecord,
    chunk_data,
    chunk_records,
    locate_chunk,
    message_channel,
    message_index,
    parse_record,
)
from positioner.datasets.salvage import PAGE, RecordCheck, Salvaged, locate_loose, salvage_chunk

# (record offset, body length) of a message record outside any chunk (other writers' files)
TopLevelMessage = tuple[int, int]
Block = Chunk | TopLevelMessage


class McapFile:
    """A recording open for positioned reads, scanned: its schemas, channels and metadata,
    and its blocks (chunks and top-level messages) in file order. Errors are one-line
    ValueErrors naming the file. ``close`` closes it and drops the kept chunks."""

    def __init__(self, path: str | os.PathLike[str], cache_bytes: int) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_RDONLY)
        try:
            self.size = os.fstat(self._fd).st_size
            self.truncated = False
            self.cache: dict[int, bytes] = {}  # chunk record offset -> its decompressed data
            self._cache_room = max(0, int(cache_bytes))
            self.schemas: dict[int, SchemaRecord] = {}
            self.channels: dict[int, ChannelRecord] = {}
            self.metadata: dict[str, dict[str, str]] = {}
            self.blocks: list[Block] = []
            # chunks salvaged in part: record offset -> what was kept, and why
            self.damage: dict[int, tuple[Salvaged, str]] = {}
            self.repaired: set[int] = set()  # chunks kept whole after a one-byte repair
            self._salvaged: dict[int, Salvaged] = {}  # every chunk salvage took apart
            self._walked: dict[int, dict[int, list[int]]] = {}  # chunk -> walk (all channels)
            self._scan()
        except BaseException:
            self.close()
            raise

    # -- file access -----------------------------------------------------------------------
    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        self.cache = {}
        self._walked = {}

    def __del__(self) -> None:
        if getattr(self, "_fd", -1) >= 0:
            self.close()

    def pread(self, n: int, offset: int) -> bytes:
        """``n`` bytes at ``offset`` (no shared file position: a helper thread reads beside
        the caller)."""
        if self._fd < 0:
            raise ValueError(f"{self.path}: recording is closed")
        out = os.pread(self._fd, n, offset)
        while len(out) < n:  # pread may return short on some file systems
            more = os.pread(self._fd, n - len(out), offset + len(out))
            if not more:
                raise ValueError(f"{self.path}: file shrank while reading")
            out += more
        return out

    def bad(self, what: str) -> ValueError:
        return ValueError(f"{self.path}: {what}")

    # -- the scan --------------------------------------------------------------------------
    def _scan(self) -> None:
        if self.size < len(MAGIC) or self.pread(len(MAGIC), 0) != MAGIC:
            raise self.bad("not an MCAP file")
        pos, size = len(MAGIC), self.size
        last_chunk: Chunk | None = None
        done = False
        while pos + HEAD <= size:
            op, length = RECORD_HEAD.unpack(self.pread(HEAD, pos))
            end = pos + HEAD + length
            if op == Opcode.CHUNK and end > size:  # a torn chunk: salvaged when first read
                torn = locate_loose(self._short_read, pos, size)
                if last_chunk is not None:
                    last_chunk.indexed = bool(last_chunk.index)
                    last_chunk = None
                if torn is not None:
                    self.blocks.append(torn)
                self.truncated = True
                break
            if op == 0 or end > size:  # zero fill or a record cut short: the end of the data
                self.truncated = True
                break
            if pos == len(MAGIC) and op != Opcode.HEADER:
                raise self.bad("not an MCAP file (no header record)")
            if op == Opcode.CHUNK:
                if last_chunk is not None:
                    last_chunk.indexed = bool(last_chunk.index)
                try:
                    last_chunk = locate_chunk(self.pread, pos, length)
                except ValueError as e:
                    # its record length altered? its own data length says where it ends
                    found = locate_loose(self._short_read, pos, size)
                    if found is None:
                        raise self.bad(str(e)) from None
                    last_chunk = found
                self.blocks.append(last_chunk)
                # its data is the record's last field (later fields may follow, so the record
                # length is taken first): where the data ends, a record begins, if the
                # record length points at none
                data_end = last_chunk.data_offset + last_chunk.data_length
                if end != data_end and not self._record_at(end) and self._record_at(data_end):
                    end = data_end
            elif op == Opcode.MESSAGE_INDEX:
                if last_chunk is not None:
                    index = message_index(self.pread, pos, length)
                    if index is None:  # not its layout: the chunk is walked instead
                        last_chunk.index.clear()
                        last_chunk = None  # (its other indexes are not taken either)
                    else:
                        last_chunk.index[index[0]] = (pos + HEAD + 6, length - 6)
            else:
                if last_chunk is not None:
                    last_chunk.indexed = bool(last_chunk.index)
                    last_chunk = None
                if op == Opcode.MESSAGE:
                    self.blocks.append((pos, length))
                elif op == Opcode.DATA_END:
                    done = True
                    break
                elif op in RECORD_NAMES:
                    self._record(op, self.pread(length, pos + HEAD))
            pos = end
        else:
            self.truncated = True  # ran out of bytes before the data end record
        if done and last_chunk is not None:
            last_chunk.indexed = bool(last_chunk.index)
        if done:
            self.truncated = not self._has_footer()
        # channels inside chunks (other writers) or in an unindexed chunk: walk to find them
        wanted = {cid for c in self.chunks() for cid in c.index} - self.channels.keys()
        for c in list(self.chunks()):
            if not c.indexed or wanted - self.channels.keys():
                try:
                    self.walk(c, want=None)
                except ValueError:
                    if not (self.truncated and c is self.blocks[-1]):
                        raise
                    # a torn last chunk (e.g. power loss before fsync): treat as truncation
                    self.blocks.pop()

    def _has_footer(self) -> bool:
        tail = HEAD + FOOTER_LENGTH + len(MAGIC)
        if self.size < len(MAGIC) + tail:
            return False
        got = self.pread(tail, self.size - tail)
        return got[-len(MAGIC):] == MAGIC and got[0] == Opcode.FOOTER

    def _record(self, op: int, body: bytes) -> None:
        try:
            rec = parse_record(op, body)
        except ValueError as e:  # any parse failure means a corrupt record
            raise self.bad(f"corrupt {RECORD_NAMES[op]} record: {e}") from None
        if isinstance(rec, SchemaRecord):
            self.schemas[rec.id] = rec
        elif isinstance(rec, ChannelRecord):
            self.channels[rec.id] = rec
        elif isinstance(rec, MetadataRecord):
            self.metadata[rec.name] = rec.metadata

    # -- chunks ----------------------------------------------------------------------------
    def chunks(self) -> Iterator[Chunk]:
        return (b for b in self.blocks if isinstance(b, Chunk))

    def raw(self, c: Chunk, keep: bool = False, ahead: Prefetch | None = None) -> bytes:
        """The decompressed records of a chunk: from the cache, else decompressed (by
        ``ahead`` if it has the chunk; with ``keep``, cached while the budget lasts)."""
        raw = self.cache.get(c.offset)
        if raw is None:
            raw = ahead.take(c) if ahead is not None and c.offset in ahead.offsets \
                else self.decompress(c)
            if keep and len(raw) <= self._cache_room:
                self.cache[c.offset] = raw
                self._cache_room -= len(raw)
        return raw

    def decompress(self, c: Chunk) -> bytes:
        """A chunk's records; of a damaged chunk, those ``salvage`` vouches for (its message
        indexes are then no longer used, and ``damage`` says what was lost)."""
        salvaged = self._salvaged.get(c.offset)
        if salvaged is not None:
            return salvaged.raw
        data = self.pread(c.data_length, c.data_offset)
        try:
            return chunk_data(c, data)
        except ChunkError as e:
            check = RecordCheck.of(self.schemas, self.channels, c)
            before = self.pread(min(PAGE, c.data_offset), max(0, c.data_offset - PAGE))
            s = salvage_chunk(c, data, check, before)
            if not s.verified:  # its data length cut short? the record's length may say more
                (_, length) = RECORD_HEAD.unpack(self._short_read(HEAD, c.offset).ljust(HEAD))
                room = min(c.offset + HEAD + length, self.size) - c.data_offset
                if room > c.data_length:
                    wider = salvage_chunk(dataclasses.replace(c, data_length=room),
                                          self.pread(room, c.data_offset),
                                          RecordCheck.like(check), before)
                    s = wider if wider.verified else s
            self._salvaged[c.offset] = s
            if not s.verified:
                self.damage[c.offset] = (s, s.reason if s.reason != "CRC mismatch" else e.reason)
            elif s.repaired >= 0:
                self.repaired.add(c.offset)
            return s.raw

    def checked(self, c: Chunk) -> bool:
        """Whether ``c`` was decompressed once (its CRC checked, or salvage run)."""
        return c.verified or c.offset in self._salvaged

    def damaged(self, c: Chunk) -> bool:
        """Whether ``c`` was salvaged in part (its message indexes name records it lacks)."""
        return c.offset in self.damage

    def _record_at(self, pos: int) -> bool:
        """Whether a known opcode is at ``pos`` (the end of the file counts as one)."""
        if pos >= self.size:
            return pos == self.size
        return self._short_read(1, pos)[0] in KNOWN_OPCODES

    def _short_read(self, n: int, offset: int) -> bytes:
        return os.pread(self._fd, n, offset)

    def walk(self, c: Chunk, want: set[int] | None,
             raw: bytes | None = None) -> dict[int, list[int]]:
        """Record offsets of messages by channel in a chunk (of the channels ``want``, None:
        all); registers the schemas and channels it holds. A chunk without usable indexes
        is walked once for all channels; later reads of its channels take that walk."""
        out = self._walked.get(c.offset)
        if out is None:
            raw = self.raw(c) if raw is None else raw
            out = {}
            try:
                for op, pos, length in chunk_records(c, raw):
                    if op == Opcode.MESSAGE:
                        cid = int.from_bytes(raw[pos + HEAD:pos + HEAD + 2], "little")
                        out.setdefault(cid, []).append(pos)
                    elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                        self._record(op, raw[pos + HEAD:pos + HEAD + length])
            except ChunkError as e:
                raise self.bad(str(e)) from None
            self._walked[c.offset] = out
        return dict(out) if want is None else {k: v for k, v in out.items() if k in want}

    def index_entries(self, c: Chunk, cid: int) -> np.ndarray:
        """(log time, record offset) pairs of a chunk's message index for one channel."""
        pos, n = c.index[cid]
        return np.frombuffer(self.pread(n, pos), dtype="<u8").reshape(-1, 2)

    def message_channel(self, block: TopLevelMessage) -> int:
        return message_channel(self.pread, block[0])

    def counts(self, c: Chunk) -> dict[int, int]:
        """Messages per channel id in a chunk."""
        if c.indexed and not self.damaged(c):
            return {cid: n // MESSAGE_INDEX_ENTRY for cid, (_, n) in c.index.items()}
        return {cid: len(p) for cid, p in self.walk(c, None).items()}


class Prefetch:
    """Decompresses some chunks in a helper thread while the caller reads the others
    (zstandard and zlib release the GIL, so on two cores the chunks of a channel's first read
    are decompressed about twice as fast). The caller takes them in the order given; at most
    ``ahead`` finished ones wait to be taken, and an error is raised where it is taken."""

    def __init__(self, file: McapFile, chunks: list[Chunk], ahead: int = 2) -> None:
        self._file, self._todo, self._ahead = file, chunks, ahead
        self.offsets = {c.offset for c in chunks}
        self._done: dict[int, bytes | BaseException] = {}
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="positioner-decompress",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for c in self._todo:
            with self._cv:
                while len(self._done) >= self._ahead and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
            try:
                raw: bytes | BaseException = self._file.decompress(c)
            except BaseException as e:  # noqa: BLE001 - raised in the caller, where taken
                raw = e
            with self._cv:
                self._done[c.offset] = raw
                self._cv.notify_all()
            if isinstance(raw, BaseException):
                return

    def take(self, c: Chunk) -> bytes:
        with self._cv:
            while c.offset not in self._done:
                self._cv.wait()
            raw = self._done.pop(c.offset)
            self._cv.notify_all()
        if isinstance(raw, BaseException):
            raise raw
        return raw

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join()


__all__ = ["Block", "McapFile", "Prefetch", "TopLevelMessage"]
