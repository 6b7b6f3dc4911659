"""The fast recording reader (DESIGN.md sections 3 and 8): a recording's channels as numpy
columns, its JSON channels decoded, its messages in file or log-time order.

It stands on MCAP's layers: ``mcap_records`` (opcodes, record framing, the chunk parser),
``mcap_stream`` (the forward scan of a file's top-level records, chunks decompressed once and
kept) and ``mcap_columns`` (fixed-layout records gathered into columns). ``recover`` shares
the record layer and scans damaged files its own way.

``read(topic)`` decompresses only the chunks whose message indexes name the channel and
gathers that channel's records straight into arrays allocated once at the channel's length
(the message indexes give the counts); chunks without a usable index are walked record by
record instead. ``stamps(topic)`` is the same pass keeping only each message's ``stamp_ns``,
``seq`` and log time. The chunks ``read``, ``stamps`` and ``json`` decompress are kept for
the next channel read, up to ``cache_bytes`` of them.

A chunk that is torn or fails its CRC is salvaged in memory (``salvage``): its reads give the
records salvage vouches for, found by walking them (its message indexes name records it no
longer has), and ``damage()`` says per chunk and topic what was kept and lost, and when.
"""

from __future__ import annotations

import heapq
import os
from collections.abc import Iterable, Iterator, Mapping
from types import TracebackType

import numpy as np

from positioner.datasets.codec import JSON_SCHEMAS, Codec, Json, codec, decode_json
from positioner.datasets.mcap_columns import gather
from positioner.datasets.mcap_records import (
    HEAD,
    MESSAGE_HEAD,
    MESSAGE_PREFIX,
    RECORD_HEAD,
    ChannelRecord,
    Chunk,
    MessageRecord,
    Opcode,
    SchemaRecord,
    message_at,
)
from positioner.datasets.mcap_stream import Block, McapFile, Prefetch
from positioner.datasets.schema import SPECS

_MESSAGE_NAMES = {**{s.full_name: s.name for s in SPECS.values()},
                  **{schema_name: name for name, (schema_name, _) in JSON_SCHEMAS.items()}}

# what read() and stamps() keep of decompressed chunks by default (a 60 s run at 1 kHz is
# ~50 MB of chunks, a 10-minute one ~500 MB)
CACHE_BYTES = 1 << 30
# from this many chunks still to decompress on, a read decompresses every other one in a helper
# thread (more than one core); 0 turns that off
PREFETCH_CHUNKS = 3 if (os.cpu_count() or 1) > 1 else 0
# what ``batches`` decompresses at a time (chunks of ~1-4 MB: a few dozen of them)
BATCH_BYTES = 16 << 20


