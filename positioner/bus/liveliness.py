"""Who is there: the nodes' liveliness tokens and the router, followed once for every node."""

from __future__ import annotations

import os
import time
from collections.abc import Iterable

from positioner.bus.protocol import LIVELINESS_DELETE, LIVELINESS_PUT, Bus, BusError
from positioner.datasets import events

# A client that loses its router loses every other node's token with it, although the nodes
# run on (the loop on its direct link): tokens count only while the router is there.
ROUTER_WAIT_S = 10.0  # without a router this long a node gives up (nothing is recorded)
GONE_CONFIRM_S = 0.05  # a token that left counts once the router has been there this long
PARENT_GRACE_S = 0.5  # after the router came back, the parent's token has this long to return


class Supervision:
    """Follows the other nodes' liveliness tokens and the router, and notices that the
    launcher went away (its token left, or this process was orphaned) or that the router
    stayed away longer than ``ROUTER_WAIT_S``; ``reason`` says which."""

    def __init__(self, bus: Bus, parent: str | None) -> None:
        self.bus = bus
        self.parent = parent
        self.ppid = os.getppid()
        self.watch = bus.watch_nodes()
        self.alive: set[str] = set()
        self.left: dict[str, float] = {}  # node -> when its token left
        self.next_check = 0.0
        self.reason = ""
        self._lost = False
        self._online_since = time.monotonic()
        self._offline_since: float | None = None

    def poll(self) -> None:
        now = time.monotonic()
        for m in self.watch.drain():
            node = m.key.rsplit("/", 1)[-1]
            if m.encoding == LIVELINESS_PUT:
                self.alive.add(node)
                self.left.pop(node, None)
            elif m.encoding == LIVELINESS_DELETE:
                self.alive.discard(node)
                self.left[node] = now

    def gone(self, node: str) -> bool:
        """Whether a node that was seen has left (checked at most every 10 ms); while the
        router is away nobody can tell, so no."""
        self._tick(0.01)
        since = self.left.get(node)
        return since is not None and self._offline_since is None and \
            time.monotonic() - max(since, self._online_since) > GONE_CONFIRM_S

    def lost(self) -> bool:
        self._tick(0.1)
        return self._lost

    def give_up(self, reason: str) -> None:
        self._lost, self.reason = True, reason

    def _tick(self, every: float) -> None:
        now = time.monotonic()
        if now < self.next_check or self._lost:
            return
        self.next_check = now + every
        self.poll()
        if self.bus.connected():
            if self._offline_since is not None:
                self._offline_since, self._online_since = None, now
        elif self._offline_since is None:
            self._offline_since = now
        left = self.left.get(self.parent) if self.parent else None
        if os.getppid() != self.ppid:
            self._lost, self.reason = True, "its parent process went away"
        elif self._offline_since is not None and now - self._offline_since > ROUTER_WAIT_S:
            self._lost, self.reason = True, f"no router for {ROUTER_WAIT_S:g} s"
        elif left is not None and self._offline_since is None and \
                now - max(left, self._online_since) > PARENT_GRACE_S:
            self._lost, self.reason = True, f"the {self.parent} went away"


def wait_for_nodes(bus: Bus, names: Iterable[str], timeout_s: float) -> None:
    want = set(names)
    if not want:
        return
    watch = bus.watch_nodes()
    seen: set[str] = set()
    deadline = time.monotonic() + timeout_s
    try:
        while not want <= seen:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BusError(f"nodes {', '.join(sorted(want - seen))} did not come up "
                               f"within {timeout_s:g} s")
            m = watch.recv(timeout=min(left, 0.1))
            if m is not None and m.encoding == LIVELINESS_PUT:
                seen.add(m.key.rsplit("/", 1)[-1])
    finally:
        watch.close()

class RouterOutage:
    """The logger's view of its router: a stretch without it becomes a ``router_outage``
    event once it is back (zenoh reconnects by itself)."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.since: float | None = None
        self.stamp = 0
        self.next = 0.0

    def look(self, now: float, stamp_ns: int) -> bytes | None:
        if now < self.next:
            return None
        self.next = now + 0.05
        up = self.bus.connected()
        if not up and self.since is None:
            self.since, self.stamp = now, stamp_ns
        elif up and self.since is not None:
            down_ms = round((now - self.since) * 1e3)
            self.since = None
            return events.event(self.stamp, "logger", events.Kind.ROUTER_OUTAGE,
                                {"down_ms": down_ms, "last_stamp_ns": self.stamp})
        return None

