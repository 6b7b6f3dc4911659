"""The Zenoh backend of :class:`positioner.bus.protocol.Bus` (the router: ``bus.router``).

One piece past 400 lines: the session and its publishers, subscriptions and queryables are
one object whose length is the binding's quirks, each handled where it bites (the list below).

Why it looks the way it does (DESIGN.md section 9, re-measured with zenoh-python 1.10.2):

- Every config sets ``listen/endpoints`` (zenoh's defaults are ``tcp/[::]``) and turns multicast
  and gossip scouting off, so nothing leaves loopback unless asked and clients find the router
  only where told.
- ``transport/unicast/lowlatency`` needs ``transport/unicast/qos/enabled=false``: with QoS left
  on, ``zenoh.open`` fails with "'qos' and 'lowlatency' options are incompatible".
- A client with ``connect/timeout_ms`` + ``connect/exit_on_failure`` fails ``zenoh.open`` within
  the timeout when the router is absent (without a timeout a refused port fails at once, but a
  black-holed address would wait for the OS); a busy listen port fails at once. Both become a
  one-line :class:`BusError`.
- Reception goes through a ``FifoChannel`` read in the caller's thread. Zenoh's handler has no
  ``recv(timeout)``: ``recv(None)`` blocks in Rust with the GIL released (lowest latency),
  a finite timeout polls ``try_recv`` (50 µs steps for the first few ms, then 1 ms).
- Python-callback queryables start a non-daemon "pyo3-closure" thread that blocks interpreter
  exit forever unless undeclared before exit (even ``atexit`` is too late: non-daemon threads
  are joined first). ``serve`` therefore reads queries from a FIFO in its own daemon thread.
- ``close()`` undeclares subscribers first (a full FIFO with a BLOCK publisher behind it makes
  ``Session.close`` wait ~10 s) and bounds ``Session.close`` in a helper thread. Blocking reads
  go through ``.handler``: a thread blocked in ``Subscriber.recv``/``Queryable.recv`` holds a
  pyo3 borrow, and ``undeclare()`` from another thread then raises "Already borrowed".
- ``ZENOH_RUNTIME`` is read when the first session opens (the runtime is lazy), so
  :func:`tune_process` works if called before any ``ZenohBus``/``Router`` is created; with it a
  client process runs 2 zenoh threads instead of 9.
- Sessions do not survive ``fork``: start node processes with ``spawn`` or a fresh interpreter.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from functools import partial

import zenoh

from positioner.bus.liveliness import node_of
from positioner.bus.protocol import (
    LIVELINESS_DELETE,
    LIVELINESS_PUT,
    BusError,
    Message,
    SessionBase,
    key_expr,
    subscription_expr,
    unbatch,
)
from positioner.bus.zenoh_config import (
    CLOSE_TIMEOUT_S,
    DEFAULT_ENDPOINT,
    RUNTIME_TUNING,
    bounded,
    clean_error,
    free_port,
    open_session,
    quiet,
    tune_process,
    zenoh_config,
)
from positioner.datasets.channels import (
    Channel,
    batched,
    check_rig,
    key,
    node_token,
    nodes_expr,
)

log = logging.getLogger(__name__)

_POLL_FINE_S = 50e-6  # poll step while a wait is young (a 1 kHz loop waits < 1 ms)
_POLL_FINE_FOR_S = 5e-3
_POLL_COARSE_S = 1e-3
# connected() looks at the session's routers at most this often (each look costs 3-16 us
# of a 1 kHz loop, 2026-12-20; a router lost is seen by zenoh itself no sooner)
CONNECTED_FRESH_NS = 1_000_000
# alive_nodes has the whole history once no answer came for this long (they came within
# 3-7 ms of the subscriber's declaration here, 2026-12-20)
_HISTORY_QUIET_S = 0.05

__all__ = [
    "DEFAULT_ENDPOINT",
    "RUNTIME_TUNING",
    "BusError",
    "ZenohBus",
    "free_port",
    "tune_process",
    "zenoh_config",
]

def _zenoh_encoding(channel: Channel) -> zenoh.Encoding:
    if channel.message.startswith("json:"):
        return zenoh.Encoding.APPLICATION_JSON
    if channel.message.startswith("batch:"):
        return zenoh.Encoding.APPLICATION_PROTOBUF.with_schema("positioner.v1.Batch")
    return zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(f"positioner.v1.{channel.message}")


class _Handle:
    """Token or queryable: ``close()`` undeclares once; later calls do nothing."""

    def __init__(self, undeclare: Callable[[], object], after: Callable[[], None] | None = None):
        self._undeclare: Callable[[], object] | None = undeclare
        self._after = after

    def close(self) -> None:
        undeclare, self._undeclare = self._undeclare, None
        if undeclare is not None:
            quiet(undeclare)()
            if self._after is not None:
                self._after()


class ZenohPublisher:
    """Declared publisher of one channel; ``block`` picks BLOCK (lossless) or DROP."""

    def __init__(self, pub: zenoh.Publisher, full_key: str):
        self._pub = pub
        self.key = full_key

    def put(self, payload: bytes) -> None:
        try:
            self._pub.put(payload)
        except zenoh.ZError as e:
            raise BusError(f"put on {self.key}: {clean_error(e)}") from None

    def close(self) -> None:
        quiet(self._pub.undeclare)()


class ZenohSubscription:
    """A zenoh subscriber with a FIFO (or ring) handler, read in the caller's thread."""

    def __init__(self, sub: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]], *,
                 liveliness: bool = False, batches: bool = False):
        self._sub: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]] | None = sub
        # Read through the handler, not the Subscriber: a thread blocked in Subscriber.recv
        # holds a pyo3 borrow and a concurrent undeclare() fails with "Already borrowed".
        self._handler: zenoh.handlers.Handler[zenoh.Sample] | None = sub.handler
        self._liveliness = liveliness
        self._batches = batches  # a batch delivered whole (``Bus.subscribe``)
        self._closed = False
        self._unpacked: deque[Message] = deque()  # the rest of a batch, for the next recv

    def _message(self, s: zenoh.Sample) -> Message | None:
        """The sample as a message; a batch's first message (the rest queued): None if empty."""
        if self._liveliness:
            kind = LIVELINESS_PUT if s.kind == zenoh.SampleKind.PUT else LIVELINESS_DELETE
            return Message(str(s.key_expr), b"", kind)
        full_key = str(s.key_expr)
        if self._batches or batched(full_key) is None:
            return Message(full_key, s.payload.to_bytes(), str(s.encoding))
        msgs = unbatch(full_key, s.payload.to_bytes(), str(s.encoding))
        self._unpacked.extend(msgs[1:])
        return msgs[0] if msgs else None

    def _try(self) -> Message | None:
        if self._unpacked:
            return self._unpacked.popleft()
        while not self._closed and self._handler is not None:
            try:
                sample: zenoh.Sample | None = self._handler.try_recv()
            except zenoh.ZError:  # undeclared meanwhile
                return None
            if sample is None:
                return None
            m = self._message(sample)
            if m is not None:
                return m
        return None

    def recv(self, timeout: float | None = None) -> Message | None:
        """Next message; waits up to ``timeout`` s (None: forever, 0: poll). None if none/closed."""
        s = self._try()
        if s is not None:
            return s
        if self._closed or (timeout is not None and timeout <= 0):
            return None
        if timeout is None:
            handler = self._handler
            while handler is not None and not self._closed:
                try:
                    m = self._message(handler.recv())
                except zenoh.ZError:  # closed while waiting
                    return None
                if m is not None:
                    return m
            return None
        start = time.monotonic()
        deadline = start + timeout
        while True:
            now = time.monotonic()
            if now >= deadline:
                return None
            step = _POLL_FINE_S if now - start < _POLL_FINE_FOR_S else _POLL_COARSE_S
            time.sleep(min(step, deadline - now))
            s = self._try()
            if s is not None:
                return s
            if self._closed:
                return None

    def drain(self) -> list[Message]:
        out = []
        while (s := self._try()) is not None:
            out.append(s)
        return out

    def close(self) -> None:
        """Undeclare, then empty the FIFO and drop it.

        A zenoh rx thread blocked pushing into a full FIFO stays blocked after ``undeclare``
        (the receiver is still alive), and ``Session.close`` then times out after 10 s; emptying
        the queue lets the pending push finish, dropping the receiver fails any later one.
        """
        if self._closed:
            return
        self._closed = True
        if self._sub is not None:
            quiet(self._sub.undeclare)()
        handler, self._handler = self._handler, None
        idle, give_up = 0, time.monotonic() + 1.0
        while idle < 2 and time.monotonic() < give_up:  # two empty looks 1 ms apart
            try:
                got = handler.try_recv() if handler is not None else None
            except zenoh.ZError:
                got = None
            if got is None:
                idle += 1
                time.sleep(0.001)
            else:
                idle = 0
        del handler
        self._sub = None


