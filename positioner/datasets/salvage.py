"""Salvage inside a damaged chunk (DESIGN.md section 8): the records a torn or damaged chunk
still holds intact, and nothing that is not.

``mcap_records.chunk_data`` refuses a chunk whose data does not decompress or whose CRC
differs. ``salvage_chunk`` then takes the same compressed bytes apart block by block (zstd and
lz4 frames are sequences of blocks, each decoded as it comes) and keeps what it can vouch for:

- the frame ends and the CRC matches (a length field of the chunk record was altered, not its
  data): every record, verified;
- the frame ends, the CRC differs, and the CRC's syndrome names one byte that, changed back,
  makes the CRC match, makes the writer's compressor give back the file's compressed bytes
  but for one bit (the flip), and leaves every record passing its checks: the chunk
  repaired (``REPAIR_MAX_BYTES`` says how likely a wrong repair is, and bounds it). Most bit
  flips in zstd's raw literals decode without any error into one wrong byte: no check on the
  records could see them, so only the CRC can say where they are;
- the decoder fails in block k: the output of the blocks before it (the block just before
  too when it is a raw or RLE block, where damage reaching back into it decodes silently);
- the data is cut short (a torn chunk, the file ends inside it): every block that came whole;
- a 4 KiB page of zeros or a page equal to the one before it in the file (a lost or
  misdirected write) bounds the trusted blocks from above as well;
- it all decodes but the CRC differs, and a record fails its checks: the blocks before the
  one that record came from (and before the one ahead of it, when that one's tail decodes
  silently: damage reaching back into a zstd block's sequences fails their end check).

A CRC mismatch with no such place is damage that cannot be located: nothing of the chunk is
trusted. The trusted bytes are then framed record by record, and each record is checked
(``RecordCheck``): its framing, its channel known, its payload parsed by its channel's schema,
stamp and seq increasing within its channel. The first record that fails ends the salvage.
"""

from __future__ import annotations

import json
import operator
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np
import zstandard

from positioner.datasets.codec import JSON_SCHEMAS, codec, stamp_seq
from positioner.datasets.mcap_records import (
    CHUNK_HEAD,
    COMPRESSION_NAME_MAX,
    HEAD,
    MESSAGE_FIXED,
    MESSAGE_HEAD,
    RECORD_HEAD,
    ChannelRecord,
    Chunk,
    Opcode,
    Read,
    SchemaRecord,
    parse_record,
)
from positioner.datasets.schema import SPECS

_U64 = struct.Struct("<Q")
PAGE = 4096  # a disk page: the unit a lost or misdirected write damages
ZERO_RUN = 256  # zero bytes in a row that no zstd or lz4 stream of real data holds
# A repair changes back the one byte the CRC's syndrome names, when recompressing the result
# differs from the file in one bit. When the damage is something else that decodes silently,
# a wrong candidate turns up by chance (about 255 per 2**32 bytes of chunk), and passes the
# recompression test only if it lands in a raw literal with a one-bit change (8 of 255): up
# to 1 MiB at most about 1 in 1000 such chunks, before the record checks (measured: none in
# the damage corpus). Larger chunks are not repaired.
REPAIR_MAX_BYTES = 1 << 20
# the compressors whose output a repair is checked against: this package's writer
# (zstd level -3, mcap_io) and the mcap library's (zstd level 3, lz4 frame defaults)
ZSTD_LEVELS = (-3, 3)

_SAMPLE_NAMES = {s.full_name: s.name for s in SPECS.values()} | {s.name: s.name
                                                                 for s in SPECS.values()}
_JSON_NAMES = {schema_name for schema_name, _ in JSON_SCHEMAS.values()}


@dataclass
class Salvaged:
    """What ``salvage_chunk`` kept of a chunk: ``raw``, its records up to the end of the
    last one it trusts (whole records only), and how far the trust goes."""

    raw: bytes
    verified: bool  # the chunk's CRC vouches for every record (``repaired``: after a repair)
    reason: str  # what was wrong, in a few words ("torn", "CRC mismatch", ...)
    where: str  # where trust ends, in words
    frame_length: int | None = None  # compressed bytes of the frame, when it ended
    repaired: int = -1  # the record byte a repair changed back (-1: none)
    rejected: bool = False  # a record failed its checks; the salvage ends before it


