"""The in-memory backend of the bus (:class:`positioner.bus.protocol.Bus`): unit tests and
``--in-process`` runs.

MemoryBus is synchronous: ``put`` appends to every matching subscription's queue before it
returns, ``recv`` never waits (in one thread nothing could arrive while it waited), and no
thread is ever started. A full queue on a ``block=True`` publisher raises :class:`BusOverflow`
instead of deadlocking, and delivers to no one (all queues are checked first); a
``block=False`` publisher drops the message for the full subscription and counts it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from positioner.bus.protocol import (
    LIVELINESS_DELETE,
    LIVELINESS_PUT,
    BusOverflow,
    Message,
    SessionBase,
    encoding_of,
    key_expr,
    matches,
    subscription_expr,
    unbatch,
)
from positioner.datasets.channels import Channel, check_rig, key, node_token, nodes_expr, split_key


@dataclass(eq=False)
class MemorySubscription:
    """Queue of one subscriber. ``lossy`` keeps the newest ``capacity`` messages (a monitor)."""

    expr: str
    capacity: int
    lossy: bool = False
    batches: bool = False  # a batch delivered whole (``Bus.subscribe``)
    dropped: int = 0  # messages lost to a full queue (block=False puts, or lossy overflow)
    closed: bool = False
    _queue: deque[Message] = field(default_factory=deque)
    _owner: MemoryBus | None = None

    def full(self) -> bool:
        return not self.lossy and len(self._queue) >= self.capacity

    def _push(self, msg: Message) -> None:
        if len(self._queue) >= self.capacity:
            if not self.lossy:
                self.dropped += 1
                return
            self._queue.popleft()
            self.dropped += 1
        self._queue.append(msg)

    def recv(self, timeout: float | None = None) -> Message | None:
        """Next message or None; never waits (the bus is synchronous), whatever ``timeout``."""
        return self._queue.popleft() if self._queue else None

    def drain(self) -> list[Message]:
        out = list(self._queue)
        self._queue.clear()
        return out

    def __len__(self) -> int:
        return len(self._queue)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._queue.clear()
        if self._owner is not None:
            self._owner._forget_subscription(self)


class MemoryHub:
    """What several MemoryBus sessions in one process share: subscriptions, tokens, queryables."""

    def __init__(self) -> None:
        self.subscriptions: list[MemorySubscription] = []
        self.watchers: list[MemorySubscription] = []
        self.tokens: dict[str, int] = {}  # token key -> number of live declarations
        self.queryables: list[tuple[str, Callable[[], bytes | None]]] = []
        self._routes: dict[str, list[MemorySubscription]] = {}

    def changed(self) -> None:
        """Forget cached routes (a subscription came or went)."""
        self._routes.clear()

    def deliver(self, full_key: str, payload: bytes, encoding: str, *, block: bool) -> None:
        targets = self._routes.get(full_key)
        if targets is None:  # routes are cached per key until the subscriptions change
            targets = self._routes[full_key] = [s for s in self.subscriptions
                                                if matches(s.expr, full_key)]
        if block:
            full = [s.expr for s in targets if s.full()]
            if full:
                raise BusOverflow(
                    f"put on {full_key}: subscription queue {full[0]!r} is full "
                    f"(capacity reached; the in-memory bus cannot wait, so drain it faster)"
                )
        msgs: list[Message] | None = None
        for s in targets:
            if s.batches:
                s._push(Message(full_key, payload, encoding))
                continue
            if msgs is None:
                msgs = unbatch(full_key, payload, encoding)
            for msg in msgs:
                s._push(msg)

    def liveliness(self, token_key: str, kind: str) -> None:
        msg = Message(token_key, b"", kind)
        for w in self.watchers:
            if matches(w.expr, token_key):
                w._push(msg)


@dataclass(eq=False)
class _MemoryPublisher:
    bus: MemoryBus
    key: str
    encoding: str
    block: bool

    def put(self, payload: bytes) -> None:
        self.bus._check_open()
        self.bus.hub.deliver(self.key, bytes(payload), self.encoding, block=self.block)


@dataclass(eq=False)
class _MemoryHandle:
    on_close: Callable[[], None]
    closed: bool = False

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.on_close()


class MemoryBus(SessionBase["_MemoryHandle"]):
    """In-memory bus session; sessions built on one :class:`MemoryHub` see each other."""

    def __init__(self, rig: str = "sim0", hub: MemoryHub | None = None) -> None:
        self.rig = check_rig(rig)
        self.hub = hub if hub is not None else MemoryHub()
        self._subs: list[MemorySubscription] = []
        self._handles: list[_MemoryHandle] = []
        self._closed = False

    # -- pub/sub
    def publisher(self, channel: Channel, *, block: bool = True) -> _MemoryPublisher:
        self._check_open()
        return _MemoryPublisher(self, key(self.rig, channel), encoding_of(channel), block)

    def put(self, channel: Channel, payload: bytes) -> None:
        self.publisher(channel).put(payload)

    def subscribe(
        self, expr: Channel | str, *, capacity: int = 4096, lossy: bool = False,
        batches: bool = False
    ) -> MemorySubscription:
        self._check_open()
        if capacity < 1:
            raise ValueError(f"subscription capacity must be >= 1, got {capacity}")
        sub = MemorySubscription(subscription_expr(key_expr(self.rig, expr)), capacity, lossy,
                                 batches, _owner=self)
        matches(sub.expr, sub.expr)  # refuse unsupported syntax now, not at the first put
        self.hub.subscriptions.append(sub)
        self.hub.changed()
        self._subs.append(sub)
        return sub

    # -- liveliness
    def token(self, node: str) -> _MemoryHandle:
        self._check_open()
        tkey = node_token(self.rig, node)
        hub = self.hub
        hub.tokens[tkey] = hub.tokens.get(tkey, 0) + 1
        if hub.tokens[tkey] == 1:
            hub.liveliness(tkey, LIVELINESS_PUT)

        def undeclare() -> None:
            hub.tokens[tkey] -= 1
            if hub.tokens[tkey] == 0:
                del hub.tokens[tkey]
                hub.liveliness(tkey, LIVELINESS_DELETE)

        return self._remember(_MemoryHandle(undeclare))

    def alive_nodes(self, timeout: float = 1.0) -> set[str]:
        self._check_open()
        expr = nodes_expr(self.rig)
        return {split_key(k)[1].rsplit("/", 1)[1] for k in self.hub.tokens if matches(expr, k)}

    def watch_nodes(self) -> MemorySubscription:
        """Join/leave events; tokens already alive are reported first (zenoh ``history``)."""
        self._check_open()
        sub = MemorySubscription(nodes_expr(self.rig), 4096, _owner=self)
        for tkey in self.hub.tokens:
            if matches(sub.expr, tkey):
                sub._push(Message(tkey, b"", LIVELINESS_PUT))
        self.hub.watchers.append(sub)
        self._subs.append(sub)
        return sub

    # -- queryable
    def serve(self, channel: Channel, handler: Callable[[], bytes | None]) -> _MemoryHandle:
        self._check_open()
        entry = (key(self.rig, channel), handler)
        self.hub.queryables.append(entry)
        return self._remember(_MemoryHandle(lambda: self.hub.queryables.remove(entry)))

    def query(self, channel: Channel, timeout: float = 1.0) -> bytes | None:
        """First non-None answer of the queryables serving the channel, else None."""
        self._check_open()
        k = key(self.rig, channel)
        for qkey, handler in list(self.hub.queryables):
            if qkey == k:
                answer = handler()
                if answer is not None:
                    return bytes(answer)
        return None

    def connected(self) -> bool:
        return not self._closed

    # -- lifetime
    def close(self) -> None:
        """Undeclare everything this session declared (its tokens leave, as on a crash)."""
        if self._closed:
            return
        self._closed = True
        for sub in list(self._subs):
            sub.close()
        for h in list(self._handles):
            h.close()

    @property
    def closed(self) -> bool:
        return self._closed


    def _forget_subscription(self, sub: MemorySubscription) -> None:
        for lst in (self.hub.subscriptions, self.hub.watchers, self._subs):
            if sub in lst:
                lst.remove(sub)
        self.hub.changed()