class Recording:
    """A recording on disk, complete or truncated; a context manager closing its file.

    ``schemas`` and ``channels`` are its schema and channel records by id. ``cache_bytes``:
    how much of the chunks that ``read`` and ``stamps`` decompress is kept for the next
    channel read (0: none); ``close`` releases them."""

    def __init__(self, path: str | os.PathLike[str], cache_bytes: int = CACHE_BYTES) -> None:
        self._file = McapFile(path, cache_bytes)
        self.path = self._file.path
        self.truncated = self._file.truncated
        self.schemas: dict[int, SchemaRecord] = self._file.schemas
        self.channels: dict[int, ChannelRecord] = self._file.channels
        self._blocks = self._file.blocks
        # sample payloads read() and stamps() skipped as undecodable: (block, record) places
        self._bad_records: set[tuple[int, int]] = set()

    def close(self) -> None:
        self._file.close()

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

    def _bad(self, what: str) -> ValueError:
        return self._file.bad(what)

    def _chunks(self) -> Iterator[Chunk]:
        return self._file.chunks()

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
        return {k: dict(v) for k, v in self._file.metadata.items()}

    def counts(self) -> dict[str, int]:
        """Messages per topic actually present (complete chunks only)."""
        counts = dict.fromkeys(self.topics(), 0)
        for block in self._blocks:
            per = (self._file.counts(block) if isinstance(block, Chunk)
                   else {self._file.message_channel(block): 1})
            for cid, n in per.items():
                if cid in self.channels:
                    counts[self.channels[cid].topic] += n
        return counts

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

    def batches(self, fields: Mapping[str, tuple[str, ...] | None],
                batch_bytes: int | None = None) -> Iterator[dict[str, dict[str, np.ndarray]]]:
        """The messages of several sample topics a few chunks at a time, in file order, for
        work whose memory must not grow with the recording (``analysis.windowed``): per
        batch of consecutive chunks (about ``batch_bytes`` decompressed), per topic the
        columns ``read`` gives (only ``fields`` of them, None: all) of that batch's messages
        (``batch_bytes`` default ``BATCH_BYTES``).
        Concatenated over the batches, a topic's columns are ``read``'s (the same records
        skipped). Each chunk is decompressed once and not kept (unless a read kept it)."""
        want = {t: (self._ids(t), self._sample_codec(t)) for t in fields}
        ids = set().union(*(i for i, _ in want.values()))
        batch: list[Block] = []
        size = 0
        limit = BATCH_BYTES if batch_bytes is None else batch_bytes

        chunks = [b for b in self._blocks if isinstance(b, Chunk) and b.offset not in
                  self._file.cache and (not b.indexed or ids & b.index.keys())]
        # every other chunk decompressed in a helper thread (two at most waiting), as read()
        ahead = (Prefetch(self._file, chunks[1::2])
                 if PREFETCH_CHUNKS and len(chunks) >= PREFETCH_CHUNKS else None)

        def flush() -> dict[str, dict[str, np.ndarray]]:
            raws = {b.offset: self._file.raw(b, ahead=ahead) for b in batch
                    if isinstance(b, Chunk)}
            out = {}
            for t, (_, cdc) in want.items():
                names = fields[t] or cdc.dtype.names or ()
                got = self._columns(t, cdc, tuple(n for n in names if n != "log_time_ns"),
                                    blocks=batch, raws=raws)
                out[t] = got if fields[t] is None or "log_time_ns" in (fields[t] or ()) \
                    else {k: v for k, v in got.items() if k != "log_time_ns"}
            return out

        try:
            for block in self._blocks:
                if isinstance(block, Chunk):
                    if block.indexed and not ids & block.index.keys():
                        continue
                    batch.append(block)
                    size += block.uncompressed_size
                elif self._file.message_channel(block) in ids:
                    batch.append(block)
                if size >= limit:
                    yield flush()
                    batch, size = [], 0
            if batch:
                yield flush()
        finally:
            if ahead is not None:
                ahead.close()

    def _columns(self, topic: str, cdc: Codec, names: tuple[str, ...],
                 blocks: list[Block] | None = None, raws: dict[int, bytes] | None = None
                 ) -> dict[str, np.ndarray]:
        """The fields ``names`` and ``log_time_ns`` of every message of a topic, file order
        (of ``blocks`` only, when given, their chunks decompressed already in ``raws``).

        Two passes: the record offsets of every block first (from the message indexes, without
        decompressing; a chunk without one is walked), so each column is allocated once at
        its full length; then each block's records are gathered straight into their rows."""
        ids = self._ids(topic)
        raws = raws or {}
        plan: list[tuple[Block, np.ndarray]] = []
        for block in self._blocks if blocks is None else blocks:
            if isinstance(block, Chunk):
                if block.indexed:
                    if ids & block.index.keys():
                        plan.append((block, self._indexed_offsets(block, ids)))
                else:
                    have = raws.get(block.offset)
                    found = self._file.walk(block, ids, have if have is not None
                                            else self._file.raw(block, keep=True))
                    plan.append((block, np.array(sorted(p for ps in found.values() for p in ps),
                                                 dtype=np.int64)))
            elif self._file.message_channel(block) in ids:
                plan.append((block, np.zeros(1, np.int64)))
        n = sum(len(offsets) for _, offsets in plan)
        out = {name: np.empty((n, *cdc.dtype[name].shape), cdc.dtype[name].base)
               for name in names}
        log = np.empty(n, np.uint64)
        bad: list[int] = []  # rows (of the output) whose payload does not decode
        dropped: list[int] = []  # rows of records lost in a damaged chunk
        places: list[tuple[int, int]] = []  # and their (block, record) places
        at = 0
        # chunks still to decompress: every other one in a helper thread
        todo = [b for b, offsets in plan if isinstance(b, Chunk) and len(offsets)
                and b.offset not in self._file.cache and b.offset not in raws]
        ahead = (Prefetch(self._file, todo[1::2])
                 if PREFETCH_CHUNKS and len(todo) >= PREFETCH_CHUNKS else None)
        try:
            for block, offsets in plan:
                if not len(offsets):
                    continue
                if isinstance(block, Chunk):
                    have = raws.get(block.offset)
                    raw = have if have is not None else self._file.raw(block, keep=True,
                                                                       ahead=ahead)
                    where = block.offset
                else:
                    raw, where = self._file.pread(HEAD + block[1], block[0]), block[0]
                k = len(offsets)
                if isinstance(block, Chunk) and self._file.damaged(block):
                    # salvaged in part: its own records, not its message indexes, say which
                    found = self._file.walk(block, ids, raw)
                    got = np.array(sorted(p for ps in found.values() for p in ps), np.int64)
                    dropped.extend(range(at + len(got), at + k))
                    offsets = got
                rows = slice(at, at + len(offsets))
                if not len(offsets):
                    at += k
                    continue
                try:
                    skipped = gather(np.frombuffer(raw, np.uint8), offsets, ids, cdc,
                                     f"chunk at offset {where}", names,
                                     {name: col[rows] for name, col in out.items()}, log[rows])
                except ValueError as e:
                    raise self._bad(str(e)) from None
                bad.extend(at + i for i in skipped)
                places.extend((where, int(offsets[i])) for i in skipped)
                at += k
        finally:
            if ahead is not None:
                ahead.close()
        out["log_time_ns"] = log
        if bad or dropped:  # payloads that are not this channel's message: skipped, counted;
            keep = np.ones(n, dtype=bool)  # and the rows a salvaged chunk did not give back
            keep[bad + dropped] = False
            out = {k: v[keep] for k, v in out.items()}
            self._bad_records.update(places)
        return out

    def _indexed_offsets(self, c: Chunk, ids: set[int]) -> np.ndarray:
        arrays = [self._file.index_entries(c, cid)[:, 1].astype(np.int64)
                  for cid in ids & c.index.keys()]
        offsets = np.concatenate(arrays)
        offsets = offsets if len(arrays) == 1 and (np.diff(offsets) > 0).all() \
            else np.sort(offsets)
        if len(offsets) and offsets[0] < 0:  # past 2**63 as a u64: not an offset of this chunk
            raise self._bad(f"chunk at offset {c.offset}: message index does not match its "
                            "records")
        return offsets

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """Every message (of the given topics) as (topic, log_time_ns, payload), file order."""
        for cid, _seq, log, _pub, data in self.records(topics):
            yield self.channels[cid].topic, log, data

    def records(self, topics: Iterable[str] | None = None) -> Iterator[MessageRecord]:
        """(channel id, sequence, log time, publish time, payload) in file order."""
        ids = None if topics is None else set().union(*(self._ids(t) for t in topics))
        for block in self._blocks:
            yield from self._block_records(block, ids)

    def _block_records(self, block: Block, ids: set[int] | None, by_time: bool = False,
                       keep: bool = False) -> list[MessageRecord]:
        """The records of one chunk (or one top-level message) of the given channels, in file
        order or (``by_time``) stably sorted by log time. An indexed chunk's records are found
        from its message indexes; others are walked. ``keep``: cache the chunk."""
        if not isinstance(block, Chunk):
            rec = message_at(self._file.pread(HEAD + block[1], block[0]), 0)
            return [rec] if ids is None or rec[0] in ids else []
        if ids is not None and block.indexed and not ids & block.index.keys():
            return []
        raw = self._file.raw(block, keep=keep)
        if not block.indexed or self._file.damaged(block):
            found = self._file.walk(block, ids, raw)
            recs = [message_at(raw, pos) for pos in sorted(p for ps in found.values()
                                                             for p in ps)]
            return sorted(recs, key=lambda r: r[2]) if by_time else recs
        want = set(block.index) if ids is None else ids & block.index.keys()
        entries = np.concatenate([self._file.index_entries(block, c) for c in sorted(want)])
        # (log time, offset) pairs of the message indexes: sorted without touching the
        # records; then one short Python step per record, so a thread reading ahead (replay)
        # never holds the GIL for long (numpy over a chunk's unaligned record heads did, ms)
        order = (np.lexsort((entries[:, 1], entries[:, 0])) if by_time
                 else np.argsort(entries[:, 1], kind="stable"))
        out = []
        size = len(raw)
        for pos in entries[order, 1].tolist():
            if pos + MESSAGE_PREFIX <= size:
                op, length = RECORD_HEAD.unpack_from(raw, pos)
                cid, seq, log, pub = MESSAGE_HEAD.unpack_from(raw, pos + HEAD)
                end = pos + HEAD + length
                if op == Opcode.MESSAGE and end <= size and cid in want:
                    out.append((cid, seq, log, pub, raw[pos + MESSAGE_PREFIX:end]))
                    continue
            raise self._bad(f"chunk at offset {block.offset}: message index does not match "
                            "its records")
        return out

    def records_by_time(self, topics: Iterable[str] | None = None
                        ) -> Iterator[MessageRecord]:
        """``records`` in log-time order (file order among equal times), a chunk at a time.

        Chunks are opened in order of their first log time and their messages merged; a
        message goes out once no chunk still closed can hold an earlier one, so memory holds
        only the chunks whose time spans overlap (an in-process run writes a block of samples
        per channel, so neighbouring chunks do overlap), never the whole file.
        """
        ids = None if topics is None else set().union(*(self._ids(t) for t in topics))
        spans = []  # (first log time, file order, block)
        for order, block in enumerate(self._blocks):
            if isinstance(block, Chunk):
                if ids is not None and block.indexed and not ids & block.index.keys():
                    continue
                start = block.start_ns if block.end_ns >= block.start_ns else 0
            else:
                start = int(MESSAGE_HEAD.unpack(self._file.pread(MESSAGE_HEAD.size,
                                                                 block[0] + HEAD))[2])
            spans.append((start, order, block))
        spans.sort(key=lambda s: (s[0], s[1]))
        # one heap entry per open block: (log time of its next record, file order, index of
        # that record, the block's records sorted by log time)
        heap: list[tuple[int, int, int, list[MessageRecord]]] = []
        for start, order, block in spans:
            yield from _merge_before(heap, start)
            recs = self._block_records(block, ids, by_time=True)
            if recs:
                heapq.heappush(heap, (recs[0][2], order, 0, recs))
        yield from _merge_before(heap, None)

    def json(self, topic: str) -> list[Json]:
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

    def damage(self) -> list[Json]:
        """The chunks salvaged in part, each with what it kept and lost per topic: ``kept``,
        ``lost`` (from the chunk's message indexes; None when it had none, e.g. a torn chunk)
        and the log-time span ``from_ns``-``to_ns`` of what was lost. Every chunk is checked
        once for this: those no read has decompressed yet are decompressed now."""
        f = self._file
        for c in list(f.chunks()):
            if not f.checked(c):
                f.raw(c)
        out: list[Json] = []
        for c in f.chunks():
            got = f.damage.get(c.offset)
            if got is None:
                continue
            s, reason = got
            found = f.walk(c, None, s.raw)
            channels: dict[str, Json] = {}
            for cid in sorted(set(found) | set(c.index) | set(self.channels)):
                if cid not in self.channels:
                    continue
                kept = found.get(cid, [])
                last = message_at(s.raw, kept[-1])[2] if kept else c.start_ns
                if c.index:
                    if cid not in c.index:
                        continue
                    entries = f.index_entries(c, cid)
                    lost_at = entries[entries[:, 1] >= len(s.raw), 0]
                    if not len(lost_at):
                        continue
                    lost: int | None = len(lost_at)
                    span = (int(lost_at.min()), int(lost_at.max()))
                else:  # no index (a torn chunk): the sample channels, up to its end time
                    if last >= c.end_ns or self.topics()[self.channels[cid].topic] not in SPECS:
                        continue
                    lost, span = None, (int(last), int(c.end_ns))
                channels[self.channels[cid].topic] = {"kept": len(kept), "lost": lost,
                                                      "from_ns": span[0], "to_ns": span[1]}
            losses = [ch["lost"] for ch in channels.values()]
            out.append({"offset": c.offset, "reason": reason, "kept_until": s.where,
                        "kept": sum(len(v) for v in found.values()),
                        "lost": None if None in losses else sum(losses), "topics": channels})
        return out

    def repaired(self) -> list[int]:
        """Offsets of the chunks read whole after one wrong byte was changed back (its place
        named by the chunk's CRC, the fix confirmed by recompressing it to the file's bytes)."""
        return sorted(self._file.repaired)

    def start_ns(self) -> int:
        """The earliest log time the chunk headers name (0 without chunks)."""
        return min((c.start_ns for c in self._file.chunks()), default=0)

    def __repr__(self) -> str:
        state = "truncated" if self.truncated else "complete"
        return f"Recording({str(self.path)!r}, {len(self.channels)} channels, {state})"


def _merge_before(heap: list[tuple[int, int, int, list[MessageRecord]]],
                  bound: int | None) -> Iterator[MessageRecord]:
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


__all__ = ["BATCH_BYTES", "CACHE_BYTES", "PREFETCH_CHUNKS", "Recording"]
