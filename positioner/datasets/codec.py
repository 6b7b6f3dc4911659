"""Fixed-layout codec for the sample messages, and the JSON helpers (DESIGN.md section 3).

Every field of a sample message is fixed-width and always written in field-number order, so a
message type has exactly one byte layout: tag and length bytes are constants. ``pack`` is one
precompiled ``struct.Struct`` call (the simulation loop calls it ~8 times per ms), ``values``
(and ``decode``, its dict form) one unpack checked against the constant bytes, and
``decode_many`` one numpy pass over a channel. Payloads that do not match the layout (e.g.
written by a stock protobuf serializer, which omits zero scalars) fall back to the generic
protobuf decoder, so any valid encoding of a message decodes to the same values.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any, TypeAlias, cast

import numpy as np

from positioner.datasets.schema import PACKAGE, SPECS, Field, MessageSpec

# A field's value: int (sfixed/fixed), float (double) or list[float] (doubles), by the
# field's kind in SPECS. Callers pick fields by name and know their kind, where a union would
# want a cast at every read.
FieldValue: TypeAlias = Any
# A decoded JSON object (an event, a calibration record, a JSON schema): its values are of
# any JSON type until whoever takes them checks them (``validate``).
Json: TypeAlias = dict[str, Any]

# kind -> (protobuf wire type, struct code, numpy dtype)
_WIRE = {
    "sfixed64": (1, "q", "<i8"),
    "fixed64": (1, "Q", "<u8"),
    "double": (1, "d", "<f8"),
    "sfixed32": (5, "i", "<i4"),
    "doubles": (2, "d", "<f8"),
}


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


@dataclass(frozen=True)
class _Slot:
    """Where one field's value sits in the fixed layout."""

    field: Field
    offset: int  # byte offset of the value in the payload
    item: int  # index of the first value in the unpacked struct tuple


