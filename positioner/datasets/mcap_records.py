"""MCAP's record layer: opcodes, the framing every record shares, one dataclass per record
this package reads, and the chunk parser (DESIGN.md sections 3 and 8).

Functions of bytes only, no file: the reader (through ``mcap_stream``) and ``recover`` parse
records here, so one framing rule holds for both -- the reader stops at the first record
that breaks it, ``recover`` steps over it. The ``mcap`` package is not imported: it costs
more to import than a short recording takes to read (the writer, ``mcap_io``, uses its record
classes for the records it writes once).

A chunk is read in three steps: ``locate_chunk`` parses its header (where its data sits, how
it is compressed), ``chunk_data`` decompresses the data and checks its size and CRC, and
``chunk_records`` walks the records inside, checking each one's framing and yielding the
whole ones before the first that breaks. The steps are apart so that a damaged chunk can be
salvaged where it breaks: zstd and lz4 decompress as streams, and the same walk frames the
records that came out before the damage.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import zstandard

MAGIC = b"\x89MCAP0\r\n"


class Opcode:
    """The MCAP record opcodes (the spec's numbers)."""

    HEADER = 0x01
    FOOTER = 0x02
    SCHEMA = 0x03
    CHANNEL = 0x04
    MESSAGE = 0x05
    CHUNK = 0x06
    MESSAGE_INDEX = 0x07
    CHUNK_INDEX = 0x08
    ATTACHMENT = 0x09
    ATTACHMENT_INDEX = 0x0A
    STATISTICS = 0x0B
    METADATA = 0x0C
    METADATA_INDEX = 0x0D
    SUMMARY_OFFSET = 0x0E
    DATA_END = 0x0F


KNOWN_OPCODES = frozenset(range(Opcode.HEADER, Opcode.DATA_END + 1))
RECORD_NAMES = {Opcode.SCHEMA: "schema", Opcode.CHANNEL: "channel",
                Opcode.METADATA: "metadata"}

RECORD_HEAD = struct.Struct("<BQ")  # every record: opcode, length of its body
HEAD = RECORD_HEAD.size  # 9
CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression len
MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time
MESSAGE_FIXED = MESSAGE_HEAD.size  # 22: a message body's fields before its data
MESSAGE_PREFIX = HEAD + MESSAGE_FIXED  # 31: a message record's bytes before its data
FOOTER_LENGTH = 20  # summary start, summary offset start, summary crc
DATA_END_LENGTH = 4  # data section crc
MESSAGE_INDEX_ENTRY = 16  # log time, record offset in the chunk's data
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_INDEX_HEAD = struct.Struct("<HI")  # channel, byte length of the entries

# (channel id, sequence, log time, publish time, data) of a message record
MessageRecord = tuple[int, int, int, int, bytes]
# what a record's bytes come from: (n, file offset) -> the bytes there, short only at the end
Read = Callable[[int, int], bytes]
Buffer = bytes | mmap.mmap


def mmap_reader(mm: mmap.mmap) -> Read:
    """``Read`` of a mapped file."""
    return lambda n, offset: mm[offset:offset + n]


# -- schema, channel and metadata records -----------------------------------------------------
@dataclass(frozen=True)
class SchemaRecord:
    """A schema record (the fields of ``mcap.records.Schema``)."""

    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelRecord:
    """A channel record as a recording holds it: its id in the file, its topic (the bus key)
    and encodings (the fields of ``mcap.records.Channel``). Not the bus's ``channels.Channel``,
    which a topic's suffix names."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass(frozen=True)
class MetadataRecord:
    """A metadata record (the fields of ``mcap.records.Metadata``)."""

    name: str
    metadata: dict[str, str]


class _Cursor:
    """Reads the fields of one record body; overrunning it is a ValueError."""

    def __init__(self, body: bytes) -> None:
        self.body, self.pos = body, 0

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.body):
            raise ValueError(f"{n} bytes wanted at {self.pos} of a {len(self.body)}-byte body")
        out = self.body[self.pos:self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return int(_U16.unpack(self.take(2))[0])

    def u32(self) -> int:
        return int(_U32.unpack(self.take(4))[0])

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


def parse_record(op: int, body: bytes | memoryview, *, exact: bool = False
                 ) -> SchemaRecord | ChannelRecord | MetadataRecord:
    """A schema, channel or metadata record from its body. ValueError when its fields overrun
    the body or, with ``exact``, leave some of it over: the spec lets later versions append
    fields, so the reader takes a longer body, and ``recover`` asks for an exact fit to tell
    a record from garbage."""
    r = _Cursor(bytes(body))
    rec: SchemaRecord | ChannelRecord | MetadataRecord
    if op == Opcode.SCHEMA:
        rec = SchemaRecord(r.u16(), r.string(), r.string(), r.take(r.u32()))
    elif op == Opcode.CHANNEL:
        rec = ChannelRecord(r.u16(), r.u16(), r.string(), r.string(), r.map())
    elif op == Opcode.METADATA:
        rec = MetadataRecord(r.string(), r.map())
    else:
        raise ValueError(f"opcode {op:#04x} is not a schema, channel or metadata record")
    if exact and r.pos != len(r.body):
        raise ValueError("record length does not match its fields")
    return rec


# -- messages and their indexes ---------------------------------------------------------------
def message_at(buf: Buffer, pos: int) -> MessageRecord:
    """The message record at ``pos`` of ``buf`` (its framing checked by the caller)."""
    (length,) = _U64.unpack_from(buf, pos + 1)
    cid, seq, log, pub = MESSAGE_HEAD.unpack_from(buf, pos + HEAD)
    return cid, seq, log, pub, buf[pos + MESSAGE_PREFIX:pos + HEAD + length]


def message_channel(read: Read, pos: int) -> int:
    """The channel id of the message record at file offset ``pos``."""
    return int(_U16.unpack(read(2, pos + HEAD))[0])


def message_index(read: Read, pos: int, length: int) -> tuple[int, int] | None:
    """(channel id, entry count) of the message index record at ``pos`` (body ``length``
    bytes), or None when its fields do not fill its length exactly."""
    if length < _INDEX_HEAD.size:
        return None
    head = read(_INDEX_HEAD.size, pos + HEAD)
    if len(head) < _INDEX_HEAD.size:
        return None
    cid, n = _INDEX_HEAD.unpack(head)
    if _INDEX_HEAD.size + n != length or n % MESSAGE_INDEX_ENTRY:
        return None
    return cid, n // MESSAGE_INDEX_ENTRY


# -- chunks -----------------------------------------------------------------------------------
@dataclass
class Chunk:
    """A chunk record located in the file, its data not yet read. The scan adds the message
    indexes that follow it; the first read that checks its CRC sets ``verified``."""

    offset: int  # of the record
    data_offset: int
    data_length: int
    compression: str
    uncompressed_size: int
    crc: int  # of the uncompressed data; 0: none written
    start_ns: int = 0  # earliest and latest log time of its messages (the chunk header's)
    end_ns: int = 0
    index: dict[int, tuple[int, int]] = field(default_factory=dict)  # channel -> (pos, length)
    indexed: bool = False  # True when its message indexes are known complete
    verified: bool = False  # its size and CRC were checked once: not again on a re-read


class ChunkError(ValueError):
    """A chunk whose records cannot be trusted: the message names its offset, ``reason`` says
    why in a few words (``CRC mismatch``)."""

    def __init__(self, chunk: Chunk, reason: str, message: str) -> None:
        super().__init__(message)
        self.offset = chunk.offset
        self.reason = reason


COMPRESSION_NAME_MAX = 16  # the longest a strict read takes ("zstd", "lz4" and "" exist)


def locate_chunk(read: Read, pos: int, length: int, *, strict: bool = False) -> Chunk:
    """The chunk record at file offset ``pos`` (body ``length`` bytes): its header parsed, its
    data located. ValueError naming the offset when the header's fields do not fit the
    length; ``strict`` (recover's test of a record against garbage) also wants them to fill
    it exactly, with a short ASCII compression name."""
    c0 = CHUNK_HEAD.size
    head = read(min(length, 64), pos + HEAD)
    if length < c0 + 8 or len(head) < c0 + 8:
        raise ValueError(f"chunk record at offset {pos} is too short")
    start_ns, end_ns, usize, crc, clen = CHUNK_HEAD.unpack_from(head)
    if c0 + clen + 8 > length or (strict and clen > COMPRESSION_NAME_MAX):
        raise ValueError(f"chunk record at offset {pos} is corrupt (bad compression name)")
    if len(head) < c0 + clen + 8:
        head = read(c0 + clen + 8, pos + HEAD)
        if len(head) < c0 + clen + 8:
            raise ValueError(f"chunk record at offset {pos} is too short")
    name = head[c0:c0 + clen]
    compression = name.decode("ascii") if strict else name.decode(errors="replace")
    (dlen,) = _U64.unpack_from(head, c0 + clen)
    room = length - (c0 + clen + 8)
    if dlen > room or (strict and dlen != room):
        raise ValueError(f"chunk record at offset {pos} is corrupt (bad data length)")
    return Chunk(pos, pos + HEAD + c0 + clen + 8, dlen, compression, usize, crc,
                 start_ns=start_ns, end_ns=end_ns)


def chunk_data(chunk: Chunk, data: bytes) -> bytes:
    """A chunk's records: ``data`` (its compressed bytes) decompressed and checked against the
    chunk's uncompressed size and, the first time, its CRC (then ``verified``); ChunkError
    when they do not decompress or do not match."""
    where, name = f"chunk at offset {chunk.offset}", chunk.compression
    try:
        if name == "zstd":
            raw = zstandard.ZstdDecompressor().decompress(
                data, max_output_size=chunk.uncompressed_size)
        elif name == "lz4":
            import lz4.frame  # type: ignore[import-untyped]  # only other writers' files

            raw = lz4.frame.decompress(data)
        elif name == "":
            raw = data
        else:
            raise ChunkError(chunk, f"unsupported compression {name!r}",
                             f"{where}: unsupported compression {name!r}")
    except ChunkError:
        raise
    except Exception as e:  # noqa: BLE001 - zstd and lz4 raise their own kinds on corrupt data
        raise ChunkError(chunk, "does not decompress", f"{where} is corrupt: {e}") from None
    if len(raw) != chunk.uncompressed_size:
        raise ChunkError(chunk, "size mismatch", f"{where} is corrupt (size or CRC mismatch)")
    if not chunk.verified and chunk.crc and zlib.crc32(raw) != chunk.crc:
        raise ChunkError(chunk, "CRC mismatch", f"{where} is corrupt (size or CRC mismatch)")
    chunk.verified = True
    return bytes(raw)


def chunk_records(chunk: Chunk, raw: bytes) -> Iterator[tuple[int, int, int]]:
    """(opcode, position, body length) of each record in a chunk's records ``raw``, in order.
    A record that overruns them, or a message too short for its fields, is a ChunkError
    where it starts, once the whole records before it have been yielded."""
    pos, size = 0, len(raw)
    unpack = RECORD_HEAD.unpack_from
    while pos < size:
        if pos + HEAD <= size:
            op, length = unpack(raw, pos)
            if pos + HEAD + length <= size and (op != Opcode.MESSAGE or length >= MESSAGE_FIXED):
                yield op, pos, length
                pos += HEAD + length
                continue
        raise ChunkError(chunk, "records overrun",
                         f"chunk at offset {chunk.offset} is corrupt (record overruns)")


__all__ = ["COMPRESSION_NAME_MAX", "DATA_END_LENGTH", "FOOTER_LENGTH", "HEAD", "MAGIC", "MESSAGE_FIXED", "MESSAGE_HEAD", "MESSAGE_PREFIX", "RECORD_HEAD",
           "ChannelRecord", "Chunk", "ChunkError", "MessageRecord", "MetadataRecord", "Opcode",
           "Read", "SchemaRecord", "chunk_data", "chunk_records", "locate_chunk", "message_at",
           "message_channel", "message_index", "mmap_reader", "parse_record"]
