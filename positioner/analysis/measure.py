"""What one experiment of a recording shows, whatever it is (DESIGN.md sections 3 and 7).

The experiments are found from the ``experiment_start`` / ``experiment_end`` events; a
recording without them is one experiment from its first sample to its last. Each experiment
is then measured from what its setpoint shows, per axis, with no knowledge of the paper:

- steps (isolated changes of the setpoint): the ensemble of the steps of one size, its rise
  time, overshoot, settling time and steady-state error (``steps``), and the spread of the
  same figures over the steps one at a time;
- staircases (an axis whose steps repeat in one direction): the plateaus' levels, noise and
  the steps between them, plateau by plateau;
- holds (a setpoint constant over the whole experiment): the noise of every axis, of the
  estimate, and with truth of the platen's own motion and of the decoder's error
  (``noise``);
- moves (setpoint ramps): the range travelled against the range commanded; peak velocity and
  acceleration, the overshoot at each move's end, the speed over the longest constant-speed
  part, the acceleration on the ramps, and with truth the cyclic decoding error;
- per channel: the messages and the ``seq`` gaps; the loop's latency and deadline misses from
  ``status/loop``; the calibration record in use and its fit residuals; faults and safe
  states from ``events``.

Everything is in SI units here (m, rad, s); the report (``analysis.report``) chooses the units
it shows. Nothing here reads anything but the recording.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, find_rig, segments, slice_channel

from . import noise as nz
from .metrics import (
    TravelMetrics,
    VelocityMetrics,
    cyclic_error_rms,
    staircase_metrics,
    travel_metrics,
    velocity_metrics,
)
from .steps import (
    Ensemble,
    StepFigures,
    changes,
    each_figures,
    ensemble,
    size_groups,
    spread,
    step_figures,
    step_windows,
)

AXES = nz.AXES
LINEAR = nz.LINEAR
HOLD_SKIP_S = nz.HOLD_SKIP_S  # the first 200 ms of a hold may still carry a transient
STAIR_SETTLE_FRACTION = 0.5  # a plateau is read from half its dwell on (past the settling)
ACCEL_WINDOW_S = 0.021  # Savitzky-Golay window of the acceleration, as velocity_metrics
FAULT_EVENTS = ("fault", "safe_state", "sensor_timeout", "node_lost", "calibration_failed",
                "stopped", "router_outage")


@dataclass(frozen=True)
class StepSet:
    """The steps of one axis and one size in one signal (``estimate`` or ``truth``)."""

    axis: str
    source: str
    ensemble: Ensemble
    figures: StepFigures  # of the ensemble's mean response
    each: tuple[StepFigures, ...]  # of each step alone
    scale: float = math.nan  # truth: the platen's step over the commanded one

    def spreads(self) -> dict[str, Any]:
        return {name: spread(np.array([getattr(f, name) for f in self.each]))
                for name in ("rise_time_s", "overshoot_pct", "settling_time_s",
                             "steady_state_error")}


@dataclass(frozen=True)
class Staircase:
    """The plateaus of an axis whose steps repeat in one direction."""

    axis: str
    commanded: np.ndarray  # signed commanded steps
    step_times_s: np.ndarray  # from the experiment's first estimate sample
    dwell_s: float
    settle_s: float
    metrics: dict[str, Any]  # staircase_metrics: levels, sigmas, counts, step_sizes, ...
    stderr: np.ndarray  # of each measured step (difference of two plateau means)


@dataclass(frozen=True)
class Motion:
    """The moves (setpoint ramps) of one axis."""

    axis: str
    travel: TravelMetrics  # of the estimate
    commanded_range: float
    velocity: VelocityMetrics | None
    scan_speed: float = math.nan  # |slope| of the estimate over the longest constant-speed part
    scan_window_s: float = math.nan
    scan_commanded: float = math.nan
    ramp_accel: float = math.nan  # median |a| where the reference accelerates > half its peak
    ramp_accel_commanded: float = math.nan
    first_fast_s: tuple[float, float] = (math.nan, math.nan)
    cyclic_error_rms: float = math.nan  # estimate - truth, low-passed, mean removed
    cyclic_samples: int = 0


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


@dataclass(frozen=True)
class ChannelCount:
    messages: int
    seq_gaps: int  # sequence numbers missing between the first and the last
    first_ns: int | None = None
    last_ns: int | None = None


@dataclass
class Experiment:
    """Everything one experiment of a recording shows."""

    segment: Segment
    samples: int
    steps: list[StepSet] = field(default_factory=list)
    staircases: list[Staircase] = field(default_factory=list)
    noise: dict[str, dict[str, nz.AxisNoise]] = field(default_factory=dict)
    noise_skip_s: float = HOLD_SKIP_S
    motions: list[Motion] = field(default_factory=list)
    latency: Latency | None = None
    channels: dict[str, ChannelCount] = field(default_factory=dict)
    calibration: dict[str, Any] | None = None
    faults: list[dict[str, Any]] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.segment.name

    @property
    def is_hold(self) -> bool:
        return bool(self.noise)


class Channels:
    """The channels of one recording, each read once (sorted by stamp), sliced per
    experiment."""

    def __init__(self, rec: Recording, rig: str) -> None:
        self.rec, self.rig = rec, rig
        self.topics = rec.topics()
        self._cache: dict[str, dict[str, np.ndarray] | None] = {}
        self._stamps: dict[str, dict[str, np.ndarray] | None] = {}

    def read(self, c: ch.Channel) -> dict[str, np.ndarray] | None:
        k = ch.key(self.rig, c)
        if k not in self._cache:
            data = self.rec.read(k) if k in self.topics else None
            if data is not None and data["stamp_ns"].size:
                order = np.argsort(data["stamp_ns"], kind="stable")
                if (np.diff(order) != 1).any():
                    data = {f: np.asarray(v)[order] for f, v in data.items()}
            self._cache[k] = data if data is not None and data["stamp_ns"].size else None
        return self._cache[k]

    def seg(self, c: ch.Channel, s: Segment) -> dict[str, np.ndarray] | None:
        data = self.read(c)
        if data is None:
            return None
        out = slice_channel(data, s)
        return out if out["stamp_ns"].size else None

    def stamps(self, c: ch.Channel, s: Segment) -> dict[str, np.ndarray] | None:
        """``stamp_ns`` and ``seq`` of a channel's messages in an experiment: from the columns
        already read, else from ``Recording.stamps`` (the other fields left undecoded)."""
        k = ch.key(self.rig, c)
        if k not in self._cache:
            if k not in self._stamps:
                got = self.rec.stamps(k) if k in self.topics else None
                if got is not None and got["stamp_ns"].size:
                    order = np.argsort(got["stamp_ns"], kind="stable")
                    if (np.diff(order) != 1).any():
                        got = {f: np.asarray(v)[order] for f, v in got.items()}
                self._stamps[k] = got if got is not None and got["stamp_ns"].size else None
            data = self._stamps[k]
        else:
            data = self._cache[k]
        if data is None:
            return None
        out = slice_channel({f: data[f] for f in ("stamp_ns", "seq")}, s)
        return out if out["stamp_ns"].size else None

    def events(self) -> list[dict[str, Any]]:
        k = ch.key(self.rig, ch.EVENTS)
        return self.rec.json(k) if k in self.topics else []

    def calibrations(self) -> list[dict[str, Any]]:
        k = ch.key(self.rig, ch.CALIBRATION)
        return self.rec.json(k) if k in self.topics else []


def experiments_of(rec: Recording, rig: str, chans: Channels) -> list[Segment]:
    """The experiments from the events, else the whole recording as one."""
    segs = segments(rec, rig)
    if segs:
        return segs
    stamps = [d["stamp_ns"] for c in (ch.SETPOINT, ch.ESTIMATE)
              if (d := chans.read(c)) is not None]
    if not stamps:
        return []
    t0 = min(int(s[0]) for s in stamps)
    t1 = max(int(s[-1]) for s in stamps) + 1
    name = rec.metadata().get("run", {}).get("experiment") or rec.path.name
    return [Segment(name=str(name), index=0, t0_ns=t0, t1_ns=t1,
                    detail={"found_from": "setpoints (no experiment events)"}, complete=True)]


# -- steps and staircases -------------------------------------------------------------
def _dt(est: dict[str, np.ndarray]) -> float:
    s = est["stamp_ns"]
    return float(np.median(np.diff(s))) * 1e-9 if s.size > 1 else 1e-3


def measure_steps(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
                  truth: dict[str, np.ndarray] | None) -> list[StepSet]:
    """The step ensembles of every axis, per size group, for the estimate and the truth."""
    out: list[StepSet] = []
    dt = _dt(est)
    for axis in AXES:
        w = step_windows(sp, axis, AXES, seg.t0_ns, seg.t1_ns)
        if w.step_ns.size == 0:
            continue
        for group in size_groups(w.sizes):
            for source, data in (("estimate", est), ("truth", truth)):
                if data is None:
                    continue
                e = ensemble(data["stamp_ns"], data[axis], w.step_ns[group], w.sizes[group],
                             w.ends_ns[group], w.step_ns[group] - w.starts_ns[group], dt,
                             w.targets[group] if source == "estimate" else None)
                if e is None:
                    continue
                scale = math.nan
                if source == "truth":
                    # the platen's own step: a decoder with cyclic error makes a commanded
                    # (decoded) step of the platen a different size, so the truth's shape is
                    # judged against its own final level and the ratio is reported
                    n_tail = max(1, int(round(0.3 * int((e.t >= 0).sum()))))
                    scale = float(np.mean(e.r[-n_tail:]))
                    if scale > 0.2:
                        e = e.scaled(scale)
                out.append(StepSet(axis, source, e, step_figures(e), tuple(each_figures(e)),
                                   scale))
    return out


def _is_staircase(sizes: np.ndarray) -> bool:
    """Steps that repeat in one direction (two in a row of one sign) make a staircase."""
    s = np.sign(sizes)
    return sizes.size >= 2 and bool(np.any(s[1:] == s[:-1]))


def measure_staircase(est: dict[str, np.ndarray], sp: dict[str, np.ndarray], axis: str,
                      seg: Segment) -> Staircase | None:
    w = step_windows(sp, axis, AXES, seg.t0_ns, seg.t1_ns)
    if not _is_staircase(w.sizes):
        return None
    t0 = int(est["stamp_ns"][0])
    t = (est["stamp_ns"] - t0) * 1e-9
    steps = (w.step_ns - t0) * 1e-9
    commanded = w.sizes
    dwell = float(np.median(np.diff(steps))) if steps.size > 1 else float(steps[0])
    dwell = min(dwell, float(steps[0]))  # plateau 0 must fit before the first step
    keep = steps + 0.6 * dwell <= float(t[-1])  # plateaus cut by a truncated recording
    steps, commanded = steps[keep], commanded[keep]
    if steps.size == 0 or dwell <= 0:
        return None
    settle = STAIR_SETTLE_FRACTION * dwell
    try:
        m = staircase_metrics(t, est[axis], steps, dwell_s=dwell, settle_s=settle)
    except ValueError:  # a plateau too short to read
        return None
    sg, n = m["sigmas"], m["counts"]
    stderr = np.sqrt(sg[:-1] ** 2 / n[:-1] + sg[1:] ** 2 / n[1:])
    return Staircase(axis, commanded, steps, dwell, settle, m, stderr)


# -- holds ------------------------------------------------------------------------------
def measure_hold(seg: Segment, est: dict[str, np.ndarray], truth: dict[str, np.ndarray] | None
                 ) -> dict[str, dict[str, nz.AxisNoise]]:
    """Noise of every axis of the estimate, and with truth of the platen and the decoder's
    error, after the first ``HOLD_SKIP_S``."""
    part = nz.Part(seg.name, "hold", seg.name, seg.t0_ns + int(HOLD_SKIP_S * 1e9), seg.t1_ns)
    sig = nz.part_signals(est, truth, part)
    if not sig or sig["estimate"]["stamp_ns"].size < 10:
        return {}
    return nz.signals_noise(sig, AXES)


# -- moves ------------------------------------------------------------------------------
def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def _ramps(ref: np.ndarray) -> bool:
    """Whether a reference moves on consecutive samples (a ramp, not only steps)."""
    c = changes(ref)
    return bool(c.size >= 2 and np.any(np.diff(c) == 1))


def measure_motion(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
                   truth: dict[str, np.ndarray] | None, axis: str) -> Motion:
    t0 = seg.t0_ns
    te = (est["stamp_ns"] - t0) * 1e-9
    tm = travel_metrics(est[axis])
    cmd = float(np.ptp(sp[axis]))
    ref = np.interp(est["stamp_ns"], sp["stamp_ns"], sp[axis])
    vm = velocity_metrics(te, est[axis], ref) if te.size > 8 else None
    got: dict[str, Any] = {}
    # speed over the constant-velocity part of the longest move of the reference
    ts = (sp["stamp_ns"] - sp["stamp_ns"][0]) * 1e-9
    if ts.size > 3:
        v = np.gradient(sp[axis], ts)
        runs = _runs(np.abs(v) > 1e-9)
        if runs:
            a, b = max(runs, key=lambda r: r[1] - r[0])
            vm_ref = float(np.median(v[a:b]))
            flat = np.zeros(v.size, dtype=bool)
            flat[a:b] = np.abs(v[a:b] - vm_ref) <= 0.01 * abs(vm_ref)
            if flat.any():
                c, d = max(_runs(flat), key=lambda r: r[1] - r[0])
                sel = (est["stamp_ns"] >= sp["stamp_ns"][c]) & \
                    (est["stamp_ns"] < sp["stamp_ns"][d - 1])
                if sel.sum() > 10:
                    tt = (est["stamp_ns"][sel] - est["stamp_ns"][sel][0]) * 1e-9
                    got["scan_speed"] = abs(float(np.polyfit(tt, est[axis][sel], 1)[0]))
                    got["scan_window_s"] = float(tt[-1])
                    got["scan_commanded"] = abs(vm_ref)
    # the profile's acceleration as the paper quotes it: the median |a| of the platen where
    # the reference accelerates at more than half its peak (velocity_metrics' max_accel
    # includes the transients at the corners of the profile)
    if te.size > 8:
        dt = float(np.median(np.diff(te)))
        n = max(int(round(ACCEL_WINDOW_S / dt)) | 1, 5)
        if n < te.size:
            from scipy import signal  # here: importing scipy.signal costs ~1 s

            acc = signal.savgol_filter(est[axis], n, 3, deriv=2, delta=dt)
            acc_ref = signal.savgol_filter(ref, n, 3, deriv=2, delta=dt)
            peak = float(np.abs(acc_ref).max())
            ramp = np.abs(acc_ref) > 0.5 * peak if peak > 0 else np.zeros(te.size, bool)
            if ramp.any():
                got["ramp_accel"] = float(np.median(np.abs(acc[ramp])))
                got["ramp_accel_commanded"] = float(np.median(np.abs(acc_ref[ramp])))
    if vm is not None and vm.fast_windows_s:
        got["first_fast_s"] = vm.fast_windows_s[0]
    if truth is not None:
        ie, it = nz.align(est, truth)
        if ie.size >= 16:
            got["cyclic_error_rms"] = cyclic_error_rms(est["stamp_ns"][ie] * 1e-9,
                                                       est[axis][ie] - truth[axis][it])
            got["cyclic_samples"] = int(ie.size)
    return Motion(axis, tm, cmd, vm, **got)


# -- loop, channels, calibration, faults --------------------------------------------------
def measure_latency(loop: dict[str, np.ndarray] | None, before: tuple[int, int] = (0, 0)
                    ) -> Latency | None:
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


def _loop_before(chans: Channels, seg: Segment) -> tuple[int, int]:
    """(samples, misses) of the last ``status/loop`` window before the experiment began."""
    loop = chans.read(ch.LOOP)
    if loop is None:
        return 0, 0
    k = int(np.searchsorted(loop["stamp_ns"], seg.t0_ns, side="left"))
    return (int(loop["samples"][k - 1]), int(loop["misses"][k - 1])) if k else (0, 0)


def count_channel(data: dict[str, np.ndarray] | None) -> ChannelCount:
    if data is None or data["stamp_ns"].size == 0:
        return ChannelCount(0, 0)
    gaps = 0
    if "seq" in data and data["seq"].size:
        seq = np.asarray(data["seq"], dtype=np.int64)
        d = np.diff(seq)
        if not (d > 0).all():  # out of order or repeated: count the distinct ones
            seq = np.unique(seq)
            d = np.diff(seq)
        gaps = int(np.sum(d - 1))
    return ChannelCount(int(data["stamp_ns"].size), gaps, int(data["stamp_ns"][0]),
                        int(data["stamp_ns"][-1]))


def calibration_in_use(seg: Segment, events: list[dict[str, Any]],
                       records: list[dict[str, Any]], initial: dict[str, Any] | None,
                       decoder: str) -> dict[str, Any] | None:
    """The record the controller decoded this experiment with: the last ``calibration_loaded``
    event at or before its start names it; the record itself is the last one of that name on
    the ``calibration`` channel, else the one the run started with (metadata)."""
    loaded = [e for e in events if e.get("type") == "calibration_loaded"
              and int(e.get("stamp_ns", 0)) <= seg.t0_ns]
    name = (loaded[-1].get("detail") or {}).get("name") if loaded else None
    record = None
    for r in records:  # published before the experiment began (a scan's fit comes after it)
        if int(r.get("stamp_ns", 0)) <= seg.t0_ns and (name is None or r.get("name") == name):
            record = r
    if record is None and initial is not None and (name is None or initial.get("name") == name):
        record = initial
    if record is None and name is None:
        return None
    out: dict[str, Any] = {"name": name or (record or {}).get("name"),
                           "from": (loaded[-1].get("detail") or {}).get("from") if loaded
                           else "run metadata"}
    if record is not None:
        out["created"] = record.get("created", "")
        out["fit_model"] = record.get("fit_model", "")
        prov = record.get("provenance") or {}
        if prov:
            out["provenance"] = prov
        fit = record.get("fit") or {}
        model = "paper" if decoder == "paper" else "rich"
        resid = (fit.get(model) or {}).get("residual_rms_v")
        if resid is not None:
            out["residual_rms_v"] = [float(v) for v in resid]
            out["residual_model"] = model
    return out


def faults_in(seg: Segment, events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [e for e in events if e.get("type") in FAULT_EVENTS
            and seg.t0_ns <= int(e.get("stamp_ns", 0)) <= seg.t1_ns]


# -- one experiment ---------------------------------------------------------------------
def measure_experiment(seg: Segment, chans: Channels, events: list[dict[str, Any]],
                       records: list[dict[str, Any]], initial: dict[str, Any] | None,
                       decoder: str) -> Experiment | None:
    est = chans.seg(ch.ESTIMATE, seg)
    if est is None or est["stamp_ns"].size < 10:
        return None
    sp = chans.seg(ch.SETPOINT, seg)
    truth = chans.seg(ch.TRUTH, seg)
    exp = Experiment(seg, int(est["stamp_ns"].size))
    if sp is not None and sp["stamp_ns"].size >= 2:
        moved = [a for a in AXES if changes(sp[a]).size]
        if not moved:
            exp.noise = measure_hold(seg, est, truth)
        exp.steps = measure_steps(seg, est, sp, truth)
        for axis in moved:
            st = measure_staircase(est, sp, axis, seg)
            if st is not None:
                exp.staircases.append(st)
            if _ramps(sp[axis]):
                exp.motions.append(measure_motion(seg, est, sp, truth, axis))
    elif sp is None:
        exp.noise = measure_hold(seg, est, truth)
    exp.latency = measure_latency(chans.seg(ch.LOOP, seg), _loop_before(chans, seg))
    for c in ch.CHANNELS:
        if c.message.startswith("json:") or ch.key(chans.rig, c) not in chans.topics:
            continue
        exp.channels[c.suffix] = count_channel(chans.stamps(c, seg))
    exp.calibration = calibration_in_use(seg, events, records, initial, decoder)
    exp.faults = faults_in(seg, events)
    return exp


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


def accounting(rig: str, counts: dict[str, int], stats: dict[str, dict[str, Any]],
               events: list[dict[str, Any]]) -> dict[str, Account]:
    """Per channel suffix: what the nodes said they published (the source's ``run_end`` and
    the others' ``node_counts`` events), what the logger received (``logger_stats``), and what
    the file holds."""
    published: dict[str, int] = {}
    for e in events:
        if e.get("type") in ("run_end", "node_counts"):
            got = (e.get("detail") or {}).get("published") or {}
            if isinstance(got, dict):
                for k, n in got.items():
                    if isinstance(n, int) and not isinstance(n, bool):
                        published[str(k)] = published.get(str(k), 0) + n
    out: dict[str, Account] = {}
    for topic in sorted(set(counts) | {ch.key(rig, k) for k in published}):
        try:
            r, suffix = ch.split_key(topic)
        except ValueError:
            continue
        if r != rig:
            continue
        received = stats.get(topic, {}).get("count")
        out[suffix] = Account(published.get(suffix),
                              int(received) if isinstance(received, int) else None,
                              counts.get(topic, 0))
    return out


@dataclass
class Measured:
    """The experiments of a recording and what the whole file holds."""

    rig: str
    decoder: str
    experiments: list[Experiment]
    segments: list[Segment]
    counts: dict[str, int]
    logger_stats: dict[str, dict[str, Any]]
    run_end: dict[str, Any] | None
    events: list[dict[str, Any]]
    accounts: dict[str, Account] = field(default_factory=dict)
    # realtime: what the source was granted and its CPU's wake-up latency before sample 0
    # (its ``realtime`` event), the floor under the run's loop latency
    realtime: dict[str, Any] | None = None


def measure(rec: Recording, rig: str | None = None) -> Measured:
    """Measure every experiment of an open recording."""
    rig = find_rig(rec) if rig is None else rig
    meta = rec.metadata()
    decoder = meta.get("config", {}).get("decoder", "unknown")
    chans = Channels(rec, rig)
    events = chans.events()
    records = chans.calibrations()
    initial = None
    raw = meta.get("calibration", {}).get("record")
    if raw:
        try:
            initial = json.loads(raw)
        except ValueError:
            initial = None
    segs = experiments_of(rec, rig, chans)
    exps = [e for s in segs
            if (e := measure_experiment(s, chans, events, records, initial, decoder))
            is not None]
    stats: dict[str, dict[str, Any]] = {}
    for topic, text in meta.get("logger_stats", {}).items():
        try:
            stats[topic] = json.loads(text)
        except ValueError:
            continue
    ends = [e for e in events if e.get("type") == "run_end"]
    counts = rec.counts()
    rt = [e.get("detail") for e in events if e.get("type") == "realtime"
          and e.get("node") == "source" and isinstance(e.get("detail"), dict)]
    return Measured(rig, decoder, exps, segs, counts, stats, ends[-1] if ends else None,
                    events, accounting(rig, counts, stats, events), rt[0] if rt else None)


def _quantile(a: np.ndarray, q: float) -> float:
    """np.quantile(a, q) (linear), without its first call's cost (numpy 2.4 imports numpy.ma
    there, ~20 ms)."""
    s = np.sort(np.ravel(a).astype(float))
    h = (s.size - 1) * q
    lo = int(math.floor(h))
    hi = min(lo + 1, s.size - 1)
    return float(s[lo] + (h - lo) * (s[hi] - s[lo]))


__all__ = [
    "Account",
    "ChannelCount",
    "Channels",
    "Experiment",
    "Latency",
    "Measured",
    "Motion",
    "Staircase",
    "StepSet",
    "accounting",
    "calibration_in_use",
    "count_channel",
    "experiments_of",
    "measure",
    "measure_experiment",
    "measure_hold",
    "measure_latency",
    "measure_motion",
    "measure_staircase",
    "measure_steps",
]