class Codec:
    """Packs and decodes one message type in its fixed layout (build with :func:`codec`)."""

    def __init__(self, spec: MessageSpec) -> None:
        self.spec = spec
        self.name = spec.name
        fmt, slots = ["<"], []
        header_items: list[tuple[int, int]] = []  # (struct item index, constant tag/length byte)
        const_pos: list[int] = []  # byte offsets of those constants
        template: list[int | None] = []  # struct items: a constant, or None for a value
        pos = 0  # "<" means no padding: byte offsets follow from the widths
        for number, f in enumerate(spec.fields, start=1):
            wire, code, np_type = _WIRE[f.kind]
            head = _varint(number << 3 | wire)
            if f.kind == "doubles":
                head += _varint(8 * f.count)
            for b in head:
                header_items.append((len(template), b))
                const_pos.append(pos)
                template.append(b)
                fmt.append("B")
                pos += 1
            n = f.count if f.kind == "doubles" else 1
            slots.append(_Slot(f, pos, len(template)))
            template.extend([None] * n)
            fmt.append(f"{n}{code}")
            pos += n * np.dtype(np_type).itemsize
        self._struct = struct.Struct("".join(fmt))
        assert self._struct.size == pos
        self.size = pos
        self._header_items = tuple(header_items)
        self._slots = tuple(slots)
        self._const_pos = np.array(const_pos, dtype=np.intp)
        self._const_val = np.array([b for _, b in header_items], dtype=np.uint8)
        self.dtype = np.dtype({
            "names": [s.field.name for s in self._slots],
            "formats": [(_WIRE[s.field.kind][2], (s.field.count,)) if s.field.kind == "doubles"
                        else _WIRE[s.field.kind][2] for s in self._slots],
            "offsets": [s.offset for s in self._slots],
            "itemsize": self.size,
        })
        self._names = tuple(s.field.name for s in self._slots)
        self.pack: Callable[..., bytes] = self._build_pack(template)
        self.values: Callable[[bytes], tuple[FieldValue, ...]] = self._build_values()

    def _build_pack(self, template: list[int | None]) -> Callable[..., bytes]:
        # Generated source: one struct call with the tag bytes inlined as constants is the only
        # way to reach ~1 us per message in CPython; a generic loop costs several times that.
        names = [s.field.name for s in self._slots]
        args, checks, i = [], [], 0
        for s in self._slots:
            while template[i] is not None:
                args.append(str(template[i]))
                i += 1
            f = s.field
            if f.kind == "doubles":
                checks.append(f"    if type({f.name}) is _ndarray: {f.name} = {f.name}.tolist()\n"
                              f"    if len({f.name}) != {f.count}: _bad_count({f.name!r}, "
                              f"{f.count}, len({f.name}))\n")
                args.append(f"*{f.name}")
                i += f.count
            else:
                args.append(f.name)
                i += 1
        src = (f"def pack({', '.join(names)}):\n" + "".join(checks)
               + f"    try:\n        return _pack({', '.join(args)})\n"
               + "    except struct.error as e:\n        _bad_value(e)\n")
        spec_name = self.name

        def _bad_count(field: str, want: int, got: int) -> None:
            raise ValueError(f"{spec_name}.{field}: expected {want} values, got {got}")

        def _bad_value(e: Exception) -> None:
            raise ValueError(f"{spec_name}: cannot pack: {e}") from None

        env: dict[str, object] = {"_pack": self._struct.pack, "_ndarray": np.ndarray,
                                  "_bad_count": _bad_count, "_bad_value": _bad_value,
                                  "struct": struct}
        exec(compile(src, f"<codec {self.name}>", "exec"), env)  # noqa: S102 - trusted source
        pack = cast(Callable[..., bytes], env["pack"])
        pack.__doc__ = (f"Pack a {self.name}: ({', '.join(names)}) -> {self.size} bytes; "
                        "doubles fields as sequences of exactly their count.")
        return pack

    def _build_values(self) -> Callable[[bytes], tuple[FieldValue, ...]]:
        # Generated like ``pack``: one struct call, the tag and length bytes compared as
        # inlined constants, the fields picked by constant indices: ~3x faster per message
        # than a loop over the slots building a dict (HallSample: 1.0 us against 3.3 us).
        check = " and ".join(f"t[{i}] == {b}" for i, b in self._header_items) or "True"
        fields = ", ".join(f"list(t[{s.item}:{s.item + s.field.count}])"
                           if s.field.kind == "doubles" else f"t[{s.item}]"
                           for s in self._slots)
        src = (f"def values(data):\n"
               f"    if len(data) == {self.size}:\n"
               f"        t = _unpack(data)\n"
               f"        if {check}:\n"
               f"            return ({fields},)\n"
               f"    return _generic(data)\n")
        names = self._names

        def _generic(data: bytes) -> tuple[FieldValue, ...]:
            d = self._decode_generic(data)
            return tuple(d[name] for name in names)

        env: dict[str, object] = {"_unpack": self._struct.unpack, "_generic": _generic}
        exec(compile(src, f"<codec {self.name} values>", "exec"), env)  # noqa: S102 - trusted
        values = cast(Callable[[bytes], tuple[FieldValue, ...]], env["values"])
        values.__doc__ = (f"Decode a {self.name} payload to its field values in field order "
                          f"({', '.join(names)}); doubles fields as lists of floats.")
        return values

    def template(self) -> np.ndarray:
        """One message's bytes with every value zero (the tag and length bytes in place)."""
        return np.frombuffer(self.pack(*[[0.0] * s.field.count if s.field.kind == "doubles"
                                         else 0 for s in self._slots]), dtype=np.uint8)

    def pack_rows(self, columns: dict[str, np.ndarray]) -> np.ndarray:
        """Many messages at once: {field: (N,) or (N, count) values} -> (N, size) uint8 rows,
        the bytes ``pack`` gives message by message (one numpy pass)."""
        n = len(next(iter(columns.values())))
        rows = np.tile(self.template(), (n, 1))
        view = rows.reshape(-1).view(self.dtype)
        for name in self._names:
            view[name] = columns[name]
        return rows

    # -- decoding ----------------------------------------------------------------------------
    def decode(self, data: bytes) -> dict[str, FieldValue]:
        """One payload -> {field: value}; doubles fields as lists of floats."""
        return dict(zip(self._names, self.values(data)))

    def _decode_generic(self, data: bytes) -> dict[str, FieldValue]:
        # here: protobuf is only needed for payloads off the fixed layout (~30 ms to import)
        from google.protobuf.message import DecodeError  # type: ignore[import-untyped]

        from positioner.datasets.proto import message_class

        try:
            msg = message_class(self.name).FromString(bytes(data))
        except DecodeError as e:
            raise ValueError(f"{self.name}: cannot decode {len(data)}-byte payload: {e}") from None
        out: dict[str, FieldValue] = {}
        for f in self.spec.fields:
            v = getattr(msg, f.name)
            if f.kind == "doubles":
                if len(v) != f.count:
                    raise ValueError(f"{self.name}.{f.name}: expected {f.count} values, "
                                     f"got {len(v)}")
                v = list(v)
            out[f.name] = v
        return out

    def empty(self, n: int = 0) -> dict[str, np.ndarray]:
        """Column arrays of n rows (zeros): the shape ``decode_many`` returns."""
        rows = np.zeros(n, dtype=self.dtype)
        return {name: np.array(rows[name]) for name in self.dtype.names or ()}

    def off_layout(self, rows: np.ndarray) -> np.ndarray:
        """Which of (N, size) uint8 payloads are off the fixed layout (a tag or length byte
        differs: another serializer's encoding, or not this message), as N bools."""
        return np.asarray((rows[:, self._const_pos] != self._const_val).any(axis=1))

    def decode_rows(self, rows: np.ndarray, bad: list[int] | None = None
                    ) -> dict[str, np.ndarray]:
        """(N, size) uint8 array of payloads -> columns; rows off the layout go generic
        (``bad``: see :meth:`decode_many`)."""
        if rows.ndim != 2 or rows.shape[1] != self.size:
            raise ValueError(f"{self.name}: rows must be (N, {self.size}) bytes, got {rows.shape}")
        rows = np.ascontiguousarray(rows, dtype=np.uint8)
        view = rows.reshape(-1).view(self.dtype)
        out = {name: np.array(view[name]) for name in self.dtype.names or ()}
        for i in np.flatnonzero(self.off_layout(rows)):
            try:
                self._fill(out, int(i), self._decode_generic(rows[i].tobytes()))
            except ValueError:
                if bad is None:
                    raise
                bad.append(int(i))
        return out

    def decode_many(self, payloads: Sequence[bytes], bad: list[int] | None = None
                    ) -> dict[str, np.ndarray]:
        """Payloads of one channel -> {field: array}; doubles fields as (N, count) arrays.

        With ``bad`` given, a payload that does not decode leaves a zero row and its index is
        appended to ``bad`` (the reader drops and counts those), instead of raising."""
        n = len(payloads)
        sizes = np.fromiter(map(len, payloads), dtype=np.int64, count=n)
        fast = sizes == self.size
        if fast.all():
            rows = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(n, self.size)
            return self.decode_rows(rows, bad)
        out = self.empty(n)
        idx = np.flatnonzero(fast)
        if len(idx):
            rows = np.frombuffer(b"".join(payloads[i] for i in idx.tolist()), dtype=np.uint8)
            part_bad: list[int] | None = None if bad is None else []
            part = self.decode_rows(rows.reshape(len(idx), self.size), part_bad)
            if bad is not None and part_bad:
                bad.extend(int(idx[j]) for j in part_bad)
            for k, v in part.items():
                out[k][idx] = v
        for i in np.flatnonzero(~fast).tolist():
            try:
                self._fill(out, i, self._decode_generic(payloads[i]))
            except ValueError:
                if bad is None:
                    raise
                bad.append(int(i))
        return out

    @staticmethod
    def _fill(out: dict[str, np.ndarray], i: int, values: dict[str, FieldValue]) -> None:
        for k, v in values.items():
            out[k][i] = v


