"""Who is there: the nodes' liveliness tokens and the router, each followed in one place.

:class:`Liveliness` keeps the set of nodes whose token is alive (and when each left);
:class:`RouterPresence` says whether this session has its router and since when. Every
node's supervision, the launcher's start-up and router watch, the logger's outage events,
the calibrator's joiners, the monitor and the replay build on these two.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable

from positioner.bus.protocol import LIVELINESS_DELETE, LIVELINESS_PUT, Bus, BusError, Message
from positioner.datasets import events

# A client that loses its router loses every other node's token with it, although the nodes
# run on (the loop on its direct link): tokens count only while the router is there.
ROUTER_WAIT_S = 10.0  # without a router this long a node gives up (nothing is recorded)
GONE_CONFIRM_S = 0.05  # a token that left counts once the router has been there this long
PARENT_GRACE_S = 0.5  # after the router came back, the parent's token has this long to return


def node_of(m: Message) -> str:
    """The node a liveliness message is about (the last chunk of ``.../nodes/<name>``)."""
    return m.key.rsplit("/", 1)[-1]


class Liveliness:
    """The nodes' liveliness tokens as sets: ``alive`` now, ``seen`` ever, ``left`` (node ->
    when its token went). Tokens alive before it started are reported first (history)."""

    def __init__(self, bus: Bus, clock: Callable[[], float] = time.monotonic) -> None:
        self._watch = bus.watch_nodes()
        self._clock = clock
        self.alive: set[str] = set()
        self.seen: set[str] = set()
        self.left: dict[str, float] = {}

    def take(self, m: Message) -> str | None:
        """One liveliness message; the node when it joined, else None."""
        node = node_of(m)
        if m.encoding == LIVELINESS_PUT:
            self.alive.add(node)
            self.seen.add(node)
            self.left.pop(node, None)
            return node
        if m.encoding == LIVELINESS_DELETE:
            self.alive.discard(node)
            self.left[node] = self._clock()
        return None

    def poll(self, timeout: float = 0.0) -> list[str]:
        """What arrived (waiting up to ``timeout`` for the first); the nodes that joined."""
        got = self._watch.recv(timeout=timeout) if timeout > 0 else None
        joined = [] if got is None else [self.take(got)]
        joined += [self.take(m) for m in self._watch.drain()]
        return [n for n in joined if n is not None]

    def wait_up(self, names: Iterable[str], timeout_s: float,
                stop: Callable[[], bool] | None = None, what: str = "") -> None:
        """Until every one of ``names`` is alive; ``stop`` (a signal) raises
        KeyboardInterrupt; past ``timeout_s`` a BusError names the missing ones."""
        want = set(names)
        deadline = self._clock() + timeout_s
        self.poll()
        while not want <= self.alive:
            if stop is not None and stop():
                raise KeyboardInterrupt
            left = deadline - self._clock()
            if left <= 0:
                raise BusError(f"nodes {', '.join(sorted(want - self.alive))} did not come "
                               f"up within {timeout_s:g} s{what}")
            self.poll(min(left, 0.1))

    def wait_gone(self, names: Iterable[str], timeout_s: float,
                  stop: Callable[[], bool] | None = None) -> bool:
        """Until none of ``names`` is alive, ``timeout_s`` passed or ``stop``; whether they
        all went."""
        want = set(names)
        deadline = self._clock() + timeout_s
        self.poll()
        while want & self.alive:
            if self._clock() >= deadline or (stop is not None and stop()):
                return False
            self.poll(0.1)
        return True

    def close(self) -> None:
        self._watch.close()


def wait_for_nodes(bus: Bus, names: Iterable[str], timeout_s: float) -> None:
    """Until every one of ``names`` has its token on the bus (a BusError after
    ``timeout_s``)."""
    want = set(names)
    if not want:
        return
    live = Liveliness(bus)
    try:
        live.wait_up(want, timeout_s)
    finally:
        live.close()


class RouterPresence:
    """Whether this session has its router: ``look`` says when it went away and when it came
    back; ``away_since`` (None while it is there) and ``online_since`` tell since when."""

    def __init__(self, bus: Bus, clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self._clock = clock
        self.online_since = clock()
        self.away_since: float | None = None

    def look(self) -> float | None:
        """Look at the session now; the seconds it was away when it has just come back,
        else None."""
        now = self._clock()
        if self.bus.connected():
            if self.away_since is not None:
                away, self.away_since, self.online_since = now - self.away_since, None, now
                return away
        elif self.away_since is None:
            self.away_since = now
        return None

    def away_for(self) -> float:
        """How long the router has been away (0 while it is there)."""
        return 0.0 if self.away_since is None else self._clock() - self.away_since


class Supervision:
    """Follows the other nodes' liveliness tokens and the router, and notices that the
    launcher went away (its token left, or this process was orphaned) or that the router
    stayed away longer than ``ROUTER_WAIT_S``; ``reason`` says which."""

    def __init__(self, bus: Bus, parent: str | None) -> None:
        self.parent = parent
        self.ppid = os.getppid()
        self.nodes = Liveliness(bus)
        self.router = RouterPresence(bus)
        self.next_check = 0.0
        self.reason = ""
        self._lost = False

    @property
    def alive(self) -> set[str]:
        return self.nodes.alive

    def poll(self) -> None:
        self.nodes.poll()

    def gone(self, node: str) -> bool:
        """Whether a node that was seen has left (checked at most every 10 ms); while the
        router is away nobody can tell, so no."""
        self._tick(0.01)
        since = self.nodes.left.get(node)
        return since is not None and self.router.away_since is None and \
            time.monotonic() - max(since, self.router.online_since) > GONE_CONFIRM_S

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
        self.router.look()
        left = self.nodes.left.get(self.parent) if self.parent else None
        if os.getppid() != self.ppid:
            self._lost, self.reason = True, "its parent process went away"
        elif self.router.away_for() > ROUTER_WAIT_S:
            self._lost, self.reason = True, f"no router for {ROUTER_WAIT_S:g} s"
        elif left is not None and self.router.away_since is None and \
                now - max(left, self.router.online_since) > PARENT_GRACE_S:
            self._lost, self.reason = True, f"the {self.parent} went away"


class RouterOutage:
    """The logger's view of its router: a stretch without it becomes a ``router_outage``
    event once it is back (zenoh reconnects by itself)."""

    LOOK_EVERY_S = 0.05

    def __init__(self, bus: Bus) -> None:
        self.router = RouterPresence(bus)
        self.stamp = 0
        self.next = 0.0

    def look(self, now: float, stamp_ns: int) -> bytes | None:
        if now < self.next:
            return None
        self.next = now + self.LOOK_EVERY_S
        was_up = self.router.away_since is None
        away = self.router.look()
        if was_up and self.router.away_since is not None:
            self.stamp = stamp_ns  # the newest sample before it went
        if away is None:
            return None
        return events.event(self.stamp, "logger", events.Kind.ROUTER_OUTAGE,
                            {"down_ms": round(away * 1e3), "last_stamp_ns": self.stamp})
