"""Repair a damaged or truncated recording (DESIGN.md section 8).

A killed logger leaves ``<run>.mcap.part``: complete chunks, no summary; a bad disk or a copy
cut short leaves worse. ``recover`` salvages every record it can trust -- schemas verbatim,
channels, metadata, messages with their times and sequence numbers -- into a finalised,
indexed MCAP that every MCAP tool reads. It parses records with the reader's record layer
(``mcap_records``: the same framing, record and chunk parsers) but scans the file itself
instead of going through ``Recording``, because it must go on where the reader rightly stops:

- a chunk that is torn, does not decompress or fails its CRC gives back what ``salvage``
  vouches for (the blocks before the damage, each record checked; a chunk whose length
  fields are wrong or whose one wrong byte the CRC locates, whole); what it held beyond is
  counted as lost from the message indexes that follow it, when they are readable;
- where a record is garbage (a flipped length or opcode), the scan looks for the next record
  that parses exactly and goes on from there; the bytes in between are counted;
- a record cut short at the end of the file (a torn tail) ends the scan, after what a torn
  chunk there still gives back.

The copy is written under ``<dst>.recovering`` and renamed into place, so ``dst`` is either
the old file or the complete new one. Recovering in place (``dst == src``) is safe: the
source stays mapped while the copy is written elsewhere.
"""

from __future__ import annotations

import dataclasses
import mmap
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypedDict

import numpy as np

from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.mcap_records import (
    CHUNK_HEAD,
    COMPRESSION_NAME_MAX,
    DATA_END_LENGTH,
    FOOTER_LENGTH,
    HEAD,
    KNOWN_OPCODES,
    MAGIC,
    MESSAGE_FIXED,
    RECORD_HEAD,
    RECORD_NAMES,
    ChannelRecord,
    Chunk,
    ChunkError,
    MetadataRecord,
    Opcode,
    Read,
    SchemaRecord,
    chunk_data,
    chunk_records,
    locate_chunk,
    message_at,
    message_channel,
    message_index,
    mmap_reader,
    parse_record,
)
from positioner.datasets.salvage import (
    PAGE,
    RecordCheck,
    Salvaged,
    locate_loose,
    salvage_chunk,
)
from positioner.datasets.seq_stats import SeqCounts

# records the resync looks for: they parse exactly, so garbage rarely passes for one
_RESYNC_OPS = np.array([Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK,
                        Opcode.METADATA, Opcode.DATA_END], dtype=np.uint8)
_RESYNC_BLOCK = 16 * 1024 * 1024


@dataclass
class _Skip:
    """A chunk left out: where, why, and how many messages it held (None: unknown)."""

    offset: int
    reason: str
    lost: int | None = None
    kept: int = 0  # messages salvaged from it (a chunk salvaged in part)


@dataclass
class _Salvage:
    """What the scan found and wrote, and what it had to leave."""

    messages: int = 0
    chunks: int = 0
    repaired: int = 0  # chunks whose one wrong byte the CRC located and recompression confirmed
    skipped: list[_Skip] = field(default_factory=list)
    orphans: int = 0  # messages on a channel whose channel record is lost
    bad_records: int = 0  # schema/channel/metadata records that do not parse
    garbage_bytes: int = 0  # bytes stepped over to the next record that parses
    tail_bytes: int = 0  # bytes of a record cut short at the end (the torn tail)
    complete: bool = False  # the data end record was reached
    metadata: int = 0