# every sample message begins with stamp_ns (field 1, sfixed64) and seq (field 2, fixed64):
# tag 0x09, 8 bytes, tag 0x11, 8 bytes (schema.py: _STAMP, _SEQ first in every sample type)
_STAMP_SEQ = struct.Struct("<xqxQ")
_STAMP_TAG, _SEQ_TAG = 0x09, 0x11
_SEQ_AT = 9  # the seq's tag: after the stamp's tag and its eight bytes


def stamp_seq(payload: bytes) -> tuple[int, int]:
    """(stamp_ns, seq) of a sample message of any type, without decoding the rest; a payload
    of another layout is a ValueError."""
    if len(payload) < _STAMP_SEQ.size or payload[0] != _STAMP_TAG or payload[_SEQ_AT] != _SEQ_TAG:
        raise ValueError("not a fixed-layout sample message (stamp_ns, seq first)")
    stamp, seq = _STAMP_SEQ.unpack_from(payload)
    return stamp, seq


# A batch: several messages of one channel in one payload, for the bus (DESIGN.md section 3:
# a put per sample costs more than the sample). Its wire form is that of the protobuf message
# ``message Batch { repeated bytes messages = 1; }``: per message the tag 0x0A, its length as a
# varint, its bytes, so any protobuf decoder reads it; the messages are the channel's own
# payloads, unchanged. Receivers unpack it into those messages (the logger takes a batch of one
# fixed layout whole, ``fixed_batch``, and records its messages as they would have come one
# by one), so no recording ever holds a batch.
_BATCH_TAG = 0x0A
_BATCH_TAG_B, _STAMP_TAG_B, _SEQ_TAG_B = bytes((_BATCH_TAG,)), bytes((_STAMP_TAG,)), \
    bytes((_SEQ_TAG,))


