"""The fast recording reader (DESIGN.md sections 3 and 8).

One forward scan of the top-level records from the start of the file finds the schemas,
channels, metadata, chunks and the message indexes that follow each chunk; the scan stops
cleanly at the first incomplete record, so a truncated ``.part`` file of a killed logger reads
up to its last complete chunk (``truncated`` is then True). The summary section is not needed.

``read(topic)`` decompresses only the chunks whose message indexes name the channel, gathers
that channel's message records (header and payload) with numpy fancy indexing into an
(N, record size) byte matrix per chunk and reads its columns through one structured dtype
straight into arrays allocated once at the channel's length (the message indexes give the
counts) -- no Python work per message; payloads off the fixed layout go through
``Codec.decode_rows``. Chunks without a usable index (the last chunk of a truncated file,
files from other writers) are walked record by record instead. ``stamps(topic)`` is the same
pass keeping only each message's ``stamp_ns``, ``seq`` and log time.

Every chunk holds every channel (the logger interleaves them), so an analysis reading several
channels would decompress each chunk once per channel: ``read`` and ``stamps`` keep the
chunks they decompress, up to ``cache_bytes`` of them (the first that fit, none evicted: for
repeated front-to-back passes that keeps a fixed share hot, where least-recently-used would
keep none), and each chunk's CRC is checked once, the first time it is decompressed.
"""

from __future__ import annotations

import heapq
import os
import struct
import threading
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import zstandard
from numpy.lib.stride_tricks import sliding_window_view

from positioner.datasets.codec import JSON_SCHEMAS, Codec, codec, decode_json
from positioner.datasets.schema import SPECS

MAGIC = b"\x89MCAP0\r\n"


class Opcode:
    """The MCAP record opcodes this reader meets (the spec's numbers; ``mcap.opcode`` is not
    imported: its package costs more to import than a short recording takes to read)."""

    HEADER = 0x01
    FOOTER = 0x02
    SCHEMA = 0x03
    CHANNEL = 0x04
    MESSAGE = 0x05
    CHUNK = 0x06
    MESSAGE_INDEX = 0x07
    METADATA = 0x0C
    DATA_END = 0x0F


_RECORD_NAMES = {Opcode.SCHEMA: "schema", Opcode.CHANNEL: "channel",
                 Opcode.METADATA: "metadata"}


