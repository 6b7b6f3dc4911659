"""Protobuf descriptors built from ``schema.SPECS`` (DESIGN.md section 3).

The descriptor is generated, not hand-written, so the fixed-layout codec, the MCAP schema
record and the shipped ``messages.proto`` all come from one table and cannot drift apart
(a unit test checks the shipped file against :func:`proto_text`).
"""

from __future__ import annotations

from functools import cache

# (no stubs: types-protobuf is not among the dependencies)
from google.protobuf import (  # type: ignore[import-untyped]
    descriptor_pb2,
    descriptor_pool,
    message_factory,
)
from google.protobuf.message import Message  # type: ignore[import-untyped]

from positioner.datasets.schema import PACKAGE, SPECS, Field, MessageSpec

FILE_NAME = "positioner/v1/messages.proto"

_FDP = descriptor_pb2.FieldDescriptorProto
_TYPES = {
    "sfixed64": _FDP.TYPE_SFIXED64,
    "fixed64": _FDP.TYPE_FIXED64,
    "double": _FDP.TYPE_DOUBLE,
    "sfixed32": _FDP.TYPE_SFIXED32,
    "doubles": _FDP.TYPE_DOUBLE,
}


def _spec(name: str) -> MessageSpec:
    short = name.removeprefix(PACKAGE + ".")
    try:
        return SPECS[short]
    except KeyError:
        raise ValueError(f"unknown message type {name!r}; known: {', '.join(SPECS)}") from None


@cache
def file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    """The proto3 file holding every message of SPECS; field numbers are 1..n in spec order."""
    fd = descriptor_pb2.FileDescriptorProto(name=FILE_NAME, package=PACKAGE, syntax="proto3")
    for spec in SPECS.values():
        msg = fd.message_type.add(name=spec.name)
        for number, f in enumerate(spec.fields, start=1):
            field = msg.field.add(name=f.name, number=number, type=_TYPES[f.kind],
                                  json_name=_json_name(f.name))
            if f.kind == "doubles":
                field.label = _FDP.LABEL_REPEATED
                field.options.packed = True
            else:
                field.label = _FDP.LABEL_OPTIONAL
    return fd


def _json_name(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(p[:1].upper() + p[1:] for p in rest)


@cache
def file_descriptor_set() -> bytes:
    """Serialized FileDescriptorSet: the data of the MCAP schema record (encoding "protobuf")."""
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(file_descriptor())
    return fds.SerializeToString()


@cache
def _pool() -> descriptor_pool.DescriptorPool:
    pool = descriptor_pool.DescriptorPool()  # private pool: never clashes with other users
    pool.Add(file_descriptor())
    return pool


@cache
def message_class(name: str) -> type[Message]:
    """Generated protobuf class of a message (short or full name), for generic decoding."""
    spec = _spec(name)
    return message_factory.GetMessageClass(_pool().FindMessageTypeByName(spec.full_name))


def _field_line(number: int, f: Field) -> str:
    decl = (f"repeated double {f.name} = {number} [packed = true];" if f.kind == "doubles"
            else f"{f.kind} {f.name} = {number};")
    doc = (f"[{f.count}] " if f.kind == "doubles" else "") + f.doc
    return f"  {decl}" + (f"  // {doc.strip()}" if doc.strip() else "")


def proto_text() -> str:
    """The ``.proto`` source equivalent to :func:`file_descriptor`, with the specs' docs."""
    lines = [
        "// Generated from positioner/datasets/schema.py by positioner.datasets.proto.",
        "// Do not edit: regenerate with",
        ("//   python -c 'from positioner.datasets.proto import proto_text; "
         "print(proto_text(), end=\"\")' > positioner/datasets/messages.proto"),
        "// Every field is always written, in field-number order (fixed byte layout).",
        'syntax = "proto3";',
        "",
        f"package {PACKAGE};",
    ]
    for spec in SPECS.values():
        lines.append("")
        if spec.doc:
            lines.append(f"// {spec.doc}")
        lines.append(f"message {spec.name} {{")
        lines.extend(_field_line(n, f) for n, f in enumerate(spec.fields, start=1))
        lines.append("}")
    return "\n".join(lines) + "\n"
