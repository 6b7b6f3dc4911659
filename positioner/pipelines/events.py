"""Event payloads (DESIGN.md section 3): JSON {stamp_ns, node, type, detail}."""

from __future__ import annotations

import threading
from typing import Any

from positioner.datasets import channels as ch
from positioner.datasets.codec import encode_json

EXPERIMENT_START = "experiment_start"
EXPERIMENT_END = "experiment_end"
SAFE_STATE = "safe_state"
FAULT = "fault"
SENSOR_TIMEOUT = "sensor_timeout"
NODE_LOST = "node_lost"  # the launcher: a node died or failed, and the run stops
STOPPED = "stopped"  # the source stopped before the end of the run (its detail says why)
RUN_END = "run_end"
# a publishing node's accounting at its end (the source's is in run_end, or in this when it
# stopped early): {"node", "published": {suffix: n}, "received": {suffix: n}}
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


def event(stamp_ns: int, node: str, type_: str, detail: Any = None) -> bytes:
    return encode_json({"stamp_ns": int(stamp_ns), "node": node, "type": type_,
                        "detail": {} if detail is None else detail})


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

    def out(self, out: list[tuple[ch.Channel, bytes]]) -> list[tuple[ch.Channel, bytes]]:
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


def node_counts(stamp_ns: int, node: str, published: Counts, received: Counts) -> bytes:
    """The ``node_counts`` event of ``node``, counting itself among the published events."""
    return event(stamp_ns, node, NODE_COUNTS, {"node": node,
                                               "published": published.snapshot(True),
                                               "received": received.snapshot()})
