"""The Zenoh bus across real processes: a router in the test process, a client child process.

The child is a fresh interpreter (zenoh sessions do not survive fork). It echoes every
``sensors/hall`` payload on ``estimate/pose``, reports the encoding it received on ``events``,
serves ``calibration`` and holds the liveliness token ``nodes/echo``.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from positioner.bus.protocol import LIVELINESS_DELETE, LIVELINESS_PUT, Bus, BusError, encoding_of
from positioner.bus.router import Router, start_router
from positioner.bus.zenoh_config import free_port
from positioner.bus.zenoh_session import ZenohBus
from positioner.datasets import channels as ch

pytestmark = [pytest.mark.slow, pytest.mark.no_kernels]

CHILD = r"""
import json, sys
from positioner.bus.zenoh_config import tune_process
tune_process()
from positioner.datasets import channels as ch
from positioner.bus.zenoh_session import ZenohBus

with ZenohBus("sim0", connect=[sys.argv[1]]) as bus:
    inbox = bus.subscribe(ch.HALL)
    echo = bus.publisher(ch.ESTIMATE)
    events = bus.publisher(ch.EVENTS)
    bus.serve(ch.CALIBRATION, lambda: b'{"rig": "sim0", "version": 7}')
    bus.token("echo")
    while True:
        m = inbox.recv(timeout=0.5)
        if m is None:
            continue
        echo.put(m.payload)
        events.put(json.dumps({"type": "echoed", "key": m.key, "encoding": m.encoding}).encode())
"""


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def router(endpoint: str) -> Iterator[Router]:
    with start_router([endpoint]) as r:
        yield r


@pytest.fixture
def bus(router: Router, endpoint: str) -> Iterator[ZenohBus]:
    with ZenohBus("sim0", connect=[endpoint]) as b:
        yield b


@pytest.fixture
def child(router: Router, endpoint: str) -> Iterator[subprocess.Popen[bytes]]:
    proc = subprocess.Popen([sys.executable, "-c", CHILD, endpoint], stderr=subprocess.PIPE)
    try:
        yield proc
    finally:
        proc.kill()
        proc.wait(timeout=5)


def wait_for_node(bus: ZenohBus, name: str, timeout: float = 10.0) -> None:
    watch = bus.watch_nodes()
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = watch.recv(timeout=0.2)
            if m is not None and m.key == ch.node_token("sim0", name):
                assert m.encoding == LIVELINESS_PUT
                return
        pytest.fail(f"node {name!r} did not appear within {timeout} s")
    finally:
        watch.close()


def test_zenoh_bus_satisfies_the_bus_protocol(bus: ZenohBus) -> None:
    as_protocol: Bus = bus
    assert as_protocol.rig == "sim0"


def test_payloads_and_encodings_round_trip_through_a_child_process(
    bus: ZenohBus, child: subprocess.Popen[bytes]
) -> None:
    echoed = bus.subscribe(ch.ESTIMATE)
    events = bus.subscribe(ch.EVENTS)
    wait_for_node(bus, "echo")
    hall = bus.publisher(ch.HALL, block=True)
    payloads = [bytes([i % 256]) * (1 + i % 40) + i.to_bytes(4, "little") for i in range(300)]
    for p in payloads:
        hall.put(p)
    got = []
    deadline = time.monotonic() + 10
    while len(got) < len(payloads) and time.monotonic() < deadline:
        m = echoed.recv(timeout=0.5)
        if m is not None:
            got.append(m)
    assert [m.payload for m in got] == payloads  # every one, in order
    assert {m.encoding for m in got} == {"application/protobuf;positioner.v1.EstimatePose"}
    first = events.recv(timeout=5)
    assert first is not None and first.encoding == encoding_of(ch.EVENTS) == "application/json"
    assert b'"encoding": "application/protobuf;positioner.v1.HallSample"' in first.payload


def test_liveliness_token_appears_and_disappears_when_the_child_is_killed(
    bus: ZenohBus, child: subprocess.Popen[bytes]
) -> None:
    watch = bus.watch_nodes()
    wait_for_node(bus, "echo")
    assert bus.alive_nodes(timeout=1.0) == {"echo"}
    child.kill()
    child.wait(timeout=5)
    deadline = time.monotonic() + 10
    events = []
    while time.monotonic() < deadline and LIVELINESS_DELETE not in [m.encoding for m in events]:
        m = watch.recv(timeout=0.2)
        if m is not None:
            events.append(m)
    token = ch.node_token("sim0", "echo")
    assert (token, LIVELINESS_DELETE) in [(m.key, m.encoding) for m in events]
    assert bus.alive_nodes(timeout=1.0) == set()


def test_queryable_answers_across_processes(bus: ZenohBus, child: subprocess.Popen[bytes]) -> None:
    wait_for_node(bus, "echo")  # the token is declared after serve, so the queryable is up
    assert bus.query(ch.CALIBRATION, timeout=2.0) == b'{"rig": "sim0", "version": 7}'
    child.kill()
    child.wait(timeout=5)
    time.sleep(0.3)
    t0 = time.monotonic()
    assert bus.query(ch.CALIBRATION, timeout=0.5) is None
    assert time.monotonic() - t0 < 2.0


def test_connecting_to_an_unreachable_endpoint_raises_bus_error_quickly() -> None:
    port = free_port()  # nobody listens there
    t0 = time.monotonic()
    with pytest.raises(BusError, match=f"127.0.0.1:{port}") as err:
        ZenohBus("sim0", connect=[f"tcp/127.0.0.1:{port}"], connect_timeout=1.0)
    assert time.monotonic() - t0 < 5.0
    assert "\n" not in str(err.value) and ".rs:" not in str(err.value)


def test_listening_on_a_port_in_use_raises_bus_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        with pytest.raises(BusError, match="Address already in use"):
            start_router([busy])
        with pytest.raises(BusError, match="Address already in use"):
            ZenohBus("sim0", mode="peer", listen=[busy])


def test_router_refuses_to_listen_beyond_loopback_without_credentials() -> None:
    with pytest.raises(BusError, match="beyond loopback"):
        start_router(["tcp/0.0.0.0:7447"])


def test_close_is_idempotent_and_prompt_with_a_full_fifo_and_a_flooding_block_publisher(
    bus: ZenohBus, endpoint: str
) -> None:
    # DESIGN.md section 9: this used to make Session.close time out after 10 s.
    stop = threading.Event()
    with ZenohBus("sim0", connect=[endpoint]) as sender:
        stuck = bus.subscribe(ch.HALL, capacity=4)  # never read
        time.sleep(0.2)
        pub = sender.publisher(ch.HALL, block=True)

        def flood() -> None:
            i = 0
            while not stop.is_set():
                pub.put(i.to_bytes(4, "little"))
                i += 1

        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()
        try:
            time.sleep(0.3)  # FIFO full, router queue full, the flooder blocked in put
            t0 = time.monotonic()
            bus.close()
            bus.close()
            assert time.monotonic() - t0 < 2.0
        finally:
            stop.set()
            flooder.join(5)
        assert not flooder.is_alive()  # with no subscriber left its puts flow again
        assert stuck.recv(timeout=0) is None
        with pytest.raises(BusError, match="closed"):
            bus.subscribe("**")
