"""The shell every node process shares: stop on a signal, one publisher per channel, its counts at the end."""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterable
from pathlib import Path
from types import FrameType

from positioner.bus.loop_link import (
    LoopEnd,
    UnixListening,
    ZenohEnd,
    default_socket,
    unix_connect,
)
from positioner.bus.protocol import Bus, BusError, Message, Publisher, Subscription
from positioner.bus.security import Credentials
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import pack_batch
from positioner.nodes import realtime as rt
from positioner.run.config import RunConfig


class Stop:
    """Set by SIGTERM/SIGINT; the loops look at it between samples."""

    def __init__(self) -> None:
        self.flag = False
        self.reason = ""
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._set)

    def _set(self, signum: int, frame: FrameType | None) -> None:
        self.flag = True
        self.reason = f"stopped by {signal.Signals(signum).name}"


BATCH_AGE_NS = 20_000_000  # a batch goes out once its first sample is this old (wall time)


class Outbox:
    """One publisher per channel, declared up front (a declaration costs a round trip to the
    router, which the first samples of a realtime run cannot afford) or on first use.

    With ``batch`` > 1 the 1 kHz channels' samples go out ``batch`` at a time, one put per
    channel (``channels.batch_of``; the bus unpacks them for every subscriber): all pending
    batches at once when one is full, when the oldest sample is ``BATCH_AGE_NS`` old, before
    any other message (so an event never overtakes the samples before it, and a node's
    ``node_counts`` at its end takes what waits).
    A node that dies loses its pending batches (at most ``batch`` samples a channel)."""

    def __init__(self, bus: Bus, channels: Iterable[ch.Channel] = (), batch: int = 1) -> None:
        self.bus = bus
        self.batch = batch
        wanted = list(channels)
        if batch > 1:
            wanted += [ch.batch_of(c) for c in wanted if c in ch.BATCHED]
        self.pubs: dict[str, Publisher] = {c.suffix: bus.publisher(c) for c in wanted}
        self.counts = events.Counts()  # what this node put on the router, per channel
        self.busy_ns = 0  # the time its puts took (the loop's cost of logging every sample)
        self._pending: dict[ch.Channel, list[bytes]] = {}
        self._since_ns = 0  # when the oldest pending sample came

    def put(self, out: ch.Out) -> None:
        if not out:
            return
        t0 = time.perf_counter_ns()
        full = False
        for channel, payload in out:
            if self.batch > 1 and channel in ch.BATCHED:
                pending = self._pending.get(channel)
                if pending is None:
                    pending = self._pending[channel] = []
                if not self._since_ns:
                    self._since_ns = t0
                pending.append(payload)
                full = full or len(pending) >= self.batch
            else:
                if self._since_ns:
                    self._put_batches()
                self._publisher(channel).put(payload)
            self.counts.add(channel.suffix)
        if full or (self._since_ns and t0 - self._since_ns >= BATCH_AGE_NS):
            self._put_batches()
        self.busy_ns += time.perf_counter_ns() - t0

    def _publisher(self, channel: ch.Channel) -> Publisher:
        p = self.pubs.get(channel.suffix)
        if p is None:
            p = self.pubs[channel.suffix] = self.bus.publisher(channel)
        return p

    def _put_batches(self) -> None:
        pending, self._pending, self._since_ns = self._pending, {}, 0
        for channel, payloads in pending.items():
            if len(payloads) == 1:  # alone, a sample goes as itself
                self._publisher(channel).put(payloads[0])
            else:
                self._publisher(ch.batch_of(channel)).put(pack_batch(payloads))

    def cost(self, samples: int, link: LoopEnd | None) -> dict[str, object]:
        """What publishing (and the loop's link) cost this node: for its end-of-run event."""
        out: dict[str, object] = {"publish_us_per_sample": round(
            self.busy_ns / 1e3 / max(1, samples), 2)}
        if link is not None:
            out["loop_link"] = {"kind": link.kind, **link.stats()}
        return out


# a reader of blocks (the logger, the calibrator) waits in steps this long when nothing is
# queued: a timed ``recv`` polls every 50 us for its first 5 ms, tens of thousands of wake-ups
# a second while samples come in bursts (a batch), CPU taken from the loop on a shared machine
IDLE_S = 1e-3


def take_all(sub: Subscription, idle_s: float = IDLE_S) -> list[Message]:
    """What ``sub`` holds, after one wait of ``idle_s`` if it held nothing (maybe nothing)."""
    got = sub.drain()
    if not got:
        time.sleep(idle_s)
        got = sub.drain()
    return got


def realtime_setup(priority: int) -> str:
    """``realtime.setup`` on the loop CPU, where this machine has one to spare."""
    return rt.setup(priority, rt.LOOP_CPU if (os.cpu_count() or 1) > 1 else 0)


def put_counts(box: Outbox, node: str, stamp_ns: int, received: events.Counts,
               extra: events.Detail | None = None) -> None:
    """A node's ``node_counts`` at its end, after its pending batches (best effort: the bus
    may be gone by then)."""
    try:
        box.put([(ch.EVENTS, events.node_counts(stamp_ns, node, box.counts, received,
                                                extra))])
    except BusError:
        pass


def metadata_from_file(path: Path | None) -> dict[str, dict[str, str]]:
    if path is None:
        return {}
    data = json.loads(Path(path).read_text())
    return {str(k): {str(a): str(b) for a, b in v.items()} for k, v in data.items()}


LINK_TIMEOUT_S = 30.0  # the source connects once it has seen the controller's token


def loop_socket(cfg: RunConfig) -> Path:
    return cfg.network.loop_socket or default_socket(cfg.run.rig)


def source_end(bus: Bus, cfg: RunConfig, credentials: Credentials | None,
               counts: events.Counts) -> LoopEnd:
    """The source's end of the loop's link (the controller listens: it is up by now)."""
    net = cfg.network
    if net.loop_link == "unix":
        return unix_connect(loop_socket(cfg), net.loop_spin_us, LINK_TIMEOUT_S)
    return ZenohEnd(bus, net.loop, (ch.HALL, ch.LASER), "command/*", ch.COMMAND_WAKE,
                    connect=True, credentials=credentials, counts=counts)


def controller_listens(bus: Bus, cfg: RunConfig, credentials: Credentials | None,
                       counts: events.Counts) -> UnixListening | LoopEnd:
    """The controller's side of the link, before the source comes: the unix link's listener
    (``accept`` it once the token is up), or the zenoh link's end."""
    net = cfg.network
    if net.loop_link == "unix":
        return UnixListening(loop_socket(cfg), net.loop_spin_us)
    return ZenohEnd(bus, net.loop, (ch.CURRENTS,), "sensors/*", ch.WAKE, connect=False,
                    credentials=credentials, counts=counts)
