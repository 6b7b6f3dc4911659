"""What a run's own records say about it, per experiment and for the whole file (DESIGN.md
sections 3 and 8): the loop's latency and deadline misses from ``status/loop``; each
channel's messages and ``seq`` gaps; the calibration record the controller decoded with and
its fit residuals; the faults and safe states from ``events``; and per channel what its node
published, what the logger received and what the file holds, so a loss anywhere is visible.

Events and calibration records are parsed JSON (``reading.Doc``): each value is checked
where it is read, and a value of the wrong kind counts as absent.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TypedDict

import numpy as np

from positioner.datasets import channels as ch
from positioner.datasets.events import FAULTS, Kind, detail_of
from positioner.datasets.segments import Segment

from .reading import ChannelCount, Channels, Columns, Doc, count_channel, stamp_of


@dataclass(frozen=True)
class Latency:
    """The loop's timing over an experiment from ``status/loop`` (windows of ~100 samples):
    p50 is the median of the windows' p50, p99 the largest window p99, max the largest
    sample. p99.9 is estimated from the windows' maxima: with n samples per window,
    P(window max <= x) = F(x)**n, so the 0.999**n quantile of the maxima is F's 99.9 %.
    Windows with no answered sample are left out of the percentiles (NaN if every one)."""

    windows: int
    samples: int
    misses: int
    p50_s: float
    p99_s: float
    p999_s: float
    max_s: float


# The calibration an experiment was decoded with (the report's ``calibration``, in this key
# order). The values the event or the record gave pass through as they are (``object``):
# the report shows them, nothing computes with them.
CalibrationInUse = TypedDict("CalibrationInUse", {
    "name": object,  # the record's name
    "from": object,  # where the controller took it ("bus", a file), or "run metadata"
    "created": object,
    "fit_model": object,
    "provenance": object,  # only when the record has one
    "residual_rms_v": list[float],  # the fit's residual per Hall voltage (of residual_model)
    "residual_model": str,  # "paper" for the paper's decoder, else "rich"
}, total=False)


# -- the loop -----------------------------------------------------------------------------
def measure_latency(loop: Columns | None, before: tuple[int, int] = (0, 0)) -> Latency | None:
    """From the ``status/loop`` windows of an experiment; their samples and misses count
    from the run's start, ``before`` is (samples, misses) as the last window before the
    experiment left them (0, 0 at the start of a run)."""
    if loop is None or loop["stamp_ns"].size == 0:
        return None
    samples = np.asarray(loop["samples"], dtype=np.int64)
    misses = np.asarray(loop["misses"], dtype=np.int64)
    per = np.diff(np.concatenate([[before[0]], samples]))
    n = float(np.median(per)) if per.size and np.median(per) > 0 else 100.0
    # a window in which no sample was answered (a controller that stopped) has no latency:
    # its zeros are not figures
    answered = per - np.diff(np.concatenate([[before[1]], misses])) > 0
    mx = np.asarray(loop["latency_max_ns"], dtype=float)[answered]
    q = 0.999 ** n
    p999 = _quantile(mx, q) if mx.size >= 10 else math.nan
    got = answered.any()
    return Latency(
        windows=int(samples.size),
        samples=int(samples[-1] - before[0]),
        misses=int(misses[-1] - before[1]),
        p50_s=float(np.median(loop["latency_p50_ns"][answered])) * 1e-9 if got else math.nan,
        p99_s=float(np.max(loop["latency_p99_ns"][answered])) * 1e-9 if got else math.nan,
        p999_s=p999 * 1e-9,
        max_s=float(mx.max()) * 1e-9 if got else math.nan)


def loop_before(chans: Channels, seg: Segment) -> tuple[int, int]:
    """(samples, misses) of the last ``status/loop`` window before the experiment began."""
    loop = chans.read(ch.LOOP)
    if loop is None:
        return 0, 0
    k = int(np.searchsorted(loop["stamp_ns"], seg.t0_ns, side="left"))
    return (int(loop["samples"][k - 1]), int(loop["misses"][k - 1])) if k else (0, 0)


def _quantile(a: np.ndarray, q: float) -> float:
    """np.quantile(a, q) (linear), without its first call's cost (numpy 2.4 imports numpy.ma
    there, ~20 ms)."""
    s = np.sort(np.ravel(a).astype(float))
    h = (s.size - 1) * q
    lo = int(math.floor(h))
    hi = min(lo + 1, s.size - 1)
    return float(s[lo] + (h - lo) * (s[hi] - s[lo]))


# -- channels -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Account:
    """One channel's messages along the way (DESIGN.md section 8: a loss anywhere is
    visible): put by its node, received by the logger, in the file. None: not reported."""

    published: int | None
    received: int | None
    recorded: int

    @property
    def lost(self) -> int | None:
        """Published but not in the file (None when the publisher did not count)."""
        return None if self.published is None else self.published - self.recorded


def _count(v: object) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def accounting(rig: str, counts: Mapping[str, int], stats: Mapping[str, Doc],
               events: list[Doc]) -> dict[str, Account]:
    """Per channel suffix: what the nodes said they published (the source's ``run_end`` and
    the others' ``node_counts`` events), what the logger received (``logger_stats``), and what
    the file holds."""
    published: dict[str, int] = {}
    for e in events:
        if e.get("type") in (Kind.RUN_END, Kind.NODE_COUNTS):
            got = detail_of(e).get("published")
            if isinstance(got, dict):
                for k, v in got.items():
                    if (n := _count(v)) is not None:
                        published[str(k)] = published.get(str(k), 0) + n
    out: dict[str, Account] = {}
    for topic in sorted(set(counts) | {ch.key(rig, k) for k in published}):
        try:
            r, suffix = ch.split_key(topic)
        except ValueError:
            continue
        if r != rig:
            continue
        out[suffix] = Account(published.get(suffix), _count(stats.get(topic, {}).get("count")),
                              counts.get(topic, 0))
    return out


# -- calibration and faults -----------------------------------------------------------------
def _obj(v: object) -> Doc:
    return v if isinstance(v, dict) else {}


def _floats(v: object) -> list[float] | None:
    if not isinstance(v, list) or not all(isinstance(x, int | float) for x in v):
        return None
    return [float(x) for x in v]


def calibration_in_use(seg: Segment, events: list[Doc], records: list[Doc],
                       initial: Doc | None, decoder: str) -> CalibrationInUse | None:
    """The record the controller decoded this experiment with: the last ``calibration_loaded``
    event at or before its start names it; the record itself is the last one of that name on
    the ``calibration`` channel, else the one the run started with (metadata)."""
    loaded = [e for e in events if e.get("type") == Kind.CALIBRATION_LOADED
              and stamp_of(e) <= seg.t0_ns]
    said = detail_of(loaded[-1]) if loaded else None
    name = said.get("name") if said is not None else None
    record = None
    for r in records:  # published before the experiment began (a scan's fit comes after it)
        if stamp_of(r) <= seg.t0_ns and (name is None or r.get("name") == name):
            record = r
    if record is None and initial is not None and (name is None or initial.get("name") == name):
        record = initial
    if record is None and name is None:
        return None
    out: CalibrationInUse = {"name": name or (record or {}).get("name"),
                             "from": said.get("from") if said is not None else "run metadata"}
    if record is not None:
        out["created"] = record.get("created", "")
        out["fit_model"] = record.get("fit_model", "")
        prov = record.get("provenance") or {}
        if prov:
            out["provenance"] = prov
        model = "paper" if decoder == "paper" else "rich"
        resid = _floats(_obj(_obj(record.get("fit")).get(model)).get("residual_rms_v"))
        if resid is not None:
            out["residual_rms_v"] = resid
            out["residual_model"] = model
    return out


def faults_in(seg: Segment, events: list[Doc]) -> list[Doc]:
    """The events of ``events.FAULTS`` within the experiment."""
    return [e for e in events if e.get("type") in FAULTS
            and seg.t0_ns <= stamp_of(e) <= seg.t1_ns]


def realtime_of(events: list[Doc]) -> Doc | None:
    """What the source was granted and its CPU's wake-up latency before sample 0 (the detail
    of its ``realtime`` event), the floor under the run's loop latency; None: not realtime."""
    rt = [detail_of(e) for e in events if e.get("type") == Kind.REALTIME
          and e.get("node") == "source" and isinstance(e.get("detail"), dict)]
    return rt[0] if rt else None


__all__ = ["Account", "CalibrationInUse", "ChannelCount", "Latency", "accounting",
           "calibration_in_use", "count_channel", "faults_in", "loop_before",
           "measure_latency", "realtime_of"]