# -- decoding block by block --------------------------------------------------------------------
@dataclass
class _Decoded:
    pieces: list[bytes]  # output of each whole block, in order
    # per piece: whether damage at the block's end would decode without an error (a raw or
    # RLE block, a zstd block without sequences, any lz4 block); a zstd block's sequences end
    # it, and damage there fails their bitstream's end check
    silent_tail: list[bool]
    starts: list[int]  # per piece: where its block starts in the compressed data
    failed: bool = False  # the decoder refused a block (the one after the last piece)
    ended: bool = False  # the frame's last block was decoded
    length: int | None = None  # compressed bytes of the whole frame, when it ended


def _zstd(data: bytes) -> _Decoded:
    out = _Decoded([], [], [])
    try:
        params = zstandard.get_frame_parameters(data)
        pos = zstandard.frame_header_size(data)
    except zstandard.ZstdError:
        out.failed = len(data) >= 18  # too short to hold a header: torn, not refused
        return out
    dec = zstandard.ZstdDecompressor().decompressobj()
    try:
        dec.decompress(data[:pos])
    except zstandard.ZstdError:
        out.failed = True
        return out
    while pos + 3 <= len(data):
        head = int.from_bytes(data[pos:pos + 3], "little")
        last, kind, size = head & 1, (head >> 1) & 3, head >> 3
        end = pos + 3 + (1 if kind == 1 else size)
        if kind == 3 or size > 1 << 17:
            out.failed = True  # a reserved block type or a block over zstd's 128 KiB
            return out
        if end > len(data):
            return out  # cut short inside this block
        try:
            piece = dec.decompress(data[pos:end])
        except zstandard.ZstdError:
            out.failed = True
            return out
        out.pieces.append(piece)
        out.silent_tail.append(kind != 2 or data[end - 1] == 0)  # (0: no sequences)
        out.starts.append(pos)
        pos = end
        if last:
            out.ended = True
            out.length = pos + (4 if params.has_checksum else 0)
            return out
    return out


def _lz4(data: bytes) -> _Decoded:
    import lz4.frame  # type: ignore[import-untyped]  # only other writers' files

    out = _Decoded([], [], [])
    if len(data) < 7 or data[:4] != b"\x04\x22\x4d\x18":
        out.failed = len(data) >= 7
        return out
    flg = data[4]
    pos = 7 + (8 if flg & 0x08 else 0) + (4 if flg & 0x01 else 0)
    block_sum, content_sum = 4 if flg & 0x10 else 0, 4 if flg & 0x04 else 0
    dec = lz4.frame.LZ4FrameDecompressor()
    try:
        dec.decompress(data[:pos])
    except RuntimeError:
        out.failed = True
        return out
    while pos + 4 <= len(data):
        size = int.from_bytes(data[pos:pos + 4], "little")
        if size == 0:
            out.ended = True
            out.length = pos + 4 + content_sum
            return out
        end = pos + 4 + (size & 0x7FFFFFFF) + block_sum
        if end > len(data):
            return out
        try:
            piece = dec.decompress(data[pos:end])
        except RuntimeError:  # lz4 raises RuntimeError on corrupt data
            out.failed = True
            return out
        out.pieces.append(piece)
        out.silent_tail.append(True)  # lz4 checks nothing at a block's end
        out.starts.append(pos)
        pos = end
    return out


def _plain(data: bytes, size: int) -> _Decoded:
    whole = len(data) >= size
    return _Decoded([data[:size]], [True], [0], ended=whole, length=size if whole else None)


# -- locating the damage --------------------------------------------------------------------------
def _page_damage(data: bytes, offset: int, previous: bytes) -> int | None:
    """Where in ``data`` (at file offset ``offset``; ``previous``: the file's page before it)
    a zeroed page or a page equal to the one before it starts, if anywhere."""
    first: int | None = None
    z = data.find(bytes(ZERO_RUN))
    if z >= 0:
        first = z
    blob = np.frombuffer(previous + data, dtype=np.uint8)
    base = offset - len(previous)  # file offset of blob[0]
    start = -base % PAGE  # blob index of the first whole page
    n = (len(blob) - start) // PAGE
    if n >= 2:
        pages = blob[start:start + n * PAGE].reshape(n, PAGE)
        same = np.flatnonzero((pages[1:] == pages[:-1]).all(axis=1))
        if len(same):
            at = start + (int(same[0]) + 1) * PAGE - len(previous)
            first = max(0, at) if first is None else min(first, max(0, at))
    return first


# reflected CRC-32 (zlib's) table, and the inverse of one zero byte's step
def _crc_tables() -> tuple[list[int], dict[int, int], dict[int, int]]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        table.append(c)
    return table, {t >> 24: i for i, t in enumerate(table)}, {t: i for i, t in enumerate(table)}


_TABLE, _TOP, _SINGLE = _crc_tables()


