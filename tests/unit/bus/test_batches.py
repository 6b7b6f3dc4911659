"""Batches on the bus (DESIGN.md section 3, issue 16 item 4): several samples of a 1 kHz channel
in one put, unpacked for every subscriber into the messages that would have come one by one,
so what a subscriber (and so the recording) sees does not change."""

from __future__ import annotations

import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from positioner.bus.memory import MemoryBus, MemoryHub
from positioner.bus.protocol import encoding_of, subscription_expr, unbatch
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec, fixed_batch, pack_batch, stamp_seq, unpack_batch
from positioner.nodes import shell
from positioner.nodes.shell import Outbox


def _hall(i: int) -> bytes:
    return codec("HallSample").pack(1_000_000 * i, i, [0.1 * i] * 6)


def _laser(i: int) -> bytes:
    return codec("LaserSample").pack(1_000_000 * i, i, [1e-3 * i] * 3)


@given(st.lists(st.binary(max_size=300), max_size=40))
def test_a_batch_gives_back_its_messages_byte_for_byte(payloads: list[bytes]) -> None:
    assert unpack_batch(pack_batch(payloads)) == payloads


def test_a_batch_is_the_protobuf_wire_form_of_repeated_bytes() -> None:
    """``message Batch { repeated bytes messages = 1; }``: tag 0x0A (field 1, wire type 2), a
    varint length, the bytes; so any protobuf decoder reads it."""
    assert pack_batch([b"ab", b""]) == b"\x0a\x02ab\x0a\x00"
    long = bytes(200)
    assert pack_batch([long]) == b"\x0a\xc8\x01" + long  # 200 = 0xC8 0x01 as a varint


@pytest.mark.parametrize("bad", [b"\x0b\x00", b"\x0a\x05abc", b"\x0a\xff\xff\xff\xff\xff\x01",
                                 b"\x0a"])
def test_a_payload_that_is_not_a_batch_is_refused(bad: bytes) -> None:
    with pytest.raises(ValueError, match="not a batch"):
        unpack_batch(bad)
    # a subscriber drops it rather than take bytes for samples they are not
    assert unbatch("positioner/sim0/sensors/hall/batch", bad, "x") == []


def test_a_subscription_takes_the_batches_below_the_keys_it_names() -> None:
    assert subscription_expr("positioner/sim0/sensors/hall") == "positioner/sim0/sensors/hall/**"
    assert subscription_expr("positioner/sim0/**") == "positioner/sim0/**"
    hall = ch.key("sim0", ch.HALL)
    msgs = unbatch(hall + "/batch", pack_batch([_hall(1), _hall(2)]),
                   encoding_of(ch.batch_of(ch.HALL)))
    assert [(m.key, m.payload, m.encoding) for m in msgs] == [
        (hall, _hall(1), encoding_of(ch.HALL)), (hall, _hall(2), encoding_of(ch.HALL))]


def _wire(hub: MemoryHub) -> list[str]:
    """The keys put on the hub (the wire), in order."""
    keys: list[str] = []
    deliver = hub.deliver

    def spy(full_key: str, payload: bytes, encoding: str, *, block: bool) -> None:
        keys.append(full_key)
        deliver(full_key, payload, encoding, block=block)

    hub.deliver = spy  # type: ignore[method-assign]
    return keys


