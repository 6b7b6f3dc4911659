"""The bus: one small transport protocol, two backends (DESIGN.md sections 3 and 9).

Nodes talk only to :class:`Bus`. ``bus.memory.MemoryBus`` is the soft backend for unit tests
and ``--in-process`` runs; :class:`positioner.bus.zenoh_session.ZenohBus` is the real one.
Both deliver the same :class:`Message` objects, so a node cannot tell them apart, and this
module never imports zenoh (an in-process run does not load it at all).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from types import TracebackType
from typing import Generic, Protocol, Self, TypeVar

from positioner.datasets.channels import (
    ROOT,
    Channel,
    batched,
    channel_of,
    key,
)
from positioner.datasets.codec import unpack_batch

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
    if channel.message.startswith("batch:"):
        return f"{PROTOBUF_ENCODING};{PROTO_PACKAGE}.Batch"
    return f"{PROTOBUF_ENCODING};{PROTO_PACKAGE}.{channel.message}"


def subscription_expr(full_expr: str) -> str:
    """What a subscription to ``full_expr`` declares: the expression and the batches below the
    keys it names (``.../sensors/hall`` -> ``.../sensors/hall/**``; ``**`` has them already)."""
    return full_expr if full_expr.endswith("**") else f"{full_expr}/**"


def unbatch(full_key: str, payload: bytes, encoding: str) -> list[Message]:
    """A received sample as its subscriber takes it: a batch (``<channel key>/batch``) as the
    messages in it, each on its channel's key with the channel's encoding; anything else as is.
    A batch that does not unpack is dropped (a node's batches come from ``pack_batch``)."""
    inner = batched(full_key)
    if inner is None:
        return [Message(full_key, payload, encoding)]
    try:
        parts = unpack_batch(payload)
        channel = channel_of(inner)
    except ValueError:
        return []
    enc = encoding_of(channel) if channel is not None else encoding
    return [Message(inner, p, enc) for p in parts]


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
        self, expr: Channel | str, *, capacity: int = 4096, lossy: bool = False,
        batches: bool = False
    ) -> Subscription:
        """The messages under ``expr``. A batch (``<channel key>/batch``) comes as the
        messages in it, or, with ``batches``, whole, on its own key (a reader that takes a
        block at once: the logger)."""
        ...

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


class SessionBase(Closing, Generic[H]):
    """What both backends' sessions share: context manager, open check, handle bookkeeping."""

    rig: str
    _closed: bool
    _handles: list[H]

    def _check_open(self) -> None:
        if self._closed:
            raise BusError(f"bus for rig {self.rig!r} is closed")

    def _remember(self, handle: H) -> H:
        self._handles.append(handle)
        return handle