def _back(y: int, steps: int) -> int:
    """``y`` taken back ``steps`` zero bytes of CRC-32 (one step at a time)."""
    for _ in range(steps):
        i = _TOP[y >> 24]
        y = (((y ^ _TABLE[i]) << 8) & 0xFFFFFFFF) | i
    return y


@cache
def _back_jump(lane: int) -> tuple[np.ndarray, ...]:
    """Four byte tables of the linear map that takes a state back ``lane`` zero bytes."""
    basis = [_back(1 << b, lane) for b in range(32)]
    tables = []
    for byte in range(4):
        t = np.zeros(256, dtype=np.uint32)
        for v in range(1, 256):
            low = v & -v
            t[v] = t[v ^ low] ^ basis[8 * byte + low.bit_length() - 1]
        tables.append(t)
    return tuple(tables)


_NP_TABLE = np.array(_TABLE, dtype=np.uint32)
_NP_TOP = np.zeros(256, dtype=np.uint32)
_NP_TOP[list(_TOP)] = list(_TOP.values())
_IN_TABLE = np.zeros(1 << 16, dtype=bool)  # low 16 bits of a table value: a first sieve
_IN_TABLE[_NP_TABLE & 0xFFFF] = True
MAX_CANDIDATES = 4  # one-byte explanations of a CRC mismatch worth trying (more: give up)


