"""Calibration scans in recordings, and records made from their fits.

A calibration scan is an experiment whose figures include ``calibration`` (the shipped
``calibration-scan``); a recording of one, or of a suite that begins with one, is enough to
refit the calibration offline (``positioner calibrate --from``). The live calibrator node and
the offline refit build the same ``Scan`` from the same samples and so give the same record.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Callable, Container, Mapping
from pathlib import Path

import numpy as np

from positioner import __version__
from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import CALIBRATION_FIGURE, Segment, find_rig, segments
from positioner.stage.params import RigParams

from .fit import FIT_MODEL, Calibration, calibrate
from .record import CalibrationRecord
from .samples import CalibrationError, Scan, scan_from_channels


def is_scan(detail: Mapping[str, object]) -> bool:
    """Whether an experiment (its ``experiment_start`` detail) is a calibration scan."""
    figures = detail.get("figures") or []
    return isinstance(figures, Container) and CALIBRATION_FIGURE in figures


def scan_segments(rec: Recording, rig: str | None = None) -> list[Segment]:
    return [s for s in segments(rec, rig) if s.is_calibration_scan]


def scan_from_recording(path: str | os.PathLike[str], rig: str | None = None,
                        which: int = -1) -> tuple[Scan, Segment, dict[str, dict[str, str]]]:
    """The samples of a recording's calibration scan (the last one, by default), its segment
    and the recording's metadata. A recording without one is refused with one line."""
    with Recording(path) as rec:
        rig = find_rig(rec) if rig is None else rig
        scans = scan_segments(rec, rig)
        if not scans:
            raise CalibrationError(f"{path}: no calibration scan in this recording (an "
                                   "experiment with figures = [\"calibration\"], e.g. "
                                   "calibration-scan)")
        seg = scans[which]
        if not seg.complete:
            raise CalibrationError(f"{path}: the calibration scan {seg.name} is incomplete "
                                   "(the recording ends inside it)")
        topics = rec.topics()
        need = [ch.key(rig, ch.HALL), ch.key(rig, ch.LASER)]
        missing = [t for t in need if t not in topics]
        if missing:
            raise CalibrationError(f"{path}: no {missing[0]} channel to calibrate from")
        hall, laser = (rec.read(t) for t in need)
        scan = scan_from_channels(hall, laser, seg.t0_ns, seg.t1_ns,
                                  np.asarray(seg.detail.get("start", [0.0] * 6), dtype=float),
                                  source=str(path))
        return scan, seg, rec.metadata()


def make_record(cal: Calibration, rig: str, name: str, *, recording: str = "",
                stage_seed: int | None = None, fitted: str = "offline") -> CalibrationRecord:
    """The version-2 record of a calibration, with its provenance."""
    s = cal.scan
    prov: dict[str, str | int] = {
        "file": recording or s.source, "t0_ns": s.t0_ns, "t1_ns": s.t1_ns,
        "samples": int(s.seq.size), "sha256": s.digest(), "package_version": __version__,
        "fitted": fitted}
    if stage_seed is not None:
        prov["stage_seed"] = int(stage_seed)
    created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    models = {k: p.with_(source=name) for k, p in cal.models.items()}
    return CalibrationRecord(rig=rig, name=name, models=models, fit=cal.report(),
                             provenance=prov, fit_model=FIT_MODEL, created=created)


def stage_seed_from(metadata: dict[str, dict[str, str]]) -> int | None:
    v = metadata.get("config", {}).get("stage_seed", "")
    try:
        return int(v) if v != "" else None
    except ValueError:
        return None


def refit(path: str | os.PathLike[str], design: RigParams, name: str, rig: str | None = None,
          progress: Callable[[str], None] | None = None) -> tuple[CalibrationRecord,
                                                                    Calibration]:
    """Refit the calibration from a recording's scan, offline."""
    scan, _, meta = scan_from_recording(path, rig)
    with Recording(path) as rec:
        rig = find_rig(rec) if rig is None else rig
    cal = calibrate(scan, design, name, progress)
    return make_record(cal, rig, name, recording=str(Path(path)),
                       stage_seed=stage_seed_from(meta), fitted="offline"), cal
