"""Event payloads (DESIGN.md section 3): JSON {stamp_ns, node, type, detail}."""

from __future__ import annotations

from typing import Any

from positioner.datasets.codec import encode_json

EXPERIMENT_START = "experiment_start"
EXPERIMENT_END = "experiment_end"
SAFE_STATE = "safe_state"
FAULT = "fault"
SENSOR_TIMEOUT = "sensor_timeout"
NODE_LOST = "node_lost"
RUN_END = "run_end"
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
