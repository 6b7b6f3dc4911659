"""The zenoh side of a session: its config (every network-facing default made explicit and
local), the process tuning for latency, and opening and closing sessions within bounds.
See ``zenoh_session`` for why each setting is what it is (DESIGN.md section 9)."""

from __future__ import annotations

import ctypes
import hashlib
import json
import logging
import os
import re
import socket
import sys
import threading
from collections.abc import Callable, Iterable, Mapping

import zenoh

from positioner.bus.protocol import BusError
from positioner.bus.security import DEFAULT_LISTEN

log = logging.getLogger(__name__)

RUNTIME_TUNING = "(rx:(handover:app),tx:(handover:app),acc:(handover:app),net:(handover:app))"
DEFAULT_ENDPOINT = DEFAULT_LISTEN  # where a client looks for its router unless told
CLOSE_TIMEOUT_S = 5.0
_MODES = ("client", "peer", "router")
_PR_SET_TIMERSLACK = 29


def tune_process(runtime: bool = True) -> None:
    """Latency tuning for a node process; call it first thing, before any session opens.

    Sets ``ZENOH_RUNTIME`` (unless the user set it, or ``runtime`` is False) so zenoh's
    rx/tx/acceptor/net work runs on the app runtime (fewer cross-CPU wake-ups: ping-pong
    90-100 µs instead of 190-330 µs), shortens the GIL switch interval so a busy Python thread
    cannot hold a receiver for 5 ms, and on Linux lowers the timer slack so the
    ``recv(timeout)`` poll sleeps ~60 µs, not ~110.

    Not for a process that runs a router with zenoh's queued transport (the launcher's):
    there a receive task blocked pushing into a full queue (BLOCK) holds one of the app
    runtime's few threads, the task that would empty that queue gets none, and after 5 s
    zenoh closes the link of the subscriber that was waiting (seen: a logger that stopped
    receiving when the source was killed mid-run).
    """
    if runtime:
        os.environ.setdefault("ZENOH_RUNTIME", RUNTIME_TUNING)
    sys.setswitchinterval(0.0002)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None).prctl(_PR_SET_TIMERSLACK, 1000, 0, 0, 0)
        except (OSError, AttributeError):  # not fatal: only the poll granularity suffers
            pass


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on ``host`` (for tests and the launcher; racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def zenoh_config(
    mode: str = "client",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    *,
    low_latency: bool = True,
    connect_timeout: float = 2.0,
    overrides: Mapping[str, object] | None = None,
) -> zenoh.Config:
    """A zenoh config with every network-facing default made explicit and local.

    Empty ``connect`` on a client means the router at :data:`DEFAULT_ENDPOINT`; empty
    ``listen`` means that endpoint for a router, ``tcp/127.0.0.1:0`` for a peer, none for a
    client. ``overrides`` maps config paths to JSON-able values, applied last.
    """
    if mode not in _MODES:
        raise ValueError(f"zenoh mode {mode!r} is not one of {', '.join(_MODES)}")
    connect = list(connect) or ([DEFAULT_ENDPOINT] if mode == "client" else [])
    listen = list(listen)
    if not listen:
        listen = {"router": [DEFAULT_ENDPOINT], "peer": ["tcp/127.0.0.1:0"]}.get(mode, [])
    cfg = zenoh.Config()
    settings: dict[str, object] = {
        "mode": mode,
        "connect/endpoints": connect,
        "listen/endpoints": listen,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "scouting/delay": 0,  # peers/routers otherwise wait 500 ms at open for scouting
    }
    if connect:
        settings["connect/timeout_ms"] = max(1, int(connect_timeout * 1000))
        settings["connect/exit_on_failure"] = True
    if low_latency:
        settings["transport/unicast/lowlatency"] = True
        settings["transport/unicast/qos/enabled"] = False  # required with lowlatency
    settings.update(overrides or {})
    for path, value in settings.items():
        try:
            cfg.insert_json5(path, json.dumps(value))
        except zenoh.ZError as e:
            raise BusError(f"zenoh config {path}={value!r}: {clean_error(e)}") from None
    return cfg


# The pipeline's nodes take no loss (the logger records every sample, the calibrator fits
# every scan sample, the loop's ends over the router answer every one); anyone else on a
# router (a monitor, a view) may lose samples rather than slow the run. Zenoh's congestion
# control is the publisher's, per message, so a router cannot tell them apart by it; it can by
# the peer's zid (``qos/network`` rules, zenoh 1.x). So each node of a rig has a zid of its own,
# known before it connects, and a router's egress rules are: DROP for every put under
# ``positioner/**``, then BLOCK again towards the rig's nodes.
LOSSLESS_NODES = ("source", "controller", "calibrator", "logger")


def node_zid(rig: str, node: str) -> str:
    """The zenoh id a node of ``rig`` opens its session with: 32 hex digits from the rig and
    the node's name (no leading 0, which zenoh refuses). One such node per rig and router: a
    second one is refused at connect."""
    digest = hashlib.sha256(f"positioner/{rig}/{node}".encode()).hexdigest()[:32]
    return ("8" + digest[1:]) if digest[0] == "0" else digest


def lossless_egress(rigs: Iterable[str]) -> list[dict[str, object]]:
    """A router's ``qos/network`` rules: samples are dropped rather than wait for a slow
    subscriber, except towards the nodes of ``rigs`` (``node_zid``), which get them all."""
    zids = [node_zid(r, n) for r in rigs for n in LOSSLESS_NODES]
    return [{"id": "egress-drop", "flows": ["egress"], "messages": ["put", "delete"],
             "key_exprs": ["positioner/**"], "overwrite": {"congestion_control": "drop"}},
            {"id": "egress-block-to-nodes", "flows": ["egress"], "messages": ["put", "delete"],
             "zids": zids, "key_exprs": ["positioner/**"],
             "overwrite": {"congestion_control": "block"}}]


def clean_error(err: BaseException) -> str:
    """Zenoh errors end with ``at /root/.cargo/...rs:NN.``; keep the part a user can read."""
    text = re.sub(r"\s*at /\S+\.rs:\d+\.?", "", str(err))
    return " ".join(text.split()).rstrip(". ") or type(err).__name__


def open_session(cfg: zenoh.Config, what: str) -> zenoh.Session:
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as e:
        raise BusError(f"cannot open {what}: {clean_error(e)}") from None


def bounded(fn: Callable[[], object], timeout: float, what: str) -> None:
    """Run ``fn`` in a daemon thread and stop waiting after ``timeout`` (close never hangs)."""
    t = threading.Thread(target=quiet(fn), name=f"close:{what}", daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        log.warning("%s did not finish within %.1f s; abandoning it", what, timeout)


def quiet(fn: Callable[[], object]) -> Callable[[], None]:
    def run() -> None:
        try:
            fn()
        except zenoh.ZError:  # already undeclared / session already closed
            pass

    return run
