"""The wire's event vocabulary (DESIGN.md section 3, ``events``): JSON
``{stamp_ns, node, type, detail}``.

Every event type is a member of :class:`Kind`; each payload that more than one place builds
has one builder here, and every reader of an event's type asks :func:`kind_of`.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from enum import StrEnum

from positioner.datasets import channels as ch
from positioner.datasets.codec import Json, decode_json, encode_json

# an experiment with this figure is a calibration scan (the calibrator fits when it ends)
CALIBRATION_FIGURE = "calibration"


class Kind(StrEnum):
    """The ``type`` of an event. A member is its string (``Kind.FAULT == "fault"``)."""

    EXPERIMENT_START = "experiment_start"
    EXPERIMENT_END = "experiment_end"
    SAFE_STATE = "safe_state"  # the source dropped the currents (watchdog, stop)
    RESUMED = "resumed"  # commands came back after a safe state
    FAULT = "fault"
    SENSOR_TIMEOUT = "sensor_timeout"
    NODE_LOST = "node_lost"  # the launcher: a node died or failed, and the run stops
    STOPPED = "stopped"  # the source stopped before the end of the run (its detail says why)
    RUN_END = "run_end"
    # a publishing node's accounting at its end (the source's is in run_end, or in this when
    # it stopped early): {"node", "published": {suffix: n}, "received": {suffix: n}}
    NODE_COUNTS = "node_counts"
    # the logger's session had no router for a while: {"down_ms", "last_stamp_ns"}
    ROUTER_OUTAGE = "router_outage"
    # calibration (DESIGN.md section 6): the calibrator fitted a scan (or could not), the
    # controller received a record (the source goes on after a scan once it has), and the
    # controller decodes with a record from this experiment on
    CALIBRATION_FITTED = "calibration_fitted"
    CALIBRATION_FAILED = "calibration_failed"
    CALIBRATION_RECEIVED = "calibration_received"
    CALIBRATION_LOADED = "calibration_loaded"
    REALTIME = "realtime"  # what a realtime node got of CPU pinning, SCHED_FIFO and mlockall


# what a report lists as a fault of the run
FAULTS = (Kind.FAULT, Kind.SAFE_STATE, Kind.SENSOR_TIMEOUT, Kind.NODE_LOST,
          Kind.CALIBRATION_FAILED, Kind.STOPPED, Kind.ROUTER_OUTAGE)

# an event's detail as built: what json.dumps takes (its shape is each builder's to say)
Detail = Mapping[str, object]


def event(stamp_ns: int, node: str, kind: Kind, detail: Detail | None = None) -> bytes:
    return encode_json({"stamp_ns": int(stamp_ns), "node": node, "type": str(kind),
                        "detail": {} if detail is None else dict(detail)})


def safe_state(stamp_ns: int, node: str, reason: str, last_command_ns: int, seq: int,
               timeout_ns: int | None = None) -> bytes:
    """The source dropped the currents: ``reason`` ("no command": the watchdog after
    ``timeout_ns``; "stopped"), the arrival of the last command applied (None: none was)."""
    detail: dict[str, object] = {"reason": reason,
                                 "last_command_ns": last_command_ns if last_command_ns >= 0
                                 else None}
    if timeout_ns is not None:
        detail["timeout_ns"] = timeout_ns
    detail["seq"] = seq
    return event(stamp_ns, node, Kind.SAFE_STATE, detail)


def resumed(stamp_ns: int, node: str, seq: int) -> bytes:
    return event(stamp_ns, node, Kind.RESUMED, {"seq": seq})


def fault(stamp_ns: int, node: str, reason: str, **detail: object) -> bytes:
    return event(stamp_ns, node, Kind.FAULT, {"reason": reason, **detail})


def decode(payload: bytes) -> Json | None:
    """An event's JSON object, or None where the payload is not one."""
    try:
        e = decode_json(payload)
    except ValueError:
        return None
    return e if isinstance(e, dict) else None


def kind_of(payload: bytes) -> tuple[str, str, int]:
    """An event's type, node and stamp ("", "", 0 when the payload is not an event)."""
    e = decode(payload)
    if e is None:
        return "", "", 0
    try:
        stamp = int(e.get("stamp_ns", 0))
    except (ValueError, TypeError):
        return "", "", 0
    return str(e.get("type", "")), str(e.get("node", "")), stamp


def is_event(payload: bytes, kind: Kind) -> bool:
    return kind_of(payload)[0] == kind


def detail_of(e: Mapping[str, object]) -> Json:
    """An event's detail, {} when it has none (or not an object)."""
    d = e.get("detail")
    return d if isinstance(d, dict) else {}


def is_scan_end(payload: bytes) -> bool:
    """Whether a payload is the ``experiment_end`` of a calibration scan."""
    e = decode(payload)
    if e is None or e.get("type") != Kind.EXPERIMENT_END:
        return False
    figures = detail_of(e).get("figures")
    return isinstance(figures, list) and CALIBRATION_FIGURE in figures


class Counts:
    """Messages per channel suffix (``sensors/hall``: 60000), for the accounting of a run
    (DESIGN.md section 8: a loss anywhere is visible). Safe to add to from two threads."""

    def __init__(self) -> None:
        self._n: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, suffix: str, n: int = 1) -> None:
        if n:
            with self._lock:
                self._n[suffix] = self._n.get(suffix, 0) + n

    def out(self, out: ch.Out) -> ch.Out:
        """Count a node's output, ``[(channel, payload), ...]``, and pass it on."""
        for channel, _ in out:
            self.add(channel.suffix)
        return out

    def snapshot(self, plus_event: bool = False) -> dict[str, int]:
        """The counts; ``plus_event``: with one more event, the one that carries them (the
        caller publishes it, and counts it then)."""
        with self._lock:
            n = dict(self._n)
        if plus_event:
            n[ch.EVENTS.suffix] = n.get(ch.EVENTS.suffix, 0) + 1
        return dict(sorted(n.items()))


def node_counts(stamp_ns: int, node: str, published: Counts, received: Counts,
                extra: Detail | None = None) -> bytes:
    """The ``node_counts`` event of ``node``, counting itself among the published events
    (``extra``: what else the node says of its run, e.g. what its publishing cost)."""
    return event(stamp_ns, node, Kind.NODE_COUNTS, {"node": node,
                                                    "published": published.snapshot(True),
                                                    "received": received.snapshot(),
                                                    **(extra or {})})