class _Copier:
    """Copies records into a RunWriter, mapping channel ids (the writer numbers its own)."""

    def __init__(self, writer: RunWriter, out: _Salvage) -> None:
        self.writer = writer
        self.out = out
        self.schemas: dict[int, SchemaRecord] = {}
        self.channels: dict[int, ChannelRecord] = {}
        self.ids: dict[int, int] = {}  # source channel id -> writer channel id
        self.top_level = 0  # messages found outside chunks (files of other writers)

    def record(self, op: int, body: bytes | memoryview) -> bool:
        """Copy a schema, channel or metadata record; False when it does not parse."""
        try:
            parsed = parse_record(op, body, exact=True)
        except ValueError:  # any parse failure means a corrupt record
            self.out.bad_records += 1
            return False
        if isinstance(parsed, SchemaRecord):
            self.schemas[parsed.id] = parsed
        elif isinstance(parsed, ChannelRecord):
            self.channels.setdefault(parsed.id, parsed)
            if parsed.id not in self.ids:
                s = self.schemas.get(parsed.schema_id)
                try:
                    self.ids[parsed.id] = self.writer.add_channel(
                        parsed.topic, s.name if s else "", s.encoding if s else "",
                        s.data if s else b"", parsed.message_encoding, parsed.metadata)
                except ValueError:  # a second channel of a topic, with another schema
                    self.out.bad_records += 1
                    return False
        elif isinstance(parsed, MetadataRecord):
            self.writer.metadata(parsed.name, parsed.metadata)
            self.out.metadata += 1
        return True

    def check(self, chunk: Chunk) -> RecordCheck:
        """The checks a salvaged record of ``chunk`` passes (salvage.RecordCheck)."""
        return RecordCheck.of(self.schemas, self.channels, chunk)

    def message(self, raw: bytes | mmap.mmap, pos: int) -> None:
        cid, seq, log, pub, data = message_at(raw, pos)
        new = self.ids.get(cid)
        if new is None:
            self.out.orphans += 1
            return
        self.writer.write(new, data, log, pub, seq)
        self.out.messages += 1


def _chunk_at(read: Read, pos: int, length: int) -> Chunk | None:
    """The chunk record at ``pos`` when its fields add up to its length exactly, else None."""
    try:
        return locate_chunk(read, pos, length, strict=True)
    except ValueError:
        return None


def _plausible(mm: mmap.mmap, pos: int, size: int, copier: _Copier, chain: bool = True
               ) -> bool:
    """Whether a record that parses exactly starts at ``pos``, followed by the end of the
    file or (``chain``) by another such record: the resync test. Compressed data passes for a
    record only by a long chance; for one followed by another, a longer one still."""
    op, length = RECORD_HEAD.unpack_from(mm, pos)
    end = pos + HEAD + length
    if end > size:
        return False
    read = mmap_reader(mm)
    if op == Opcode.CHUNK:
        ok = _chunk_at(read, pos, length) is not None
    elif op == Opcode.DATA_END:
        ok = length == DATA_END_LENGTH
    elif op == Opcode.MESSAGE:
        # only in files that hold top-level messages (ours never do: their messages are in
        # chunks); its channel must be known
        ok = copier.top_level > 0 and length >= MESSAGE_FIXED and \
            message_channel(read, pos) in copier.ids
    elif op == Opcode.MESSAGE_INDEX:
        ok = message_index(read, pos, length) is not None
    elif op in RECORD_NAMES:
        ok = _parses(mm, pos, op, length)
    else:
        ok = op in KNOWN_OPCODES
    if not ok or not chain or end == size:
        return ok
    return end + HEAD <= size and _plausible(mm, end, size, copier, chain=False)


def _torn_chunk(mm: mmap.mmap, pos: int, length: int, size: int) -> bool:
    """Whether the chunk record at ``pos``, running past the end of the file, was cut short
    (its header agrees with its length) rather than damaged."""
    if pos + HEAD + CHUNK_HEAD.size + COMPRESSION_NAME_MAX + 8 > size:
        return True  # too little left to tell: a tear
    return _chunk_at(mmap_reader(mm), pos, length) is not None


def _parses(mm: mmap.mmap, pos: int, op: int, length: int) -> bool:
    try:
        parse_record(op, mm[pos + HEAD:pos + HEAD + length], exact=True)
    except ValueError:  # any parse failure: not this record
        return False
    return True


def _resync(mm: mmap.mmap, start: int, size: int, copier: _Copier) -> int:
    """The offset of the next plausible record at or after ``start``, or ``size``."""
    arr = np.frombuffer(mm, dtype=np.uint8)
    a = start
    while a + HEAD <= size:
        b = min(size - 8, a + _RESYNC_BLOCK)  # candidates p in [a, b): p + 9 <= size
        # an opcode we want, then a length below 2**40 (its three top bytes zero)
        cand = (np.isin(arr[a:b], _RESYNC_OPS) & (arr[a + 6:b + 6] == 0)
                & (arr[a + 7:b + 7] == 0) & (arr[a + 8:b + 8] == 0))
        for p in (np.flatnonzero(cand) + a).tolist():
            if _plausible(mm, p, size, copier):
                return int(p)
        a = b
    return size