def wrong_byte_candidates(raw: bytes, crc: int) -> list[tuple[int, int]]:
    """Every (position, xor) of one byte of ``raw`` whose change back makes its CRC-32
    ``crc`` (CRC-32's syndrome of a one-byte error names its place: one true place, and by
    chance about one false one per 2**32 / 255 bytes); [] when none or too many.

    The error's CRC (``crc32(raw) ^ crc``: no init, no final xor), taken back n zero bytes,
    is the CRC of the lone byte ``e`` at ``len(raw) - 1 - n``, a value of the CRC table. The
    n are searched in lanes of about sqrt(len) steps: each lane's start by a precomputed
    jump, then all lanes stepped together in numpy."""
    n = len(raw)
    lane = 1 << max(4, (max(n, 1).bit_length() + 1) // 2)
    t0, t1, t2, t3 = _back_jump(lane)
    lanes = (n + lane - 1) // lane
    starts = np.empty(lanes, dtype=np.uint32)
    y = zlib.crc32(raw) ^ crc
    for j in range(lanes):  # lane j starts at the state taken back j * lane bytes
        starts[j] = y
        y = int(t0[y & 0xFF] ^ t1[(y >> 8) & 0xFF] ^ t2[(y >> 16) & 0xFF] ^ t3[y >> 24])
    found: list[tuple[int, int]] = []
    ys = starts
    for step in range(lane):
        for j in np.flatnonzero(_IN_TABLE[ys & 0xFFFF]).tolist():
            e = _SINGLE.get(int(ys[j]))
            back = j * lane + step
            if e is not None and back < n:
                found.append((n - 1 - back, e))
        if len(found) > MAX_CANDIDATES:
            return []
        i = _NP_TOP[ys >> 24]
        ys = ((ys ^ _NP_TABLE[i]) << np.uint32(8)) | i
    return sorted(found)


def _recompresses(raw: bytes, data: bytes, compression: str) -> bool:
    """Whether a known writer's compressor turns ``raw`` into ``data`` but for one bit: the
    repaired records compress back to the file's bytes, the flip undone."""
    if compression == "zstd":
        candidates = [zstandard.ZstdCompressor(level=lv).compress(raw) for lv in ZSTD_LEVELS]
    elif compression == "lz4":
        import lz4.frame

        candidates = [lz4.frame.compress(raw)]
    else:
        return False
    theirs = np.frombuffer(data, dtype=np.uint8)
    for ours in candidates:
        if len(ours) == len(data):
            differ = np.flatnonzero(np.frombuffer(ours, dtype=np.uint8) != theirs)
            if len(differ) == 1:
                x = int(theirs[differ[0]]) ^ ours[int(differ[0])]
                return not x & (x - 1)  # the file differs from it in one bit
    return False


# -- the records -----------------------------------------------------------------------------
@cache
def _layout(name: str) -> tuple[int, Callable[[bytes], tuple[int, ...]], tuple[int, ...]]:
    """A sample type's payload size, and its tag and length bytes (where its all-zero
    template is not zero: values are zero there, tags and lengths never) with their values:
    one C-level comparison per record instead of a numpy call."""
    template = codec(name).template()
    at = [int(i) for i in np.flatnonzero(template)]
    return len(template), operator.itemgetter(*at), tuple(int(template[i]) for i in at)


class RecordCheck:
    """The checks a salvaged message record passes: its channel is known, the channel's schema
    parses its payload, and (sample messages) stamp and seq rise within the channel. One
    instance per chunk: the order it holds is that chunk's."""

    def __init__(self, schemas: dict[int, str], channels: dict[int, tuple[int, str]]) -> None:
        self._schemas = schemas  # schema id -> schema name
        self._channels = channels  # channel id -> (schema id, message encoding)
        self._last: dict[int, tuple[int, int, int]] = {}  # channel -> stamp, seq, log time
        self.start_ns, self.end_ns = 0, 1 << 64  # the chunk's time span, when its header says

    @classmethod
    def of(cls, schemas: dict[int, SchemaRecord], channels: dict[int, ChannelRecord],
           chunk: Chunk) -> RecordCheck:
        """The checks of ``chunk``'s records, given the recording's schema and channel
        records and the chunk's time span."""
        check = cls({i: s.name for i, s in schemas.items()},
                    {i: (ch.schema_id, ch.message_encoding) for i, ch in channels.items()})
        check.span(chunk)
        return check

    @classmethod
    def like(cls, other: RecordCheck) -> RecordCheck:
        """A fresh check of the same channels (the order a walk has seen is its own)."""
        new = cls(dict(other._schemas), dict(other._channels))
        new.start_ns, new.end_ns = other.start_ns, other.end_ns
        return new

    def span(self, chunk: Chunk) -> None:
        """Check log times against the chunk header's span (when it holds one)."""
        if chunk.end_ns >= chunk.start_ns and chunk.end_ns:
            self.start_ns, self.end_ns = chunk.start_ns, chunk.end_ns

    def record(self, op: int, body: bytes) -> None:
        """A schema or channel record inside the chunk (other writers put them there)."""
        try:
            rec = parse_record(op, body)
        except ValueError:
            return
        if isinstance(rec, SchemaRecord):
            self._schemas.setdefault(rec.id, rec.name)
        elif isinstance(rec, ChannelRecord):
            self._channels.setdefault(rec.id, (rec.schema_id, rec.message_encoding))

    def __call__(self, cid: int, seq32: int, log_ns: int, data: bytes) -> bool:
        """Whether the message (channel ``cid``, the record's sequence and log time, its
        payload) passes. A sample payload must be in the fixed layout this package writes
        (in a salvage a payload off it is damage, not another serializer's)."""
        ch = self._channels.get(cid)
        if ch is None or not self.start_ns <= log_ns <= self.end_ns:
            return False
        name = self._schemas.get(ch[0], "")
        sample = _SAMPLE_NAMES.get(name)
        if sample is not None:
            size, tags, want = _layout(sample)
            if len(data) != size or tags(data) != want:
                return False
            stamp, seq = stamp_seq(data)
            if seq32 and seq32 != seq & 0xFFFFFFFF:
                return False
            last = self._last.get(cid)
            if last is not None and (stamp < last[0] or seq <= last[1] or log_ns < last[2]):
                return False
            self._last[cid] = (stamp, seq, log_ns)
            return True
        if ch[1] == "json" or name in _JSON_NAMES:
            try:
                json.loads(data)
            except ValueError:
                return False
        return True  # a foreign schema: its framing is all there is to check


def _whole_records(raw: bytes, check: RecordCheck | None) -> tuple[int, bool]:
    """The end of the last whole record of ``raw`` that passes ``check`` (None: framing
    only), and whether a record failed a check (rather than being cut short)."""
    pos, size = 0, len(raw)
    while pos + HEAD <= size:
        op, length = RECORD_HEAD.unpack_from(raw, pos)
        end = pos + HEAD + length
        if end > size or op not in range(Opcode.HEADER, Opcode.DATA_END + 1):
            return pos, end <= size
        if op == Opcode.MESSAGE:
            if length < MESSAGE_FIXED:
                return pos, True
            if check is not None:
                cid, seq32, log, _ = MESSAGE_HEAD.unpack_from(raw, pos + HEAD)
                if not check(cid, seq32, log, raw[pos + HEAD + MESSAGE_FIXED:end]):
                    return pos, True
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL) and check is not None:
            check.record(op, raw[pos + HEAD:end])
        pos = end
    return pos, False