class ZenohBus(SessionBase[_Handle]):
    """A bus session over zenoh (client of a router by default). See the module docstring."""

    def __init__(
        self,
        rig: str = "sim0",
        *,
        mode: str = "client",
        connect: Iterable[str] = (),
        listen: Iterable[str] = (),
        low_latency: bool = True,
        connect_timeout: float = 2.0,
        config_overrides: Mapping[str, object] | None = None,
    ) -> None:
        self.rig = check_rig(rig)
        connect, listen = list(connect), list(listen)
        cfg = zenoh_config(
            mode, connect, listen, low_latency=low_latency, connect_timeout=connect_timeout,
            overrides=config_overrides,
        )
        where = f"connect={cfg.get_json('connect/endpoints')}"
        if mode != "client":
            where += f", listen={cfg.get_json('listen/endpoints')}"
        try:
            self._session = open_session(cfg, f"zenoh {mode} session for rig {rig!r} ({where})")
        except BusError as e:
            if mode == "client" and "Unable to connect" in str(e):
                authed = any(k.startswith(("transport/auth", "transport/link/tls/connect_"))
                             for k in (config_overrides or {}))
                raise BusError(f"{e}: no router there, or it refused "
                               + ("these credentials" if authed else
                                  "a client without credentials (--user/--password-file)")
                               ) from None
            raise
        self._subs: list[ZenohSubscription] = []
        self._handles: list[_Handle] = []
        self._pubs: list[ZenohPublisher] = []
        self._lock = threading.Lock()
        self._closed = False
        self._client = mode == "client"
        self._connected_at = 0  # monotonic ns of the last look at the session's routers
        self._connected = True

    # -- pub/sub
    def publisher(self, channel: Channel, *, block: bool = True) -> ZenohPublisher:
        """``block=True``: BLOCK congestion control, the lossless data path to the logger;
        ``block=False``: DROP, for anything a slow receiver must not be able to stall."""
        self._check_open()
        full_key = key(self.rig, channel)
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        pub = self._session.declare_publisher(
            full_key,
            encoding=_zenoh_encoding(channel),
            congestion_control=cc,
            reliability=zenoh.Reliability.RELIABLE,
        )
        p = ZenohPublisher(pub, full_key)
        self._pubs.append(p)
        return p

    def put(self, channel: Channel, payload: bytes) -> None:
        """One-off put (BLOCK, reliable); declare a publisher for anything periodic."""
        self._check_open()
        try:
            self._session.put(
                key(self.rig, channel), payload, encoding=_zenoh_encoding(channel),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        except zenoh.ZError as e:
            raise BusError(f"put on {key(self.rig, channel)}: {clean_error(e)}") from None

    def subscribe(
        self, expr: Channel | str, *, capacity: int = 4096, lossy: bool = False,
        batches: bool = False
    ) -> ZenohSubscription:
        """FIFO subscription: when full it back-pressures the network (lossless, the logger);
        ``lossy=True`` keeps only the newest ``capacity`` samples (monitors); ``batches``: a
        batch comes whole (``Bus.subscribe``)."""
        self._check_open()
        if capacity < 1:
            raise ValueError(f"subscription capacity must be >= 1, got {capacity}")
        expr_s = subscription_expr(key_expr(self.rig, expr))
        handler: zenoh.handlers.RingChannel[zenoh.Sample] | \
            zenoh.handlers.FifoChannel[zenoh.Sample] = (
                zenoh.handlers.RingChannel(capacity) if lossy
                else zenoh.handlers.FifoChannel(capacity))
        try:
            sub = self._session.declare_subscriber(expr_s, handler)
        except zenoh.ZError as e:
            raise ValueError(f"key expression {expr_s!r}: {clean_error(e)}") from None
        s = ZenohSubscription(sub, batches=batches)
        self._subs.append(s)
        return s

    # -- liveliness
    def token(self, node: str) -> _Handle:
        self._check_open()
        tok = self._session.liveliness().declare_token(node_token(self.rig, node))
        return self._remember(_Handle(tok.undeclare))

    def alive_nodes(self, timeout: float = 1.0) -> set[str]:
        """Names of nodes whose liveliness token is alive.

        Read from a liveliness subscriber's history, not a liveliness get. Measured with
        1.10.2 on 2026-12-20 (a child session declaring subscribers, publishers, a
        queryable and then its token, through the router): after a watcher had seen the
        token, a liveliness get came back empty for up to 380 ms on a quiet machine and
        720 ms under load (27 of 30 and 11 of 40 trials), while a subscriber declared
        with history reported the token within 3-7 ms every time. The answers are
        gathered until ``_HISTORY_QUIET_S`` passes without a new one; a rig with no
        node alive costs the whole ``timeout``.
        """
        self._check_open()
        watch = self._node_watch()
        names: set[str] = set()
        try:
            give_up = time.monotonic() + timeout
            m = watch.recv(timeout=timeout)
            while m is not None:
                name = node_of(m)
                if m.encoding == LIVELINESS_PUT:
                    names.add(name)
                else:
                    names.discard(name)
                m = watch.recv(timeout=min(_HISTORY_QUIET_S, max(0.0, give_up - time.monotonic())))
        finally:
            watch.close()
        return names

    def watch_nodes(self) -> ZenohSubscription:
        """Join/leave of node tokens; tokens already alive are reported first (``history``)."""
        self._check_open()
        s = self._node_watch()
        self._subs.append(s)
        return s

    def _node_watch(self) -> ZenohSubscription:
        """A liveliness subscriber of this rig's node tokens, the alive ones first."""
        sub = self._session.liveliness().declare_subscriber(
            nodes_expr(self.rig), zenoh.handlers.FifoChannel(1024), history=True
        )
        return ZenohSubscription(sub, liveliness=True)

    # -- queryable
    def serve(self, channel: Channel, handler: Callable[[], bytes | None]) -> _Handle:
        """Answer queries on ``channel`` with ``handler()`` (None: no answer).

        Queries are read from a FIFO by a daemon thread of ours, not a zenoh callback (see
        the module docstring); keep ``handler`` cheap, e.g. return the cached record bytes.
        """
        self._check_open()
        full_key = key(self.rig, channel)
        encoding = _zenoh_encoding(channel)
        queryable = self._session.declare_queryable(
            full_key, zenoh.handlers.FifoChannel(64), complete=True
        )
        queries = queryable.handler  # not queryable.recv: undeclare would hit "Already borrowed"

        def pump() -> None:
            while True:
                try:
                    query = queries.recv()
                except zenoh.ZError:  # undeclared: stop
                    return
                with query:
                    try:
                        payload = handler()
                    except Exception as e:  # a broken handler must not kill the server
                        log.exception("queryable %s handler failed", full_key)
                        text = f"{type(e).__name__}: {e}"  # e is unbound after the block
                        quiet(partial(query.reply_err, text))()
                        continue
                    if payload is not None:
                        quiet(partial(query.reply, full_key, payload, encoding=encoding))()

        thread = threading.Thread(target=pump, name=f"serve:{channel.suffix}", daemon=True)
        thread.start()
        return self._remember(_Handle(queryable.undeclare, lambda: thread.join(1.0)))

    def query(self, channel: Channel, timeout: float = 1.0) -> bytes | None:
        """The first answer of whoever serves ``channel``, or None after ``timeout`` s."""
        self._check_open()
        try:
            for reply in self._session.get(key(self.rig, channel), timeout=timeout):
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
        except zenoh.ZError as e:
            raise BusError(f"query {key(self.rig, channel)}: {clean_error(e)}") from None
        return None

    def connected(self) -> bool:
        """A client reaches its router (zenoh reconnects by itself when one comes back, and
        re-declares the session's subscribers and tokens); peers and routers: True."""
        if self._closed:
            return False
        if not self._client:
            return True
        now = time.monotonic_ns()
        if now - self._connected_at < CONNECTED_FRESH_NS:  # a lockstep source asks per sample
            return self._connected
        try:
            self._connected = bool(self._session.info.routers_zid())
        except zenoh.ZError:
            self._connected = False
        self._connected_at = now
        return self._connected

    # -- lifetime
    def close(self) -> None:
        """Undeclare everything, then close the session; idempotent and bounded in time."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for s in self._subs:  # first: frees a zenoh thread blocked on a full FIFO
            s.close()
        for h in self._handles:
            h.close()
        for p in self._pubs:
            p.close()
        bounded(self._session.close, CLOSE_TIMEOUT_S, f"zenoh session close (rig {self.rig})")

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def session(self) -> zenoh.Session:
        """The underlying session, for diagnostics (tests, benchmarks); nodes use the API."""
        return self._session