@dataclass(frozen=True)
class Schema:
    """A schema record (the fields of ``mcap.records.Schema``)."""

    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class Channel:
    """A channel record (the fields of ``mcap.records.Channel``)."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


class _Cursor:
    """Reads the fields of one record body; overrunning it is an error."""

    def __init__(self, body: bytes) -> None:
        self.body, self.pos = body, 0

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.body):
            raise ValueError(f"{n} bytes wanted at {self.pos} of a {len(self.body)}-byte body")
        out = self.body[self.pos:self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return int(struct.unpack("<H", self.take(2))[0])

    def u32(self) -> int:
        return int(struct.unpack("<I", self.take(4))[0])

    def string(self) -> str:
        return self.take(self.u32()).decode()

    def map(self) -> dict[str, str]:
        end = self.pos + self.u32()
        if end > len(self.body):
            raise ValueError("map overruns the record")
        out = {}
        while self.pos < end:
            key = self.string()
            out[key] = self.string()
        return out


_HEAD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression len
_MSG_HEAD = struct.Struct("<HIQQ")
# A message record: opcode, length, channel, sequence, log time, publish time, then the data.
_MSG_DTYPE = np.dtype([("op", "u1"), ("len", "<u8"), ("channel", "<u2"), ("seq", "<u4"),
                       ("log", "<u8"), ("pub", "<u8")])
_MSG_HDR = _MSG_DTYPE.itemsize  # 31
_MESSAGE_NAMES = {**{s.full_name: s.name for s in SPECS.values()},
                  **{schema_name: name for name, (schema_name, _) in JSON_SCHEMAS.items()}}


@dataclass
class _Chunk:
    """A complete chunk record, located but not yet decompressed."""

    offset: int  # of the record
    data_offset: int
    data_length: int
    compression: str
    uncompressed_size: int
    crc: int
    index: dict[int, tuple[int, int]] = field(default_factory=dict)  # channel -> (pos, length)
    indexed: bool = False  # True when its message indexes are known complete
    start_ns: int = 0  # earliest and latest log time of its messages (the chunk header's)
    end_ns: int = 0
    verified: bool = False  # its size and CRC were checked once: not again on a re-read


# what read() and stamps() keep of decompressed chunks by default (a 60 s run at 1 kHz is
# ~50 MB of chunks, a 10-minute one ~500 MB)
CACHE_BYTES = 1 << 30
# from this many chunks still to decompress on, a read decompresses every other one in a helper
# thread (more than one core); 0 turns that off
PREFETCH_CHUNKS = 3 if (os.cpu_count() or 1) > 1 else 0


class _Prefetch:
    """Decompresses some chunks in a helper thread while the caller reads the others
    (zstandard and zlib release the GIL, so on two cores the chunks of a channel's first read
    are decompressed about twice as fast). The caller takes them in the order given; at most
    ``ahead`` finished ones wait to be taken, and an error is raised where it is taken."""

    def __init__(self, rec: Recording, chunks: list[_Chunk], ahead: int = 2) -> None:
        self._rec, self._todo, self._ahead = rec, chunks, ahead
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
                raw: bytes | BaseException = self._rec._decompress(c)
            except BaseException as e:  # noqa: BLE001 - raised in the caller, where taken
                raw = e
            with self._cv:
                self._done[c.offset] = raw
                self._cv.notify_all()
            if isinstance(raw, BaseException):
                return

    def take(self, c: _Chunk) -> bytes:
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


class Recording:
    """A recording on disk, complete or truncated; a context manager closing its file.

    ``cache_bytes``: how much of the chunks that ``read`` and ``stamps`` decompress is kept
    for the next channel read (0: none); ``close`` releases them."""

    def __init__(self, path: str | os.PathLike[str], cache_bytes: int = CACHE_BYTES) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_RDONLY)
        try:
            self._size = os.fstat(self._fd).st_size
            self.truncated = False
            # sample payloads read() and stamps() skipped as undecodable: (block, record) places
            self._bad_records: set[tuple[int, int]] = set()
            self._cache: dict[int, bytes] = {}  # chunk record offset -> its decompressed data
            self._cache_room = max(0, int(cache_bytes))
            self.schemas: dict[int, Schema] = {}
            self.channels: dict[int, Channel] = {}
            self._metadata: dict[str, dict[str, str]] = {}
            self._blocks: list[_Chunk | tuple[int, int]] = []  # chunks, or (pos, len) messages
            self._scan()
        except BaseException:
            self.close()
            raise

    # -- file access -----------------------------------------------------------------------
    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        self._cache = {}

    @property
    def undecodable(self) -> int:
        """Sample payloads ``read`` or ``stamps`` skipped because they do not decode (each
        counted once, however often its channel is read)."""
        return len(self._bad_records)

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_fd", -1) >= 0:
            self.close()

    def _pread(self, n: int, offset: int) -> bytes:
        if self._fd < 0:
            raise ValueError(f"{self.path}: recording is closed")
        out = os.pread(self._fd, n, offset)
        while len(out) < n:  # pread may return short on some file systems
            more = os.pread(self._fd, n - len(out), offset + len(out))
            if not more:
                raise ValueError(f"{self.path}: file shrank while reading")
            out += more
        return out

    def _bad(self, what: str) -> ValueError:
        return ValueError(f"{self.path}: {what}")

    # -- the scan --------------------------------------------------------------------------
    def _scan(self) -> None:
        if self._size < len(MAGIC) or self._pread(len(MAGIC), 0) != MAGIC:
            raise self._bad("not an MCAP file")
        pos, size = len(MAGIC), self._size
        last_chunk: _Chunk | None = None
        done = False
        while pos + 9 <= size:
            op, length = _HEAD.unpack(self._pread(9, pos))
            end = pos + 9 + length
            if op == 0 or end > size:  # zero fill or a record cut short: the end of the data
                self.truncated = True
                break
            if pos == len(MAGIC) and op != Opcode.HEADER:
                raise self._bad("not an MCAP file (no header record)")
            if op == Opcode.CHUNK:
                if last_chunk is not None:
                    last_chunk.indexed = bool(last_chunk.index)
                last_chunk = self._chunk_at(pos, length)
                self._blocks.append(last_chunk)
            elif op == Opcode.MESSAGE_INDEX:
                if last_chunk is not None:
                    (cid,) = struct.unpack("<H", self._pread(2, pos + 9))
                    last_chunk.index[cid] = (pos + 9 + 6, length - 6)
            else:
                if last_chunk is not None:
                    last_chunk.indexed = bool(last_chunk.index)
                    last_chunk = None
                if op == Opcode.MESSAGE:
                    self._blocks.append((pos, length))
                elif op == Opcode.DATA_END:
                    done = True
                    break
                elif op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA):
                    self._record(op, self._pread(length, pos + 9))
            pos = end
        else:
            self.truncated = True  # ran out of bytes before the data end record
        if done and last_chunk is not None:
            last_chunk.indexed = bool(last_chunk.index)
        if done:
            self.truncated = not self._has_footer()
        # channels inside chunks (other writers) or in an unindexed chunk: walk to find them
        wanted = {cid for c in self._chunks() for cid in c.index} - self.channels.keys()
        for c in list(self._chunks()):
            if not c.indexed or wanted - self.channels.keys():
                try:
                    self._walk(c, want=None)
                except ValueError:
                    if not (self.truncated and c is self._blocks[-1]):
                        raise
                    # a torn last chunk (e.g. power loss before fsync): treat as truncation
                    self._blocks.pop()

    def _has_footer(self) -> bool:
        if self._size < 8 + 9 + 20 + 8:
            return False
        tail = self._pread(9 + 20 + 8, self._size - 37)
        return tail[-8:] == MAGIC and tail[0] == Opcode.FOOTER

    def _chunk_at(self, pos: int, length: int) -> _Chunk:
        head = self._pread(min(length, 64), pos + 9)
        if len(head) < _CHUNK_HEAD.size:
            raise self._bad(f"chunk record at offset {pos} is too short")
        start_ns, end_ns, usize, crc, clen = _CHUNK_HEAD.unpack_from(head)
        c0 = _CHUNK_HEAD.size
        if len(head) < c0 + clen + 8:
            head = self._pread(c0 + clen + 8, pos + 9)
        compression = head[c0:c0 + clen].decode(errors="replace")
        (dlen,) = struct.unpack_from("<Q", head, c0 + clen)
        data_offset = pos + 9 + c0 + clen + 8
        if data_offset + dlen > pos + 9 + length:
            raise self._bad(f"chunk record at offset {pos} is corrupt (bad data length)")
        return _Chunk(pos, data_offset, dlen, compression, usize, crc, start_ns=start_ns,
                      end_ns=end_ns)

    def _record(self, op: int, body: bytes) -> None:
        r = _Cursor(body)
        try:
            if op == Opcode.SCHEMA:
                s = Schema(r.u16(), r.string(), r.string(), r.take(r.u32()))
                self.schemas[s.id] = s
            elif op == Opcode.CHANNEL:
                c = Channel(r.u16(), r.u16(), r.string(), r.string(), r.map())
                self.channels[c.id] = c
            elif op == Opcode.METADATA:
                name = r.string()
                self._metadata[name] = r.map()
        except Exception as e:  # noqa: BLE001 - any parse failure means a corrupt record
            raise self._bad(f"corrupt {_RECORD_NAMES[op]} record: {e}") from None

    def _chunks(self) -> Iterator[_Chunk]:
        return (b for b in self._blocks if isinstance(b, _Chunk))

    def _raw(self, c: _Chunk, keep: bool = False, ahead: _Prefetch | None = None) -> bytes:
        """The decompressed data of a chunk: from the cache, else decompressed (by ``ahead``
        if it has the chunk; with ``keep``, cached while the budget lasts)."""
        raw = self._cache.get(c.offset)
        if raw is None:
            raw = ahead.take(c) if ahead is not None and c.offset in ahead.offsets \
                else self._decompress(c)
            if keep and len(raw) <= self._cache_room:
                self._cache[c.offset] = raw
                self._cache_room -= len(raw)
        return raw

    def _decompress(self, c: _Chunk) -> bytes:
        data = self._pread(c.data_length, c.data_offset)
        try:
            if c.compression == "zstd":
                raw = zstandard.ZstdDecompressor().decompress(
                    data, max_output_size=c.uncompressed_size)
            elif c.compression == "lz4":
                import lz4.frame  # type: ignore[import-untyped]  # only other writers' files

                raw = lz4.frame.decompress(data)
            elif c.compression == "":
                raw = data
            else:
                raise self._bad(f"chunk at offset {c.offset}: unsupported compression "
                                f"{c.compression!r}")
        except (zstandard.ZstdError, RuntimeError) as e:
            raise self._bad(f"chunk at offset {c.offset} is corrupt: {e}") from None
        if len(raw) != c.uncompressed_size or (
                not c.verified and c.crc and zlib.crc32(raw) != c.crc):
            raise self._bad(f"chunk at offset {c.offset} is corrupt (size or CRC mismatch)")
        c.verified = True
        return raw

    def _walk(self, c: _Chunk, want: set[int] | None,
              raw: bytes | None = None) -> dict[int, list[int]]:
        """Record offsets of messages by channel in a chunk; registers schemas and channels."""
        raw = self._raw(c) if raw is None else raw
        out: dict[int, list[int]] = {}
        pos, size = 0, len(raw)
        while pos < size:
            if pos + 9 > size:
                raise self._bad(f"chunk at offset {c.offset} is corrupt (record overruns)")
            op, length = _HEAD.unpack_from(raw, pos)
            if pos + 9 + length > size:
                raise self._bad(f"chunk at offset {c.offset} is corrupt (record overruns)")
            if op == Opcode.MESSAGE:
                (cid,) = struct.unpack_from("<H", raw, pos + 9)
                if want is None or cid in want:
                    out.setdefault(cid, []).append(pos)
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                self._record(op, raw[pos + 9:pos + 9 + length])
            pos += 9 + length
        return out

    # -- queries ---------------------------------------------------------------------------
    def topics(self) -> dict[str, str]:
        """Topic -> message name (``HallSample``, ``json:event``, or the foreign schema name)."""
        out = {}
        for ch in self.channels.values():
            schema = self.schemas.get(ch.schema_id)
            name = schema.name if schema else ""
            out[ch.topic] = _MESSAGE_NAMES.get(name, name)
        return out

    def metadata(self) -> dict[str, dict[str, str]]:
        return {k: dict(v) for k, v in self._metadata.items()}

    def counts(self) -> dict[str, int]:
        """Messages per topic actually present (complete chunks only)."""
        counts = dict.fromkeys(self.topics(), 0)
        for block in self._blocks:
            if isinstance(block, _Chunk):
                per = ({cid: n // 16 for cid, (_, n) in block.index.items()} if block.indexed
                       else {cid: len(p) for cid, p in self._walk(block, None).items()})
            else:
                per = {self._message_channel(block): 1}
            for cid, n in per.items():
                if cid in self.channels:
                    counts[self.channels[cid].topic] += n
        return counts

    def _message_channel(self, block: tuple[int, int]) -> int:
        return int(struct.unpack("<H", self._pread(2, block[0] + 9))[0])

    def _ids(self, topic: str) -> set[int]:
        ids = {cid for cid, ch in self.channels.items() if ch.topic == topic}
        if not ids:
            raise self._bad(f"no topic {topic!r}; topics: {', '.join(sorted(self.topics()))}")
        return ids

    def read(self, topic: str) -> dict[str, np.ndarray]:
        """All messages of a sample topic as columns, plus ``log_time_ns``, in file order."""
        cdc = self._sample_codec(topic)
        return self._columns(topic, cdc, cdc.dtype.names or ())

    def stamps(self, topic: str) -> dict[str, np.ndarray]:
        """Every message of a sample topic, in file order, as ``stamp_ns`` (int64, the source
        clock), ``seq`` (uint64, the sample sequence number) and ``log_ns`` (uint64, the MCAP
        log time), without decoding the other fields: the rows ``read`` returns (the same
        undecodable payloads skipped), for message counts, sequence gaps and timing."""
        out = self._columns(topic, self._sample_codec(topic), ("stamp_ns", "seq"))
        return {"stamp_ns": out["stamp_ns"], "seq": out["seq"], "log_ns": out["log_time_ns"]}

    def _sample_codec(self, topic: str) -> Codec:
        self._ids(topic)
        name = self.topics()[topic]
        if name not in SPECS:
            raise self._bad(f"topic {topic!r} holds {name or 'unknown'} messages, not fixed-"
                            f"layout samples; use json() or messages()")
        return codec(name)

    def _columns(self, topic: str, cdc: Codec, names: tuple[str, ...]
                 ) -> dict[str, np.ndarray]:
        """The fields ``names`` and ``log_time_ns`` of every message of a topic, file order.

        Two passes: the record offsets of every block first (from the message indexes, without
        decompressing; a chunk without one is walked), so each column is allocated once at
        its full length; then each block's records are gathered straight into their rows."""
        ids = self._ids(topic)
        plan: list[tuple[_Chunk | tuple[int, int], np.ndarray]] = []
        for block in self._blocks:
            if isinstance(block, _Chunk):
                if block.indexed:
                    if ids & block.index.keys():
                        plan.append((block, self._indexed_offsets(block, ids)))
                else:
                    found = self._walk(block, ids, self._raw(block, keep=True))
                    plan.append((block, np.array(sorted(p for ps in found.values() for p in ps),
                                                 dtype=np.int64)))
            elif self._message_channel(block) in ids:
                plan.append((block, np.zeros(1, np.int64)))
        n = sum(len(offsets) for _, offsets in plan)
        out = {name: np.empty((n, *cdc.dtype[name].shape), cdc.dtype[name].base)
               for name in names}
        log = np.empty(n, np.uint64)
        bad: list[int] = []  # rows (of the output) whose payload does not decode
        places: list[tuple[int, int]] = []  # and their (block, record) places
        at = 0
        # chunks still to decompress: every other one in a helper thread
        todo = [b for b, offsets in plan if isinstance(b, _Chunk) and len(offsets)
                and b.offset not in self._cache]
        ahead = (_Prefetch(self, todo[1::2]) if PREFETCH_CHUNKS and len(todo) >= PREFETCH_CHUNKS
                 else None)
        try:
            for block, offsets in plan:
                if not len(offsets):
                    continue
                if isinstance(block, _Chunk):
                    raw, where = self._raw(block, keep=True, ahead=ahead), block.offset
                else:
                    raw, where = self._pread(9 + block[1], block[0]), block[0]
                k = len(offsets)
                rows = slice(at, at + k)
                skipped = self._gather(np.frombuffer(raw, np.uint8), offsets, ids, cdc, where,
                                       names, {name: col[rows] for name, col in out.items()},
                                       log[rows])
                bad.extend(at + i for i in skipped)
                places.extend((where, int(offsets[i])) for i in skipped)
                at += k
        finally:
            if ahead is not None:
                ahead.close()
        out["log_time_ns"] = log
        if bad:  # payloads that are not this channel's message: skipped, and counted
            keep = np.ones(n, dtype=bool)
            keep[bad] = False
            out = {k: v[keep] for k, v in out.items()}
            self._bad_records.update(places)
        return out

    def _index_entries(self, c: _Chunk, cid: int) -> np.ndarray:
        """(log time, record offset) pairs of a chunk's message index for one channel."""
        pos, n = c.index[cid]
        return np.frombuffer(self._pread(n, pos), dtype="<u8").reshape(-1, 2)

    def _indexed_offsets(self, c: _Chunk, ids: set[int]) -> np.ndarray:
        arrays = [self._index_entries(c, cid)[:, 1].astype(np.int64)
                  for cid in ids & c.index.keys()]
        offsets = np.concatenate(arrays)
        return offsets if len(arrays) == 1 and (np.diff(offsets) > 0).all() else np.sort(offsets)

    def _gather(self, raw: np.ndarray, offsets: np.ndarray, ids: set[int], cdc: Codec,
                where: int, names: tuple[str, ...], out: dict[str, np.ndarray],
                log: np.ndarray) -> list[int]:
        """Decode the message records at ``offsets`` of ``raw`` into the rows ``out`` (fields
        ``names``) and ``log`` (log times); returns the indices of payloads that do not decode
        (their rows are left as they are)."""
        if offsets.max() + _MSG_HDR > len(raw):
            raise self._bad(f"chunk at offset {where}: message index points past the chunk")
        # records at arbitrary offsets: index the first axis of a sliding-window view, so numpy
        # copies N x width bytes without building an N x width index array. Header and
        # payload in one such copy where the chunk holds a whole payload after every record
        # start (so always but for a short last one), read through one structured dtype.
        width = _MSG_HDR + cdc.size
        whole = bool(offsets.max() + width <= len(raw))
        if whole:
            block = sliding_window_view(raw, width)[offsets]
            heads = block.reshape(-1).view(_record_dtype(cdc))
            op, channel, length, times = (heads["_op"], heads["_channel"], heads["_len"],
                                          heads["_log"])
        else:
            heads = sliding_window_view(raw, _MSG_HDR)[offsets].reshape(-1).view(_MSG_DTYPE)
            op, channel, length, times = heads["op"], heads["channel"], heads["len"], heads["log"]
        ours = (channel == next(iter(ids))).all() if len(ids) == 1 else \
            np.isin(channel, list(ids)).all()
        if (op != Opcode.MESSAGE).any() or not ours:
            raise self._bad(f"chunk at offset {where}: message index does not match its records")
        sizes = length.astype(np.int64) - (_MSG_HDR - 9)
        if (offsets + _MSG_HDR + sizes > len(raw)).any():
            raise self._bad(f"chunk at offset {where}: message record overruns the chunk")
        log[:] = times
        bad: list[int] = []
        if whole and (sizes == cdc.size).all():  # (not whole: the last payload is short)
            rows = block[:, _MSG_HDR:]
            for name in names:
                out[name][:] = heads[name]
            # rows off the fixed layout (another serializer's encoding): decoded in full
            off = np.flatnonzero((rows[:, cdc._const_pos] != cdc._const_val).any(axis=1))
            if len(off):
                sub_bad: list[int] = []
                sub = cdc.decode_rows(rows[off], sub_bad)
                for name in names:
                    out[name][off] = sub[name]
                bad.extend(int(off[j]) for j in sub_bad)
        else:
            dec = cdc.decode_many([raw[o + _MSG_HDR:o + _MSG_HDR + n].tobytes()
                                   for o, n in zip(offsets.tolist(), sizes.tolist(),
                                                   strict=True)], bad)
            for name in names:
                out[name][:] = dec[name]
        return bad

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """Every message (of the given topics) as (topic, log_time_ns, payload), file order."""
        for cid, _seq, log, _pub, data in self.records(topics):
            yield self.channels[cid].topic, log, data

    def records(self, topics: Iterable[str] | None = None
                ) -> Iterator[tuple[int, int, int, int, bytes]]:
        """(channel id, sequence, log time, publish time, payload) in file order."""
        ids = None if topics is None else set().union(*(self._ids(t) for t in topics))
        for block in self._blocks:
            yield from self._block_records(block, ids)

    def _block_records(self, block: _Chunk | tuple[int, int], ids: set[int] | None,
                       by_time: bool = False, keep: bool = False
                       ) -> list[tuple[int, int, int, int, bytes]]:
        """The records of one chunk (or one top-level message) of the given channels, in file
        order or (``by_time``) stably sorted by log time. An indexed chunk's records are found
        from its message indexes; others are walked. ``keep``: cache the chunk (``_raw``)."""
        if not isinstance(block, _Chunk):
            rec = self._unpack(self._pread(9 + block[1], block[0]), 0)
            return [rec] if ids is None or rec[0] in ids else []
        if ids is not None and block.indexed and not ids & block.index.keys():
            return []
        raw = self._raw(block, keep=keep)
        if not block.indexed:
            found = self._walk(block, ids, raw)
            recs = [self._unpack(raw, pos) for pos in sorted(p for ps in found.values()
                                                             for p in ps)]
            return sorted(recs, key=lambda r: r[2]) if by_time else recs
        want = set(block.index) if ids is None else ids & block.index.keys()
        entries = np.concatenate([self._index_entries(block, c) for c in sorted(want)])
        # (log time, offset) pairs of the message indexes: sorted without touching the
        # records; then one short Python step per record, so a thread reading ahead (replay)
        # never holds the GIL for long (numpy over a chunk's unaligned record heads did, ms)
        order = (np.lexsort((entries[:, 1], entries[:, 0])) if by_time
                 else np.argsort(entries[:, 1], kind="stable"))
        out = []
        size = len(raw)
        for pos in entries[order, 1].tolist():
            if pos + _MSG_HDR <= size:
                op, length = _HEAD.unpack_from(raw, pos)
                cid, seq, log, pub = _MSG_HEAD.unpack_from(raw, pos + 9)
                end = pos + 9 + length
                if op == Opcode.MESSAGE and end <= size and cid in want:
                    out.append((cid, seq, log, pub, raw[pos + _MSG_HDR:end]))
                    continue
            raise self._bad(f"chunk at offset {block.offset}: message index does not match "
                            "its records")
        return out

    def records_by_time(self, topics: Iterable[str] | None = None
                        ) -> Iterator[tuple[int, int, int, int, bytes]]:
        """``records`` in log-time order (file order among equal times), a chunk at a time.

        Chunks are opened in order of their first log time and their messages merged; a
        message goes out once no chunk still closed can hold an earlier one, so memory holds
        only the chunks whose time spans overlap (an in-process run writes a block of samples
        per channel, so neighbouring chunks do overlap), never the whole file.
        """
        ids = None if topics is None else set().union(*(self._ids(t) for t in topics))
        spans = []  # (first log time, file order, block)
        for order, block in enumerate(self._blocks):
            if isinstance(block, _Chunk):
                if ids is not None and block.indexed and not ids & block.index.keys():
                    continue
                start = block.start_ns if block.end_ns >= block.start_ns else 0
            else:
                start = int(_MSG_HEAD.unpack(self._pread(_MSG_HEAD.size, block[0] + 9))[2])
            spans.append((start, order, block))
        spans.sort(key=lambda s: (s[0], s[1]))
        # one heap entry per open block: (log time of its next record, file order, index of
        # that record, the block's records sorted by log time)
        heap: list[tuple[int, int, int, list[tuple[int, int, int, int, bytes]]]] = []
        for start, order, block in spans:
            yield from _merge_before(heap, start)
            recs = self._block_records(block, ids, by_time=True)
            if recs:
                heapq.heappush(heap, (recs[0][2], order, 0, recs))
        yield from _merge_before(heap, None)

    @staticmethod
    def _unpack(raw: bytes, pos: int) -> tuple[int, int, int, int, bytes]:
        (length,) = struct.unpack_from("<Q", raw, pos + 1)
        cid, seq, log, pub = _MSG_HEAD.unpack_from(raw, pos + 9)
        return cid, seq, log, pub, raw[pos + _MSG_HDR:pos + 9 + length]

    def json(self, topic: str) -> list[dict[str, Any]]:
        """The decoded JSON messages of a topic (events, calibration), in file order."""
        ids = self._ids(topic)
        bad = [self.channels[c].message_encoding for c in ids
               if self.channels[c].message_encoding != "json"]
        if bad:
            raise self._bad(f"topic {topic!r} is {bad[0]}-encoded, not json; use read()")
        # the chunks kept: an analysis reads the events first, then the sample channels of
        # the same chunks (replay and recover, which stream whole files, keep none)
        return [decode_json(rec[4]) for block in self._blocks
                for rec in self._block_records(block, ids, keep=True)]

    def __repr__(self) -> str:
        state = "truncated" if self.truncated else "complete"
        return f"Recording({str(self.path)!r}, {len(self.channels)} channels, {state})"