def salvage_chunk(chunk: Chunk, data: bytes, check: RecordCheck,
                  previous: bytes = b"") -> Salvaged:
    """What of a chunk's records can be trusted (see the module doc). ``data``: the chunk's
    compressed bytes from its data offset to where its data ends or the file does;
    ``previous``: the file's bytes just before them (a page), to tell a duplicated page;
    ``check``: a ``RecordCheck``."""
    name = chunk.compression
    if name == "zstd":
        dec = _zstd(data)
    elif name == "lz4":
        dec = _lz4(data)
    elif name == "":
        dec = _plain(data, chunk.uncompressed_size)
    else:
        return Salvaged(b"", False, f"unsupported compression {name!r}", "nothing kept")
    raw = b"".join(dec.pieces)
    if dec.ended and (zlib.crc32(raw) == chunk.crc or
                      (not chunk.crc and len(raw) == chunk.uncompressed_size)):
        end, _ = _whole_records(raw, None)
        # it decompresses whole and its CRC vouches for it: a length field was wrong
        return Salvaged(raw[:end], True, "length fields disagree", "every record",
                        dec.length)
    if dec.ended and chunk.crc and name != "" and len(raw) <= REPAIR_MAX_BYTES:
        for at, xor in wrong_byte_candidates(raw, chunk.crc):
            fixed = bytearray(raw)
            fixed[at] ^= xor
            if _recompresses(bytes(fixed), data[:dec.length], name) and \
                    _whole_records(bytes(fixed), RecordCheck.like(check)) == (len(raw), False):
                return Salvaged(bytes(fixed), True, "CRC mismatch",
                                f"every record, byte {at} repaired", dec.length, at)
    # how many whole blocks to trust
    keep = len(dec.pieces)
    if dec.ended:  # it all decoded, yet the CRC differs: only a page pattern says where
        keep, reason = 0, "CRC mismatch"
    elif dec.failed:
        reason = "does not decompress"
        if keep and dec.silent_tail[keep - 1]:
            keep -= 1
    else:
        reason = "torn"
    page = _page_damage(data, chunk.data_offset, previous)
    if name == "":  # no blocks: the records before the damaged page, or all of a torn one
        limit = len(raw) if not dec.ended else 0
        if page is not None:
            limit = page if dec.ended else min(limit, page)
        end, rejected = _whole_records(raw[:limit], check)
        return Salvaged(raw[:end], False, reason, f"{end} of {chunk.uncompressed_size} bytes",
                        rejected=rejected)
    ends = [*dec.starts[1:], dec.length or len(data)]  # where each block ends, compressed
    if page is None and dec.ended:
        # a record failing its checks is the earliest sign of the damage: it began in the
        # block that record came from, or in the one before when that one's tail is silent
        x, rejected = _whole_records(raw, RecordCheck.like(check))
        if rejected:
            k = int(np.searchsorted(np.cumsum([len(p) for p in dec.pieces]), x, "right"))
            k = min(k, len(dec.pieces) - 1)
            keep = k - 1 if k and dec.silent_tail[k - 1] else k
    if page is not None:
        if dec.ended:  # the page says where the damage is (a record check might say later)
            keep = len(dec.pieces)
        while keep and ends[keep - 1] > page:
            keep -= 1
    raw = b"".join(dec.pieces[:keep])
    end, rejected = _whole_records(raw, check)
    where = f"{keep} whole {name} block{'' if keep == 1 else 's'} of the chunk"
    return Salvaged(raw[:end], False, reason, where, rejected=rejected)


def locate_loose(read: Read, pos: int, size: int) -> Chunk | None:
    """The chunk record at file offset ``pos`` of a ``size``-byte file, from its own fields
    alone: where its data starts and how long its inner length says it is (clipped to the
    file), whatever its record length says. None when no chunk header is there (too short,
    or a compression this package does not know)."""
    head = read(CHUNK_HEAD.size + COMPRESSION_NAME_MAX + 8, pos + HEAD)
    if len(head) < CHUNK_HEAD.size + 8:
        return None
    start_ns, end_ns, usize, crc, clen = CHUNK_HEAD.unpack_from(head)
    if clen > COMPRESSION_NAME_MAX or len(head) < CHUNK_HEAD.size + clen + 8:
        return None
    name = bytes(head[CHUNK_HEAD.size:CHUNK_HEAD.size + clen])
    if name not in (b"zstd", b"lz4", b""):
        return None
    data_at = pos + HEAD + CHUNK_HEAD.size + clen + 8
    (inner,) = _U64.unpack_from(head, CHUNK_HEAD.size + clen)
    return Chunk(pos, data_at, max(0, min(inner, size - data_at)), name.decode(), usize, crc,
                 start_ns=start_ns, end_ns=end_ns)


__all__ = ["PAGE", "RecordCheck", "Salvaged", "locate_loose", "salvage_chunk",
           "wrong_byte_candidates"]
