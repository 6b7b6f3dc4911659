"""Logic of the calibrator node: serve the record in use, and fit every calibration scan of
a run from the samples on the bus when the scan ends (DESIGN.md section 6).

It keeps the Hall and laser payloads it receives (those of a scan, and the last second
before one starts, since the scan's start event may cross the network after its first
samples), and when the scan's ``experiment_end`` arrives, and every sample the scan holds is in
(the end event says how many), it fits them with ``calibration.fit.calibrate``: the same
function, on the same samples, as an offline refit of the recording. The new record is
published on ``calibration`` and written to the records directory.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

from positioner.calibration.fit import calibrate
from positioner.calibration.record import CalibrationRecord
from positioner.calibration.samples import CalibrationError, scan_from_channels
from positioner.calibration.scans import is_scan, make_record
from positioner.calibration.store import record_name, write_record
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec, encode_json
from positioner.stage.params import NOMINAL, RigParams

PRE_SCAN = 2000  # payloads per channel kept while no scan runs (its start may come late)
COMPLETE_WAIT_S = 5.0  # after the scan's end: wait this long at most for its last samples


class CalibratorLogic:
    name = "calibrator"

    def __init__(self, rig: str, record: CalibrationRecord, design: RigParams = NOMINAL, *,
                 recording: str = "", stage_seed: int | None = None, out: Path | None = None,
                 records_dir: Path | None = None,
                 progress: Callable[[str], None] | None = None) -> None:
        self.rig, self.record, self.design = rig, record, design
        self.recording, self.stage_seed = recording, stage_seed
        self.out, self.records_dir, self.progress = out, records_dir, progress
        self._payloads: dict[str, deque[bytes] | list[bytes]] = {
            "hall": deque(maxlen=PRE_SCAN), "laser": deque(maxlen=PRE_SCAN)}
        self._columns_in: dict[str, list[dict[str, np.ndarray]]] = {"hall": [], "laser": []}
        self._scan: events.Json | None = None  # the running scan's start detail
        self._ended: tuple[int, events.Json, float] | None = None  # end stamp, detail, when
        self.fitted: list[tuple[CalibrationRecord, Path | None]] = []
        self._stamp = 0

    def record_payload(self) -> bytes:
        return encode_json(self.record.to_dict() | {"stamp_ns": self._stamp})

    def on_message(self, key: str, payload: bytes) -> ch.Out:
        if key.endswith("/sensors/hall"):
            self._payloads["hall"].append(payload)
        elif key.endswith("/sensors/laser"):
            self._payloads["laser"].append(payload)
        elif key.endswith("/events"):
            return self._on_event(payload)
        else:
            return []
        return self.tick() if self._ended is not None else []

    def add_columns(self, hall: dict[str, np.ndarray], laser: dict[str, np.ndarray]) -> None:
        """A running scan's samples in bulk, as the columns a recording's reader gives (the
        in-process runner hands them over as it records them)."""
        self._columns_in["hall"].append(hall)
        self._columns_in["laser"].append(laser)

    def _on_event(self, payload: bytes) -> ch.Out:
        e = events.decode(payload)
        if e is None:
            return []
        detail = events.detail_of(e)
        kind = e.get("type")
        if kind == events.Kind.EXPERIMENT_START and is_scan(detail):
            self._scan = detail
            for k, q in self._payloads.items():
                self._payloads[k] = list(q)  # keep everything from here to the end
        elif kind == events.Kind.EXPERIMENT_END and self._scan is not None \
                and detail.get("index") == self._scan.get("index"):
            self._ended = (int(e.get("stamp_ns", 0)), self._scan, time.monotonic())
            return self.tick()
        return []

    def tick(self) -> ch.Out:
        """Fit a scan that has ended once all its samples are in (or the wait ran out)."""
        if self._ended is None:
            return []
        t1, detail, since = self._ended
        t0 = int(detail.get("t0_ns", 0))
        want = int(detail.get("samples", 0))
        cols = {k: self._columns(k) for k in ("hall", "laser")}
        have = min(int(((c["stamp_ns"] >= t0) & (c["stamp_ns"] <= t1)).sum())
                   for c in cols.values())
        if have < want and time.monotonic() - since < COMPLETE_WAIT_S:
            return []
        self._ended, self._scan = None, None
        for k in self._payloads:
            self._payloads[k] = deque(maxlen=PRE_SCAN)
            self._columns_in[k] = []
        return self._fit(cols, t0, t1, detail)

    def _columns(self, kind: str) -> dict[str, np.ndarray]:
        """The kept samples of one channel: payloads decoded, and columns handed over."""
        c = codec("HallSample" if kind == "hall" else "LaserSample")
        parts = [c.decode_many(list(self._payloads[kind])), *self._columns_in[kind]]
        return {f: np.concatenate([np.asarray(p[f]) for p in parts]) for f in parts[0]}

    def _fit(self, cols: dict[str, dict[str, np.ndarray]], t0: int, t1: int,
             detail: events.Json) -> ch.Out:
        self._stamp = t1
        name = record_name(self.rig)
        if name == self.record.name:
            name += "-2"
        try:
            scan = scan_from_channels(cols["hall"], cols["laser"], t0, t1,
                                      np.asarray(detail.get("start", [0.0] * 6), dtype=float),
                                      source=self.recording or "bus")
            cal = calibrate(scan, self.design, name, self.progress)
        except CalibrationError as e:
            return [(ch.EVENTS, events.event(t1, self.name, events.Kind.CALIBRATION_FAILED,
                                             {"reason": str(e), "scan": detail.get("name")}))]
        rec = make_record(cal, self.rig, name, recording=self.recording,
                          stage_seed=self.stage_seed, fitted="live")
        path = self.out or (self.records_dir / f"{name}.toml" if self.records_dir else None)
        if path is not None:
            write_record(rec, path)
        self.record = rec
        self.fitted.append((rec, path))
        info = {"name": name, "file": str(path) if path else "", "samples": cal.rich.samples,
                "noise_uv": cal.rich.noise_v * 1e6, "scan": detail.get("name")}
        return [(ch.CALIBRATION, self.record_payload()),
                (ch.EVENTS, events.event(t1, self.name, events.Kind.CALIBRATION_FITTED, info))]
