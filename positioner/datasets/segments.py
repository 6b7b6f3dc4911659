"""Experiments inside a recording: the segments between ``experiment_start`` and
``experiment_end`` events (DESIGN.md section 3, ``events`` channel).

A suite such as ``paper`` runs several experiments back to back on one sample clock, so one
recording holds several segments. A truncated recording (``.part`` of a killed logger) may
lack the last ``experiment_end``: that segment then runs to the last sample on disk and is
marked ``complete=False``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from positioner.datasets import channels as ch
from positioner.datasets.codec import Json
from positioner.datasets.reader import Recording

START = "experiment_start"
END = "experiment_end"
# an experiment with this figure is a calibration scan (the calibrator fits when it ends)
CALIBRATION_FIGURE = "calibration"


@dataclass(frozen=True)
class Segment:
    """One experiment of a run: samples with ``t0_ns <= stamp_ns < t1_ns`` (source clock)."""

    name: str
    index: int
    t0_ns: int
    t1_ns: int
    detail: Json = field(default_factory=dict)
    complete: bool = True  # False when the recording ends before experiment_end

    @property
    def figures(self) -> list[str]:
        return list(self.detail.get("figures", []))

    @property
    def duration_s(self) -> float:
        return (self.t1_ns - self.t0_ns) * 1e-9

    @property
    def is_calibration_scan(self) -> bool:
        return CALIBRATION_FIGURE in self.figures


def find_rig(rec: Recording) -> str:
    """The rig whose channels the recording holds (the one rig, or the one with events)."""
    rigs: dict[str, set[str]] = {}
    for topic in rec.topics():
        try:
            rig, suffix = ch.split_key(topic)
        except ValueError:
            continue
        rigs.setdefault(rig, set()).add(suffix)
    if not rigs:
        raise ValueError(f"{rec.path}: no positioner/<rig>/... topics")
    if len(rigs) == 1:
        return next(iter(rigs))
    with_events = [r for r, s in rigs.items() if ch.EVENTS.suffix in s]
    if len(with_events) == 1:
        return with_events[0]
    raise ValueError(f"{rec.path}: several rigs ({', '.join(sorted(rigs))}); pass rig=")


def stamp_span(rec: Recording, rig: str, channels: tuple[ch.Channel, ...]
               ) -> tuple[int, int] | None:
    """The first and the last ``stamp_ns`` of the given channels' messages (None: none), read
    a few chunks at a time (``Recording.batches``: a long recording is not held whole)."""
    topics = rec.topics()
    want = {k: ("stamp_ns",) for c in channels if (k := ch.key(rig, c)) in topics}
    lo: int | None = None
    hi: int | None = None
    for batch in rec.batches(want) if want else ():
        for cols in batch.values():
            s = cols["stamp_ns"]
            if s.size:
                lo = int(s.min()) if lo is None else min(lo, int(s.min()))
                hi = int(s.max()) if hi is None else max(hi, int(s.max()))
    return None if lo is None or hi is None else (lo, hi)


def _last_stamp(rec: Recording, rig: str) -> int | None:
    span = stamp_span(rec, rig, (ch.ESTIMATE, ch.SETPOINT, ch.TRUTH))
    return None if span is None else span[1]


def segments(rec: Recording, rig: str | None = None) -> list[Segment]:
    """The experiments of a recording in order of their start, from its events."""
    rig = find_rig(rec) if rig is None else rig
    topic = ch.key(rig, ch.EVENTS)
    if topic not in rec.topics():
        return []
    starts: list[Json] = []
    ends: list[Json] = []
    for ev in rec.json(topic):
        if ev.get("type") == START:
            starts.append(ev)
        elif ev.get("type") == END:
            ends.append(ev)
    out: list[Segment] = []
    last: int | None = None
    starts.sort(key=lambda e: int(e["stamp_ns"]))
    for i, ev in enumerate(starts):
        detail = dict(ev.get("detail") or {})
        t0 = int(ev["stamp_ns"])
        nxt = int(starts[i + 1]["stamp_ns"]) if i + 1 < len(starts) else None
        # its end: the first end event after t0 (and before the next start) naming it
        match = [e for e in ends if int(e["stamp_ns"]) >= t0
                 and (nxt is None or int(e["stamp_ns"]) <= nxt)
                 and (e.get("detail") or {}).get("index", detail.get("index"))
                 == detail.get("index")]
        if match:
            t1, complete = int(min(int(e["stamp_ns"]) for e in match)), True
        else:  # truncated (or the run was stopped): up to the next start or the last sample
            if nxt is not None:
                t1 = nxt
            else:
                if last is None:
                    last = _last_stamp(rec, rig)
                t1 = t0 if last is None else max(t0, last + 1)
            complete = False
        out.append(Segment(name=str(detail.get("name", f"experiment-{i}")),
                           index=int(detail.get("index", i)), t0_ns=t0, t1_ns=t1,
                           detail=detail, complete=complete))
    return out


def slice_channel(data: dict[str, np.ndarray], seg: Segment) -> dict[str, np.ndarray]:
    """The rows of a channel (``Recording.read`` columns) with ``seg.t0_ns <= stamp_ns <
    seg.t1_ns``."""
    stamp = np.asarray(data["stamp_ns"])
    if stamp.size < 2 or bool((stamp[1:] >= stamp[:-1]).all()):  # sorted: a slice, no copy
        a, b = np.searchsorted(stamp, [seg.t0_ns, seg.t1_ns], side="left")
        return {k: np.asarray(v)[a:b] for k, v in data.items()}
    sel = (stamp >= seg.t0_ns) & (stamp < seg.t1_ns)
    return {k: np.asarray(v)[sel] for k, v in data.items()}


__all__ = ["CALIBRATION_FIGURE", "Segment", "find_rig", "segments", "slice_channel",
           "stamp_span"]
