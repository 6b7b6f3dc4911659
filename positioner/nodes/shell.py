"""The shell every node process shares: stop on a signal, one publisher per channel, its counts at the end."""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Iterable
from pathlib import Path
from types import FrameType

from positioner.bus.protocol import Bus, BusError, Publisher
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.nodes import realtime as rt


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


class Outbox:
    """One publisher per channel, declared up front (a declaration costs a round trip to the
    router, which the first samples of a realtime run cannot afford) or on first use."""

    def __init__(self, bus: Bus, channels: Iterable[ch.Channel] = ()) -> None:
        self.bus = bus
        self.pubs: dict[str, Publisher] = {c.suffix: bus.publisher(c) for c in channels}
        self.counts = events.Counts()  # what this node put on the router, per channel

    def put(self, out: ch.Out) -> None:
        for channel, payload in out:
            p = self.pubs.get(channel.suffix)
            if p is None:
                p = self.pubs[channel.suffix] = self.bus.publisher(channel)
            p.put(payload)
            self.counts.add(channel.suffix)


def realtime_setup(priority: int) -> str:
    """``realtime.setup`` on the loop CPU, where this machine has one to spare."""
    return rt.setup(priority, rt.LOOP_CPU if (os.cpu_count() or 1) > 1 else 0)


def put_counts(box: Outbox, node: str, stamp_ns: int, received: events.Counts) -> None:
    """A node's ``node_counts`` at its end (best effort: the bus may be gone by then)."""
    try:
        box.put([(ch.EVENTS, events.node_counts(stamp_ns, node, box.counts, received))])
    except BusError:
        pass


def metadata_from_file(path: Path | None) -> dict[str, dict[str, str]]:
    if path is None:
        return {}
    data = json.loads(Path(path).read_text())
    return {str(k): {str(a): str(b) for a, b in v.items()} for k, v in data.items()}