class SkippedChunk(TypedDict):
    offset: int
    reason: str
    lost: int | None  # its messages, from the message indexes after it; None: unknown
    kept: int  # its messages salvaged (a chunk salvaged in part)


class Recovered(TypedDict):
    """What ``recover`` kept and lost."""

    src: str
    dst: str
    truncated: bool  # the data end record was not reached
    messages: int  # copied
    counts: dict[str, int]  # messages copied per topic
    stats: dict[str, SeqCounts]  # per topic, as the writer counted them
    metadata: int
    chunks: int  # copied
    skipped_chunks: list[SkippedChunk]
    lost: int  # messages of skipped chunks, where their indexes said
    salvaged: int  # messages kept of chunks salvaged in part
    repaired: int  # chunks kept whole after their one wrong byte was changed back
    lost_unknown_chunks: int  # skipped chunks without a readable index
    orphans: int  # messages on a channel whose channel record is lost
    bad_records: int
    garbage_bytes: int
    tail_bytes: int
    missing: int  # samples missing by seq in what was copied


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str],
            progress: Callable[[float, float], None] | None = None) -> Recovered:
    """Rewrite what ``src`` holds into a finalised MCAP at ``dst``; returns what was kept and
    what was lost (see the module doc). ``progress(bytes done, bytes total)`` per chunk.

    Raises ValueError (one line naming the file) when ``src`` is not an MCAP file."""
    src, dst = Path(src), Path(dst)
    if src.is_dir():
        raise ValueError(f"{src}: is a directory, not a recording")
    with open(src, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise ValueError(f"{src}: empty file, not an MCAP recording")
        if size < len(MAGIC) or f.read(len(MAGIC)) != MAGIC:
            raise ValueError(f"{src}: not an MCAP file (no MCAP magic at the start)")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            out, stats = _copy(mm, size, dst, progress)
    return {"src": str(src), "dst": str(dst), "truncated": not out.complete,
            "messages": out.messages, "counts": {t: s["count"] for t, s in stats.items()},
            "stats": stats, "metadata": out.metadata, "chunks": out.chunks,
            "skipped_chunks": [{"offset": k.offset, "reason": k.reason,
                                "lost": None if k.lost is None else max(0, k.lost - k.kept),
                                "kept": k.kept} for k in out.skipped],
            "lost": sum(max(0, (k.lost or 0) - k.kept) for k in out.skipped),
            "salvaged": sum(k.kept for k in out.skipped), "repaired": out.repaired,
            "lost_unknown_chunks": sum(k.lost is None for k in out.skipped),
            "orphans": out.orphans, "bad_records": out.bad_records,
            "garbage_bytes": out.garbage_bytes, "tail_bytes": out.tail_bytes,
            "missing": sum(s["missing"] for s in stats.values())}


def _copy(mm: mmap.mmap, size: int, dst: Path, progress: Callable[[float, float], None] | None
          ) -> tuple[_Salvage, dict[str, SeqCounts]]:
    out = _Salvage()
    # bounded by size only: the wall-time flush of a live logger means nothing here
    writer = RunWriter(dst, part_path=f"{dst}.recovering", fsync=False,
                       flush_interval_s=3600.0)
    try:
        copier = _Copier(writer, out)
        _scan(mm, size, copier, out, progress)
        stats = writer.stats()
        # what the copy is (the catalog lists it as recovered, not as the run's own file)
        writer.metadata("recovered", {"messages": str(out.messages),
                                      "chunks_skipped": str(len(out.skipped))})
        writer.close()
    except BaseException:
        writer.abort()
        Path(writer.part_path).unlink(missing_ok=True)
        raise
    return out, stats


def _scan(mm: mmap.mmap, size: int, copier: _Copier, out: _Salvage,
          progress: Callable[[float, float], None] | None) -> None:
    pos = len(MAGIC)
    prev = int(Opcode.HEADER)
    skip: _Skip | None = None  # the chunk just skipped: its message indexes count its loss
    read = mmap_reader(mm)
    while pos < size:
        if pos + HEAD > size:
            out.tail_bytes = size - pos
            return
        op, length = RECORD_HEAD.unpack_from(mm, pos)
        end = pos + HEAD + length
        if op == 0 and not any(mm[pos:min(size, pos + 4096)]):  # zero fill: the end
            out.tail_bytes = size - pos
            return
        if op not in KNOWN_OPCODES or end > size:
            if op == Opcode.CHUNK:  # torn, or its length altered: its data may still be whole
                got = _rescue(mm, pos, length, size, copier, out)
                if got is not None:
                    nxt, skip = got
                    if nxt >= size:
                        return
                    pos, prev = nxt, int(Opcode.CHUNK)
                    continue
            if op == Opcode.CHUNK and _torn_chunk(mm, pos, length, size):
                out.tail_bytes = size - pos
                return
            nxt = _resync(mm, pos + 1, size, copier)
            if nxt >= size and op in KNOWN_OPCODES:  # a record cut short: the torn tail
                out.tail_bytes = size - pos
                return
            if op == Opcode.CHUNK:
                out.skipped.append(_Skip(pos, "damaged length"))
            out.garbage_bytes += nxt - pos
            pos, prev, skip = nxt, 0, None
            continue
        kind = _classify(mm, pos, op, length, prev)
        if kind == Opcode.CHUNK:
            chunk = _chunk_at(read, pos, length)
            got = None if chunk is not None else _rescue(mm, pos, length, size, copier, out)
            if got is not None:  # a length field altered: the chunk's data said where it ends
                nxt, skip = got
                if nxt >= size:
                    return
                pos, prev = nxt, int(Opcode.CHUNK)
                continue
            if chunk is None:  # its length or header is damaged: find the next record
                out.skipped.append(_Skip(pos, "damaged header"))
                nxt = _resync(mm, pos + 1, size, copier)
                out.garbage_bytes += nxt - pos
                pos, prev, skip = nxt, 0, None
                continue
            skip = None if _copy_chunk(mm, chunk, copier, out) else out.skipped[-1]
            if progress is not None:
                progress(float(end), float(size))
        elif kind == Opcode.MESSAGE_INDEX:
            index = message_index(read, pos, length)
            if skip is not None and prev in (Opcode.CHUNK, Opcode.MESSAGE_INDEX) and index \
                    and index[1]:
                skip.lost = (skip.lost or 0) + index[1]
        elif kind in RECORD_NAMES:
            copier.record(kind, memoryview(mm)[pos + HEAD:end])
        elif kind == Opcode.MESSAGE:
            copier.top_level += 1
            copier.message(mm, pos)
        elif kind in (Opcode.DATA_END, Opcode.FOOTER):
            out.complete = True
            return
        elif kind < 0:
            out.bad_records += 1
        prev = max(0, kind)
        pos = end


def _classify(mm: mmap.mmap, pos: int, op: int, length: int, prev: int) -> int:
    """The record a top-level record at ``pos`` really is, checked against its layout: its
    opcode; CHUNK or MESSAGE_INDEX when a flipped opcode hides one (the chunk's CRC then
    vouches for its data); -1 for a record that fits no layout."""
    read = mmap_reader(mm)
    after_chunk = prev in (Opcode.CHUNK, Opcode.MESSAGE_INDEX)
    if op == Opcode.CHUNK:
        return op  # (its header is checked where it is copied)
    if op == Opcode.MESSAGE_INDEX and message_index(read, pos, length) is not None:
        return op
    if op == Opcode.MESSAGE and length >= MESSAGE_FIXED and not (
            after_chunk and message_index(read, pos, length) is not None):
        return op
    if op in RECORD_NAMES and _parses(mm, pos, op, length):
        return op
    if (op == Opcode.DATA_END and length == DATA_END_LENGTH) \
            or (op == Opcode.FOOTER and length == FOOTER_LENGTH) \
            or (op == Opcode.HEADER and pos == len(MAGIC)):
        return op
    if _chunk_at(read, pos, length) is not None:
        return Opcode.CHUNK
    if after_chunk and message_index(read, pos, length) is not None:
        return Opcode.MESSAGE_INDEX
    if op in (Opcode.CHUNK_INDEX, Opcode.ATTACHMENT, Opcode.ATTACHMENT_INDEX,
              Opcode.STATISTICS, Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET):
        return op  # not copied, so not checked
    return -1


def _copy_chunk(mm: mmap.mmap, chunk: Chunk, copier: _Copier, out: _Salvage) -> bool:
    """Copy a chunk's records; when it is corrupt (it does not decompress, its size or CRC
    differ, a record inside breaks its framing), copy what ``salvage`` vouches for instead.
    False (the chunk listed as skipped, with what was kept of it) unless all was kept."""
    data = mm[chunk.data_offset:chunk.data_offset + chunk.data_length]
    try:
        raw = chunk_data(chunk, data)
        records = list(chunk_records(chunk, raw))  # all or none: each is checked first
    except ChunkError as e:
        s = _salvage(mm, chunk, data, copier)
        _copy_records(s.raw, copier, out)
        return _account(chunk, s, e.reason, out)
    _copy_records(raw, copier, out, records)
    out.chunks += 1
    return True


def _salvage(mm: mmap.mmap, chunk: Chunk, data: bytes, copier: _Copier) -> Salvaged:
    before = mm[max(0, chunk.data_offset - PAGE):chunk.data_offset]
    return salvage_chunk(chunk, data, copier.check(chunk), before)


def _copy_records(raw: bytes, copier: _Copier, out: _Salvage,
                  records: list[tuple[int, int, int]] | None = None) -> int:
    """Copy the messages, schemas and channels of a chunk's records; returns the messages."""
    before = out.messages
    for op, p, length in records if records is not None else chunk_records(Chunk(
            0, 0, 0, "", 0, 0), raw):
        if op == Opcode.MESSAGE:
            copier.message(raw, p)
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
            copier.record(op, memoryview(raw)[p + HEAD:p + HEAD + length])
    return out.messages - before


def _account(chunk: Chunk, s: Salvaged, reason: str, out: _Salvage) -> bool:
    """Count a salvaged chunk: whole (verified, perhaps repaired), or listed with what it
    kept. True when nothing of it was lost."""
    kept = sum(op == Opcode.MESSAGE for op, _, _ in chunk_records(chunk, s.raw))
    if s.verified:
        out.chunks += 1
        out.repaired += s.repaired >= 0
        return True
    out.skipped.append(_Skip(chunk.offset, reason if not kept else f"{reason}, salvaged in part",
                             kept=kept))
    return False


def _rescue(mm: mmap.mmap, pos: int, length: int, size: int, copier: _Copier,
            out: _Salvage) -> tuple[int, _Skip | None] | None:
    """A chunk record whose length fields disagree or that the file ends inside: its header
    parsed from its own fields, its data taken to where its inner length, its record length
    or the end of the file says, the first that the CRC verifies, else the one that gives
    most. Returns where the scan goes on and the chunk's skip entry (None: kept whole), or
    None when no chunk header is there."""
    found = locate_loose(mmap_reader(mm), pos, size)
    if found is None:
        return None
    data_at = found.data_offset
    inner = int.from_bytes(mm[data_at - 8:data_at], "little")
    extents = [e for e in dict.fromkeys((inner, pos + HEAD + length - data_at, size - data_at))
               if 0 <= e <= size - data_at]
    best: tuple[Chunk, Salvaged, int] | None = None
    for extent in extents:
        chunk = dataclasses.replace(found, data_length=extent)
        s = _salvage(mm, chunk, mm[data_at:data_at + extent], copier)
        if s.verified:
            best = (chunk, s, data_at + (s.frame_length or extent))
            break
        if best is None or len(s.raw) > len(best[1].raw):
            best = (chunk, s, size)  # not verified: where it ends is not known
    if best is None:
        return None
    chunk, s, nxt = best
    _copy_records(s.raw, copier, out)
    reason = "torn" if pos + HEAD + length > size else "damaged length"
    whole = _account(chunk, s, s.reason if s.reason == "torn" else reason, out)
    if not whole and nxt >= size:
        if not s.raw:  # nothing of it: a torn tail, as before
            out.skipped.pop()
            out.tail_bytes = size - pos
        elif pos + HEAD + length <= size:  # its end is unknown: find the next record
            nxt = _resync(mm, data_at + 1, size, copier)
            out.garbage_bytes += nxt - data_at
    return nxt, (None if whole else out.skipped[-1] if out.skipped else None)


__all__ = ["Recovered", "SkippedChunk", "recover"]