def test_the_outbox_batches_samples_and_subscribers_see_them_one_by_one() -> None:
    hub = MemoryHub()
    wire = _wire(hub)
    with MemoryBus(hub=hub) as pub_bus, MemoryBus(hub=hub) as sub_bus:
        every = sub_bus.subscribe("**", capacity=1000)
        only_hall = sub_bus.subscribe(ch.HALL, capacity=1000)
        box = Outbox(pub_bus, (ch.HALL, ch.LASER, ch.EVENTS), batch=5)
        for i in range(12):
            box.put([(ch.HALL, _hall(i)), (ch.LASER, _laser(i))])
        # two batches of five went out per channel; two samples wait
        hall_key = ch.key("sim0", ch.HALL)
        assert wire == [hall_key + "/batch", ch.key("sim0", ch.LASER) + "/batch"] * 2
        assert [stamp_seq(m.payload)[1] for m in only_hall.drain()] == list(range(10))
        # an event never overtakes the samples before it: they go first
        box.put([(ch.EVENTS, events.event(12_000_000, "source", events.Kind.RUN_END, {}))])
        got = every.drain()
        assert got[-1].key == ch.key("sim0", ch.EVENTS)
        hall = [stamp_seq(m.payload)[1] for m in got if m.key == ch.key("sim0", ch.HALL)]
        laser = [stamp_seq(m.payload)[1] for m in got if m.key == ch.key("sim0", ch.LASER)]
        assert hall == laser == list(range(12))
        assert {m.encoding for m in got if m.key.endswith("sensors/hall")} == {
            encoding_of(ch.HALL)}
        # counted per sample, as without batches (the run's accounting is per message)
        assert box.counts.snapshot()[ch.HALL.suffix] == 12


def test_a_batch_goes_out_when_its_first_sample_is_old(monkeypatch: pytest.MonkeyPatch) -> None:
    """Realtime: a viewer waits at most BATCH_AGE_NS (wall) for a sample, however slow the
    channel; and ``batch=1`` puts every sample on the channel's own key."""
    monkeypatch.setattr(shell, "BATCH_AGE_NS", 2_000_000)
    hub = MemoryHub()
    wire = _wire(hub)
    with MemoryBus(hub=hub) as bus:
        sub = bus.subscribe(ch.HALL, capacity=100)
        box = Outbox(bus, (ch.HALL,), batch=50)
        box.put([(ch.HALL, _hall(0))])
        assert sub.drain() == []
        time.sleep(0.003)
        box.put([(ch.HALL, _hall(1))])
        assert [stamp_seq(m.payload)[1] for m in sub.drain()] == [0, 1]
        box.put([(ch.HALL, _hall(2))])
        # a node's end (its node_counts): what waits goes first, alone a sample as itself
        box.put([(ch.EVENTS, events.event(3_000_000, "source", events.Kind.RUN_END, {}))])
        assert [stamp_seq(m.payload)[1] for m in sub.drain()] == [2]
        hall_key = ch.key("sim0", ch.HALL)
        assert wire == [hall_key + "/batch", hall_key, ch.key("sim0", ch.EVENTS)]
        single = Outbox(bus, (ch.HALL,), batch=1)
        single.put([(ch.HALL, _hall(3))])
        assert wire[-1] == hall_key and len(sub.drain()) == 1


def test_a_batch_of_one_fixed_layout_is_read_without_unpacking_it() -> None:
    msgs = [_hall(i) for i in range(7)]
    assert fixed_batch(pack_batch(msgs)) == [(*stamp_seq(m), m) for m in msgs]
    # another size among them, a torn or retagged batch, messages of another layout: not
    # one (unpacked instead, message by message)
    assert fixed_batch(pack_batch(msgs + [_laser(7)])) is None
    assert fixed_batch(pack_batch(msgs)[:-1]) is None
    assert fixed_batch(b"\x0b" + pack_batch(msgs)[1:]) is None
    no_stamp = bytes(len(msgs[0]))
    assert fixed_batch(pack_batch([no_stamp, no_stamp])) is None
    assert fixed_batch(pack_batch([b"short", b"short"])) is None
    assert fixed_batch(b"") is None and fixed_batch(pack_batch([bytes(200)])) is None


def test_a_subscriber_may_take_batches_whole_and_the_others_still_one_by_one() -> None:
    with MemoryBus() as bus:
        whole = bus.subscribe("**", capacity=100, batches=True)
        single = bus.subscribe(ch.HALL, capacity=100)
        box = Outbox(bus, (ch.HALL,), batch=3)
        box.put([(ch.HALL, _hall(i)) for i in range(3)])
        got = whole.drain()
        assert [(m.key, m.encoding) for m in got] == [
            (ch.key("sim0", ch.HALL) + "/batch", encoding_of(ch.batch_of(ch.HALL)))]
        assert unpack_batch(got[0].payload) == [_hall(i) for i in range(3)]
        assert [m.payload for m in single.drain()] == [_hall(i) for i in range(3)]