@cache
def _record_dtype(cdc: Codec) -> np.dtype[Any]:
    """A whole message record of ``cdc``'s fixed layout: the header fields (``_op``,
    ``_len``, ``_channel``, ``_seq``, ``_log``, ``_pub``) and then the payload's fields."""
    fields = {f"_{n}": (dt, off) for n, (dt, off, *_) in (_MSG_DTYPE.fields or {}).items()}
    fields.update({n: (dt, _MSG_HDR + off) for n, (dt, off, *_) in
                   (cdc.dtype.fields or {}).items()})
    return np.dtype({"names": list(fields), "formats": [f[0] for f in fields.values()],
                     "offsets": [f[1] for f in fields.values()],
                     "itemsize": _MSG_HDR + cdc.size})


def _merge_before(heap: list[tuple[int, int, int, list[tuple[int, int, int, int, bytes]]]],
                  bound: int | None) -> Iterator[tuple[int, int, int, int, bytes]]:
    """Records of the open blocks in (log time, file order), those earlier than ``bound``
    (None: all); a block alone in the heap goes out without a heap operation per record."""
    while heap and (bound is None or heap[0][0] < bound):
        _, order, i, recs = heap[0]
        if len(heap) == 1:
            n = len(recs)
            while i < n and (bound is None or recs[i][2] < bound):
                yield recs[i]
                i += 1
            if i < n:
                heap[0] = (recs[i][2], order, i, recs)
            else:
                heap.clear()
            return
        yield recs[i]
        if i + 1 < len(recs):
            heapq.heapreplace(heap, (recs[i + 1][2], order, i + 1, recs))
        else:
            heapq.heappop(heap)


__all__ = ["CACHE_BYTES", "MAGIC", "Channel", "Recording", "Schema"]
