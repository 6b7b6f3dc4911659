"""The in-memory bus: the soft backend unit tests and ``--in-process`` runs connect to."""

from __future__ import annotations

import pytest

from positioner.bus.memory import MemoryBus, MemoryHub
from positioner.bus.protocol import (
    LIVELINESS_DELETE,
    LIVELINESS_PUT,
    Bus,
    BusError,
    BusOverflow,
    Message,
    encoding_of,
    key_expr,
    matches,
)
from positioner.datasets import channels as ch


@pytest.fixture
def hub() -> MemoryHub:
    return MemoryHub()


def test_memory_bus_satisfies_the_bus_protocol() -> None:
    bus: Bus = MemoryBus()  # mypy checks the structure; this checks it constructs
    bus.close()


def test_put_reaches_a_channel_subscriber_with_key_and_encoding(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as a, MemoryBus("sim0", hub) as b:
        sub = b.subscribe(ch.HALL)
        a.put(ch.HALL, b"\x08\x01")
        assert sub.recv() == Message(
            "positioner/sim0/sensors/hall",
            b"\x08\x01",
            "application/protobuf;positioner.v1.HallSample",
        )
        assert sub.recv(timeout=0.5) is None  # never waits: nothing else could publish


def test_json_channels_say_json() -> None:
    assert encoding_of(ch.EVENTS) == "application/json"
    assert encoding_of(ch.CALIBRATION) == "application/json"


def test_double_star_under_the_rig_sees_every_channel_and_only_that_rig(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as a, MemoryBus("rig1", hub) as other:
        everything = a.subscribe("**")
        sensors = a.subscribe("sensors/*")
        for c in ch.CHANNELS:
            a.put(c, c.suffix.encode())
        other.put(ch.HALL, b"not ours")
        assert [m.key for m in everything.drain()] == [ch.key("sim0", c) for c in ch.CHANNELS]
        assert [m.payload for m in sensors.drain()] == [b"sensors/hall", b"sensors/laser"]


def test_full_key_expressions_are_taken_as_given(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as a:
        sub = a.subscribe("positioner/*/command/**")
        a.put(ch.CURRENTS, b"i")
        a.put(ch.HALL, b"h")
        assert [m.payload for m in sub.drain()] == [b"i"]
    assert key_expr("sim0", "positioner/rig1/**") == "positioner/rig1/**"


def test_key_expression_matching_follows_zenoh_wildcards() -> None:
    assert matches("a/**", "a")  # '**' matches zero chunks too
    assert matches("a/**/d", "a/b/c/d")
    assert matches("a/*/c", "a/b/c")
    assert not matches("a/*", "a/b/c")
    assert not matches("a/b", "a/bc")
    with pytest.raises(ValueError, match=r"\$\*"):
        matches("a/b$*", "a/bc")


def test_messages_arrive_in_put_order_across_publishers(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as a, MemoryBus("sim0", hub) as b:
        sub = b.subscribe("**")
        hall, laser = a.publisher(ch.HALL), b.publisher(ch.LASER)
        for i in range(100):
            (hall if i % 3 else laser).put(i.to_bytes(2, "little"))
        got = [int.from_bytes(m.payload, "little") for m in sub.drain()]
        assert got == list(range(100))


def test_full_queue_on_a_lossless_publisher_raises_and_delivers_to_no_one(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as a:
        small = a.subscribe(ch.HALL, capacity=2)
        roomy = a.subscribe(ch.HALL)
        pub = a.publisher(ch.HALL, block=True)
        pub.put(b"0")
        pub.put(b"1")
        with pytest.raises(BusOverflow, match="sensors/hall.*full"):
            pub.put(b"2")
        assert [m.payload for m in roomy.drain()] == [b"0", b"1"]  # '2' reached no one
        assert [m.payload for m in small.drain()] == [b"0", b"1"]


def test_full_queue_on_a_dropping_publisher_drops_newest_and_counts(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as a:
        sub = a.subscribe(ch.LOOP, capacity=2)
        pub = a.publisher(ch.LOOP, block=False)
        for i in range(5):
            pub.put(bytes([i]))
        assert [m.payload for m in sub.drain()] == [b"\x00", b"\x01"]
        assert sub.dropped == 3


def test_lossy_subscription_keeps_the_newest_and_never_blocks_a_publisher(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as a:
        monitor = a.subscribe("**", capacity=2, lossy=True)
        for i in range(5):
            a.put(ch.HALL, bytes([i]))  # block=True, but a lossy queue is never "full"
        assert [m.payload for m in monitor.drain()] == [b"\x03", b"\x04"]
        assert monitor.dropped == 3


def test_closed_subscription_receives_nothing_more(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as a:
        sub = a.subscribe(ch.HALL)
        sub.close()
        sub.close()  # idempotent
        a.put(ch.HALL, b"x")
        assert sub.recv() is None
        assert hub.subscriptions == []


def test_liveliness_join_and_leave_are_watched_and_listed(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as monitor:
        src = MemoryBus("sim0", hub)
        early = src.token("source")
        watch = monitor.watch_nodes()  # reports the tokens already alive first
        ctl = MemoryBus("sim0", hub)
        ctl.token("controller")
        assert monitor.alive_nodes() == {"source", "controller"}
        early.close()
        ctl.close()  # a closing session takes its tokens with it
        assert [(m.key, m.encoding) for m in watch.drain()] == [
            ("positioner/sim0/nodes/source", LIVELINESS_PUT),
            ("positioner/sim0/nodes/controller", LIVELINESS_PUT),
            ("positioner/sim0/nodes/source", LIVELINESS_DELETE),
            ("positioner/sim0/nodes/controller", LIVELINESS_DELETE),
        ]
        assert monitor.alive_nodes() == set()
        src.close()


def test_liveliness_is_per_rig(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as a, MemoryBus("rig1", hub) as b:
        b.token("source")
        assert a.alive_nodes() == set()
        assert b.alive_nodes() == {"source"}


def test_queryable_answers_the_current_record_and_stops_when_closed(hub: MemoryHub) -> None:
    record = {"value": b'{"version": 1}'}
    with MemoryBus("sim0", hub) as calibrator, MemoryBus("sim0", hub) as controller:
        assert controller.query(ch.CALIBRATION) is None  # nobody serves yet
        handle = calibrator.serve(ch.CALIBRATION, lambda: record["value"])
        assert controller.query(ch.CALIBRATION) == b'{"version": 1}'
        record["value"] = b'{"version": 2}'
        assert controller.query(ch.CALIBRATION) == b'{"version": 2}'
        handle.close()
        handle.close()
        assert controller.query(ch.CALIBRATION) is None


def test_queryable_returning_none_means_no_answer(hub: MemoryHub) -> None:
    with MemoryBus("sim0", hub) as a:
        a.serve(ch.CALIBRATION, lambda: None)
        assert a.query(ch.CALIBRATION) is None


def test_close_is_idempotent_and_later_use_is_a_clear_error(hub: MemoryHub) -> None:
    bus = MemoryBus("sim0", hub)
    pub = bus.publisher(ch.HALL)
    bus.subscribe("**")
    bus.serve(ch.CALIBRATION, lambda: b"{}")
    bus.close()
    bus.close()
    assert hub.subscriptions == [] and hub.queryables == []
    with pytest.raises(BusError, match="closed"):
        pub.put(b"x")
    with pytest.raises(BusError, match="closed"):
        bus.subscribe("**")


def test_bad_rig_and_expressions_are_refused() -> None:
    with pytest.raises(ValueError, match="rig name"):
        MemoryBus("sim 0")
    with MemoryBus() as bus:
        with pytest.raises(ValueError, match="leading/trailing"):
            bus.subscribe("/sensors")
        with pytest.raises(ValueError, match="capacity"):
            bus.subscribe("**", capacity=0)