def pack_batch(payloads: Sequence[bytes]) -> bytes:
    """One batch payload of several messages (each kept byte for byte)."""
    out = bytearray()
    for p in payloads:
        n = len(p)
        out.append(_BATCH_TAG)
        if n < 0x80:  # every sample message (a varint of one byte)
            out.append(n)
        else:
            out += _varint(n)
        out += p
    return bytes(out)


def fixed_batch(payload: bytes) -> list[tuple[int, int, bytes]] | None:
    """(stamp_ns, seq, message) of each message of a batch of fixed-layout sample messages of
    one size (``stamp_seq`` of each), its framing checked in a few byte comparisons rather
    than a loop; None for any other payload (``unpack_batch`` then says what it holds)."""
    if len(payload) < 2:
        return None
    size = payload[1]
    step = size + 2  # the tag, a one-byte length, the message
    if not _STAMP_SEQ.size <= size < 0x80 or len(payload) % step:
        return None
    n = len(payload) // step
    if payload[0::step] != _BATCH_TAG_B * n or payload[1::step] != bytes((size,)) * n or \
            payload[2::step] != _STAMP_TAG_B * n or payload[2 + _SEQ_AT::step] != _SEQ_TAG_B * n:
        return None
    out: list[tuple[int, int, bytes]] = []
    unpack = _STAMP_SEQ.unpack_from
    for at in range(0, len(payload), step):
        stamp, seq = unpack(payload, at + 2)
        out.append((stamp, seq, payload[at + 2:at + step]))
    return out


def unpack_batch(payload: bytes) -> list[bytes]:
    """The messages of a batch payload; a payload that is not one is a ValueError."""
    out: list[bytes] = []
    at, end = 0, len(payload)
    while at < end:
        if payload[at] != _BATCH_TAG:
            raise ValueError(f"not a batch: byte {at} is {payload[at]:#04x}, not the tag 0x0a")
        at += 1
        n = shift = 0
        while True:
            if at >= end or shift > 28:
                raise ValueError("not a batch: a length runs past its end")
            b = payload[at]
            at += 1
            n |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                break
        if at + n > end:
            raise ValueError(f"not a batch: a message of {n} bytes runs past its end")
        out.append(payload[at:at + n])
        at += n
    return out


