"""The bus: one small transport protocol, two backends (DESIGN.md sections 3 and 9).

Nodes talk only to :class:`Bus`. :class:`MemoryBus` (here) is the soft backend for unit tests
and ``--in-process`` runs; :class:`positioner.bus.zenoh_session.ZenohBus` is the real one.
Both deliver the same :class:`Message` objects, so a node cannot tell them apart, and this
module never imports zenoh (an in-process run does not load it at all).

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
from functools import lru_cache
from types import TracebackType
from typing import Any, Protocol, Self, TypeVar

from positioner.datasets.channels import (
    ROOT,
    Channel,
    check_rig,
    key,
    node_token,
    nodes_expr,
    split_key,
)

LIVELINESS_PUT = "liveliness/put"
LIVELINESS_DELETE = "liveliness/delete"
JSON_ENCODING = "application/json"
PROTOBUF_ENCODING = "application/protobuf"
PROTO_PACKAGE = "positioner.v1"


H = TypeVar("H")


class BusError(RuntimeError):
    """A bus operation failed in a way the user can act on (unreachable router, port in use)."""


class BusOverflow(BusError):
    """A lossless (``block=True``) put found a subscription queue full."""


@dataclass(frozen=True, slots=True)
class Message:
    """One received sample: full key, payload bytes, encoding string (as zenoh prints it)."""

    key: str
    payload: bytes
    encoding: str


def encoding_of(channel: Channel) -> str:
    """Encoding string of a channel's payloads, the same text both backends deliver.

    Protobuf channels name their message type (``application/protobuf;positioner.v1.X``) so
    a generic subscriber (logger, replay) knows the schema without the channel table.
    """
    if channel.message.startswith("json:"):
        return JSON_ENCODING
    return f"{PROTOBUF_ENCODING};{PROTO_PACKAGE}.{channel.message}"


def key_expr(rig: str, expr: Channel | str) -> str:
    """Full key expression of a channel, a relative expression under the rig, or a full one.

    ``"**"`` -> ``positioner/<rig>/**``; ``"sensors/*"`` -> ``positioner/<rig>/sensors/*``;
    a string starting with ``positioner/`` is taken as already full.
    """
    if isinstance(expr, Channel):
        return key(rig, expr)
    if not expr or expr.startswith("/") or expr.endswith("/"):
        raise ValueError(
            f"key expression {expr!r} must be non-empty without a leading/trailing '/'"
        )
    return expr if expr.startswith(ROOT + "/") else key(rig, expr)


@lru_cache(maxsize=4096)
def matches(expr: str, full_key: str) -> bool:
    """Whether a concrete key matches a key expression with ``*`` (one chunk) and ``**`` (any).

    The subset of zenoh's key-expression language that the project uses; ``$*`` partial-chunk
    wildcards are refused rather than silently misread.
    """
    if "$" in expr:
        raise ValueError(f"key expression {expr!r}: '$*' wildcards are not supported")
    return _match(expr.split("/"), full_key.split("/"))


def _match(pat: list[str], chunks: list[str]) -> bool:
    if not pat:
        return not chunks
    head, rest = pat[0], pat[1:]
    if head == "**":
        return any(_match(rest, chunks[i:]) for i in range(len(chunks) + 1))
    if not chunks:
        return False
    return (head == "*" or head == chunks[0]) and _match(rest, chunks[1:])


class Handle(Protocol):
    """Something declared on the bus (token, queryable) that stops when closed."""

    def close(self) -> None: ...


class Publisher(Protocol):
    def put(self, payload: bytes) -> None: ...


class Subscription(Protocol):
    """A FIFO of received messages, read in the caller's thread."""

    def recv(self, timeout: float | None = None) -> Message | None: ...

    def drain(self) -> list[Message]: ...

    def close(self) -> None: ...


class Bus(Protocol):
    """The transport every node uses; see the module docstring of each backend."""

    rig: str

    def publisher(self, channel: Channel, *, block: bool = True) -> Publisher: ...

    def put(self, channel: Channel, payload: bytes) -> None: ...

    def subscribe(
        self, expr: Channel | str, *, capacity: int = 4096, lossy: bool = False
    ) -> Subscription: ...

    def token(self, node: str) -> Handle: ...

    def alive_nodes(self, timeout: float = 1.0) -> set[str]: ...

    def watch_nodes(self) -> Subscription: ...

    def serve(self, channel: Channel, handler: Callable[[], bytes | None]) -> Handle: ...

    def query(self, channel: Channel, timeout: float = 1.0) -> bytes | None: ...

    def connected(self) -> bool:
        """Whether this session reaches its router now (a client that lost it: False)."""
        ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None: ...


# --------------------------------------------------------------------------- in-memory backend


@dataclass(eq=False)
class MemorySubscription:
    """Queue of one subscriber. ``lossy`` keeps the newest ``capacity`` messages (a monitor)."""

    expr: str
    capacity: int
    lossy: bool = False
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
        msg = Message(full_key, payload, encoding)
        for s in targets:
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


class Closing:
    """A context manager that calls ``close`` on exit."""

    def close(self) -> None:  # overridden
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class SessionBase(Closing):
    """What both backends' sessions share: context manager, open check, handle bookkeeping."""

    rig: str
    _closed: bool
    _handles: list[Any]

    def _check_open(self) -> None:
        if self._closed:
            raise BusError(f"bus for rig {self.rig!r} is closed")

    def _remember(self, handle: H) -> H:
        self._handles.append(handle)
        return handle


class MemoryBus(SessionBase):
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
        self, expr: Channel | str, *, capacity: int = 4096, lossy: bool = False
    ) -> MemorySubscription:
        self._check_open()
        if capacity < 1:
            raise ValueError(f"subscription capacity must be >= 1, got {capacity}")
        sub = MemorySubscription(key_expr(self.rig, expr), capacity, lossy, _owner=self)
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
