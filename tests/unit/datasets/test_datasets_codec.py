"""The fixed-layout codec agrees with protobuf, and the shipped .proto agrees with the specs."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import positioner.datasets as datasets_pkg
from positioner.datasets.codec import (
    CALIBRATION_SCHEMA,
    EVENT_SCHEMA,
    codec,
    decode_json,
    encode_json,
    validate_calibration,
    validate_event,
)
from positioner.datasets.proto import file_descriptor, message_class, proto_text
from positioner.datasets.schema import SPECS, MessageSpec

SHIPPED = Path(datasets_pkg.__file__).with_name("messages.proto")

_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
_VALUE = {
    "sfixed64": st.integers(-(2**63), 2**63 - 1),
    "fixed64": st.integers(0, 2**64 - 1),
    "double": _finite,
    "sfixed32": st.integers(-(2**31), 2**31 - 1),
}


def _values(spec: MessageSpec) -> st.SearchStrategy[list[Any]]:
    return st.tuples(*[
        st.lists(_finite, min_size=f.count, max_size=f.count) if f.kind == "doubles"
        else _VALUE[f.kind] for f in spec.fields
    ]).map(list)


_message = st.sampled_from(list(SPECS.values())).flatmap(
    lambda spec: st.tuples(st.just(spec), _values(spec)))


def _as_dict(spec: MessageSpec, values: list[Any]) -> dict[str, Any]:
    return {f.name: v for f, v in zip(spec.fields, values, strict=True)}


def test_shipped_proto_file_equals_generated_text() -> None:
    assert SHIPPED.read_text() == proto_text(), (
        "messages.proto is stale: regenerate it (command in its header)")


def test_proto_text_declares_the_descriptor_fields() -> None:
    declared = re.findall(r"^\s+(?:repeated )?(\w+) (\w+) = (\d+)", proto_text(), re.MULTILINE)
    from_descriptor = [(f.name, f.number) for m in file_descriptor().message_type
                       for f in m.field]
    assert [(n, int(k)) for _, n, k in declared] == from_descriptor


@settings(derandomize=True, max_examples=300, deadline=None)
@given(_message)
def test_packed_bytes_decode_identically_with_protobuf(msg: tuple[MessageSpec, list[Any]]) -> None:
    spec, values = msg
    data = codec(spec.name).pack(*values)
    assert len(data) == codec(spec.name).size
    generic = message_class(spec.name).FromString(data)
    for f, v in zip(spec.fields, values, strict=True):
        got = getattr(generic, f.name)
        assert (list(got) if f.kind == "doubles" else got) == v
    assert codec(spec.name).decode(data) == _as_dict(spec, values)


@settings(derandomize=True, max_examples=200, deadline=None)
@given(_message)
def test_protobuf_serialized_bytes_decode_through_the_fallback(
        msg: tuple[MessageSpec, list[Any]]) -> None:
    spec, values = msg
    data = message_class(spec.name)(**_as_dict(spec, values)).SerializeToString()
    c = codec(spec.name)
    assert c.decode(data) == _as_dict(spec, values)
    many = c.decode_many([data, c.pack(*values)])
    for f, v in zip(spec.fields, values, strict=True):
        for row in range(2):
            assert many[f.name][row].tolist() == v


def test_decode_many_gives_columns_and_2d_doubles() -> None:
    c = codec("HallSample")
    rng = np.random.default_rng(7)
    volts = rng.normal(size=(50, 6))
    out = c.decode_many([c.pack(1000 * i, i, volts[i]) for i in range(50)])
    assert set(out) == {"stamp_ns", "seq", "volts"}
    assert out["volts"].shape == (50, 6) and out["volts"].dtype == np.float64
    np.testing.assert_array_equal(out["volts"], volts)
    np.testing.assert_array_equal(out["seq"], np.arange(50, dtype=np.uint64))
    assert out["stamp_ns"].dtype == np.int64 and c.dtype.itemsize == c.size


def test_decode_many_falls_back_per_message_when_layout_differs() -> None:
    c = codec("EstimatePose")
    good = c.pack(5, 1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 3, -1, 7, 0, 0.01)
    # same length, fields swapped: not the fixed layout but valid protobuf
    swapped = good[9:18] + good[:9] + good[18:]
    zeros = message_class("EstimatePose")(stamp_ns=6, seq=2).SerializeToString()
    out = c.decode_many([good, swapped, zeros])
    np.testing.assert_array_equal(out["seq"], [1, 1, 2])
    np.testing.assert_array_equal(out["section_y"], [-1, -1, 0])
    assert out["x"][1] == 0.1 and out["x"][2] == 0.0


def test_pack_accepts_numpy_and_rejects_wrong_counts() -> None:
    c = codec("PhaseCurrents")
    assert c.pack(1, 2, np.arange(9.0)) == c.pack(1, 2, list(map(float, range(9))))
    with pytest.raises(ValueError, match=r"^PhaseCurrents\.currents: expected 9 values, got 8$"):
        c.pack(1, 2, np.arange(8.0))
    with pytest.raises(ValueError, match="^PhaseCurrents: cannot pack"):
        c.pack(1, -2, np.arange(9.0))  # seq is fixed64


def test_bad_payloads_raise_one_line_value_error_naming_the_type() -> None:
    c = codec("HallSample")
    with pytest.raises(ValueError, match="^HallSample: cannot decode 3-byte payload") as e:
        c.decode(b"\xff\xff\xff")
    assert "\n" not in str(e.value)
    short = message_class("HallSample")(stamp_ns=1, volts=[1.0, 2.0]).SerializeToString()
    with pytest.raises(ValueError, match=r"^HallSample\.volts: expected 6 values, got 2$"):
        c.decode_many([short])
    with pytest.raises(ValueError, match="unknown message type 'Nope'"):
        codec("Nope")


def test_json_is_compact_sorted_and_round_trips() -> None:
    ev = {"type": "fault", "stamp_ns": 12, "node": "source", "detail": {"b": 1, "a": [1, 2]}}
    data = encode_json(ev)
    assert data == b'{"detail":{"a":[1,2],"b":1},"node":"source","stamp_ns":12,"type":"fault"}'
    assert decode_json(data) == ev
    validate_event(ev)


def test_json_keeps_strict_json_for_non_finite_values() -> None:
    data = encode_json({"v": math.nan, "w": [math.inf]})
    assert data == b'{"v":"nan","w":["inf"]}'


@pytest.mark.parametrize("bad, message", [
    ({"stamp_ns": 1, "node": "n", "type": "t"}, "missing required key(s) detail"),
    ({"stamp_ns": 1.5, "node": "n", "type": "t", "detail": None}, "stamp_ns: expected integer"),
    ({"stamp_ns": True, "node": "n", "type": "t", "detail": None}, "stamp_ns: expected integer"),
    ({"stamp_ns": 1, "node": 3, "type": "t", "detail": None}, "node: expected string"),
    ([1, 2], "expected a JSON object"),
])
def test_validate_event_rejects_with_one_line(bad: Any, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        validate_event(bad)


def test_calibration_schema_is_loose() -> None:
    validate_calibration({"version": 3, "rig": "sim0", "anything": [1]})
    with pytest.raises(ValueError, match="missing required key"):
        validate_calibration({"rig": "sim0"})
    assert EVENT_SCHEMA["type"] == CALIBRATION_SCHEMA["type"] == "object"


def test_decode_json_rejects_garbage() -> None:
    with pytest.raises(ValueError, match="^JSON message: cannot decode"):
        decode_json(b"\xff{")
    with pytest.raises(ValueError, match="expected an object"):
        decode_json(b"[1]")


@settings(derandomize=True, max_examples=200, deadline=None)
@given(_message)
def test_values_are_the_decoded_fields_in_field_order(msg: tuple[MessageSpec, list[Any]]) -> None:
    """``values`` (the per-sample decode of the 1 kHz nodes) gives decode's values as a
    tuple in field order, on the fixed layout and through the generic fallback alike."""
    spec, values = msg
    c = codec(spec.name)
    for data in (c.pack(*values),
                 message_class(spec.name)(**_as_dict(spec, values)).SerializeToString()):
        got = c.values(data)
        assert type(got) is tuple and list(got) == values
        assert all(type(v) is list for v, f in zip(got, spec.fields) if f.kind == "doubles")
        assert c.decode(data) == _as_dict(spec, values)
        assert c.values(memoryview(data)) == got


def test_values_check_every_constant_byte_of_the_layout() -> None:
    """A payload of the fixed length whose tag or length byte differs is not read as the fixed
    layout: it decodes as protobuf reads it, or is refused."""
    c = codec("HallSample")
    good = c.pack(7, 3, [0.5, -0.5, 1.0, -1.0, 2.0, -2.0])
    assert [b for _, b in c._header_items] == [good[0], good[9], good[18], good[19]]
    swapped = good[9:18] + good[:9] + good[18:]  # seq before stamp_ns: same length, valid
    assert c.values(swapped) == c.values(good)
    for pos in (0, 9, 18, 19):
        for mask in (0x01, 0x08, 0x40, 0x80):
            bad = bytearray(good)
            bad[pos] ^= mask
            try:
                m = message_class("HallSample").FromString(bytes(bad))
                want: Any = (m.stamp_ns, m.seq, list(m.volts))
                if len(m.volts) != 6:
                    want = ValueError
            except Exception:  # noqa: BLE001 - any protobuf refusal
                want = ValueError
            if want is ValueError:
                with pytest.raises(ValueError, match="^HallSample"):
                    c.values(bytes(bad))
            else:
                assert c.values(bytes(bad)) == want
    with pytest.raises(ValueError, match="^HallSample: cannot decode 3-byte payload"):
        c.values(b"\xff\xff\xff")


def test_pack_bytes_are_the_protobuf_serialization_for_every_message() -> None:
    """The fixed layout is exactly what protobuf writes when no field is zero: the bytes on
    Zenoh and in MCAP do not depend on which writer made them."""
    rng = np.random.default_rng(5)
    for spec in SPECS.values():
        vals: list[Any] = []
        for f in spec.fields:
            if f.kind == "doubles":
                vals.append(rng.normal(size=f.count).tolist())
            elif f.kind == "double":
                vals.append(float(rng.normal()))
            elif f.kind == "sfixed32":
                vals.append(-3)
            else:
                vals.append(int(rng.integers(1, 2**40)))
        data = codec(spec.name).pack(*vals)
        assert data == message_class(spec.name)(**_as_dict(spec, vals)).SerializeToString()