@cache
def codec(name: str) -> Codec:
    """The codec of a message type, by short (``HallSample``) or full name."""
    short = name.removeprefix(PACKAGE + ".")
    if short not in SPECS:
        raise ValueError(f"unknown message type {name!r}; known: {', '.join(SPECS)}")
    return Codec(SPECS[short])


# -- JSON channels --------------------------------------------------------------------------
EVENT_SCHEMA: Json = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": f"{PACKAGE}.Event",
    "description": "A sparse event: experiment_start/end, fault, safe_state, ...",
    "type": "object",
    "required": ["stamp_ns", "node", "type", "detail"],
    "properties": {
        "stamp_ns": {"type": "integer", "description": "source clock, ns"},
        "node": {"type": "string", "description": "node that raised the event"},
        "type": {"type": "string", "description": "event type, e.g. fault"},
        "detail": {"description": "free-form, type-dependent"},
    },
}
CALIBRATION_SCHEMA: Json = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": f"{PACKAGE}.Calibration",
    "description": "The current calibration record (its own format is versioned)",
    "type": "object",
    "required": ["version", "rig"],
    "properties": {"version": {}, "rig": {"type": "string"}},
}
# "json:<name>" message names of channels.py -> (MCAP schema name, JSON schema)
JSON_SCHEMAS: dict[str, tuple[str, Json]] = {
    "json:event": (EVENT_SCHEMA["title"], EVENT_SCHEMA),
    "json:calibration": (CALIBRATION_SCHEMA["title"], CALIBRATION_SCHEMA),
}

_JSON_TYPES: dict[str, Callable[[object], bool]] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}


def validate(obj: object, schema: Json) -> None:
    """Check the subset of JSON Schema we use (type, required, properties' types)."""
    what = schema.get("title", "object")
    if not _JSON_TYPES[schema["type"]](obj):
        raise ValueError(f"{what}: expected a JSON {schema['type']}, got {type(obj).__name__}")
    if not isinstance(obj, dict):
        return  # (required and properties are an object's)
    missing = [k for k in schema.get("required", ()) if k not in obj]
    if missing:
        raise ValueError(f"{what}: missing required key(s) {', '.join(missing)}")
    for key, sub in schema.get("properties", {}).items():
        if key in obj and "type" in sub and not _JSON_TYPES[sub["type"]](obj[key]):
            raise ValueError(f"{what}.{key}: expected {sub['type']}, "
                             f"got {type(obj[key]).__name__} {obj[key]!r:.40}")


def validate_event(obj: object) -> None:
    """Raise ValueError unless obj is an event {stamp_ns:int, node:str, type:str, detail}."""
    validate(obj, EVENT_SCHEMA)


def validate_calibration(obj: object) -> None:
    validate(obj, CALIBRATION_SCHEMA)


def _finite(obj: object) -> object:
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)  # "nan", "inf": keeps the file valid JSON for every viewer
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def encode_json(obj: object) -> bytes:
    """Compact JSON with sorted keys; non-finite floats become strings (strict JSON)."""
    try:
        try:
            text = json.dumps(obj, separators=(",", ":"), sort_keys=True, allow_nan=False)
        except ValueError:  # a NaN or inf somewhere: rare (fault events), so retry sanitised
            text = json.dumps(_finite(obj), separators=(",", ":"), sort_keys=True,
                              allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"cannot encode as JSON: {e}") from None
    return text.encode()


def decode_json(data: bytes) -> Json:
    """A JSON message payload -> dict; anything else is a one-line ValueError."""
    try:
        obj = json.loads(bytes(data))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"JSON message: cannot decode {len(data)}-byte payload: {e}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"JSON message: expected an object, got {type(obj).__name__}")
    return obj
