"""What each experiment of a recording shows, whatever it is (DESIGN.md sections 3 and 7).

The experiments are found from the ``experiment_start`` / ``experiment_end`` events; a
recording without them is one experiment from its first sample to its last. Each experiment
is then measured from what its setpoint shows, per axis, with no knowledge of the paper: the
platen's response to its steps, staircases, holds and moves (``responses``), and what the
run's own records say of it: loop latency, messages and ``seq`` gaps, the calibration in
use, faults (``bookkeeping``).

A long recording (more than ``windowed.LONG_SAMPLES`` estimates) is read a few chunks at a
time (``windowed``): the same figures, within rounding, in memory that does not grow with it.

Everything is in SI units here (m, rad, s); the report (``analysis.report``) chooses the units
it shows. Nothing here reads anything but the recording.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from positioner.datasets import channels as ch
from positioner.datasets.events import Kind
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, find_rig, segments, stamp_span

from . import noise as nz
from . import windowed
from .bookkeeping import (
    Account,
    CalibrationInUse,
    ChannelCount,
    Latency,
    accounting,
    calibration_in_use,
    faults_in,
    loop_before,
    measure_latency,
    realtime_of,
)
from .noise_stats import AxisNoise
from .reading import Channels, Columns, Doc
from .responses import (
    Motion,
    Staircase,
    StepSet,
    is_ramp,
    measure_hold,
    measure_motion,
    measure_staircase,
    measure_steps,
)
from .steps import changes
from .units import AXES


@dataclass
class MeasuredExperiment:
    """Everything one experiment of a recording shows (what the experiment was meant to do is
    ``run.experiments.Experiment``; this is what the recording shows it did)."""

    segment: Segment
    samples: int
    steps: list[StepSet] = field(default_factory=list)
    staircases: list[Staircase] = field(default_factory=list)
    noise: dict[str, dict[str, AxisNoise]] = field(default_factory=dict)
    noise_skip_s: float = nz.HOLD_SKIP_S
    motions: list[Motion] = field(default_factory=list)
    latency: Latency | None = None
    channels: dict[str, ChannelCount] = field(default_factory=dict)
    calibration: CalibrationInUse | None = None
    faults: list[Doc] = field(default_factory=list)  # the events of events.FAULTS in it

    @property
    def name(self) -> str:
        return self.segment.name

    @property
    def is_hold(self) -> bool:
        return bool(self.noise)


def experiments_of(rec: Recording, rig: str, chans: Channels | None) -> list[Segment]:
    """The experiments from the events, else the whole recording as one (its span from
    ``chans``, else read a few chunks at a time)."""
    segs = segments(rec, rig)
    if segs:
        return segs
    if chans is None:
        span = stamp_span(rec, rig, (ch.SETPOINT, ch.ESTIMATE))
        if span is None:
            return []
        t0, t1 = span[0], span[1] + 1
    else:
        stamps = [d["stamp_ns"] for c in (ch.SETPOINT, ch.ESTIMATE)
                  if (d := chans.read(c)) is not None]
        if not stamps:
            return []
        t0 = min(int(s[0]) for s in stamps)
        t1 = max(int(s[-1]) for s in stamps) + 1
    name = rec.metadata().get("run", {}).get("experiment") or rec.path.name
    return [Segment(name=str(name), index=0, t0_ns=t0, t1_ns=t1,
                    detail={"found_from": "setpoints (no experiment events)"}, complete=True)]


def measure_experiment(seg: Segment, chans: Channels, events: list[Doc], records: list[Doc],
                       initial: Doc | None, decoder: str) -> MeasuredExperiment | None:
    est = chans.seg(ch.ESTIMATE, seg)
    if est is None or est["stamp_ns"].size < 10:
        return None
    sp = chans.seg(ch.SETPOINT, seg)
    truth = chans.seg(ch.TRUTH, seg)
    exp = MeasuredExperiment(seg, int(est["stamp_ns"].size))
    measure_responses(exp, est, sp, truth)
    return bookkeep(exp, chans, events, records, initial, decoder)


def measure_responses(exp: MeasuredExperiment, est: Columns, sp: Columns | None,
                      truth: Columns | None) -> None:
    """What the platen did in an experiment: its steps, staircases, hold noise and moves."""
    seg = exp.segment
    if sp is not None and sp["stamp_ns"].size >= 2:
        moved = [a for a in AXES if changes(sp[a]).size]
        if not moved:
            exp.noise = measure_hold(seg, est, truth)
        exp.steps = measure_steps(seg, est, sp, truth)
        for axis in moved:
            st = measure_staircase(est, sp, axis, seg)
            if st is not None:
                exp.staircases.append(st)
            if is_ramp(sp[axis]):
                exp.motions.append(measure_motion(seg, est, sp, truth, axis))
    elif sp is None:
        exp.noise = measure_hold(seg, est, truth)


def bookkeep(exp: MeasuredExperiment, chans: Channels, events: list[Doc], records: list[Doc],
             initial: Doc | None, decoder: str) -> MeasuredExperiment:
    """What the run's own records say of an experiment: loop latency, each channel's
    messages and gaps, the calibration in use, the faults."""
    seg = exp.segment
    exp.latency = measure_latency(chans.seg(ch.LOOP, seg), loop_before(chans, seg))
    for c in ch.CHANNELS:
        if c.message.startswith("json:") or ch.key(chans.rig, c) not in chans.topics:
            continue
        exp.channels[c.suffix] = chans.count(c, seg)
    exp.calibration = calibration_in_use(seg, events, records, initial, decoder)
    exp.faults = faults_in(seg, events)
    return exp


@dataclass
class Measured:
    """The experiments of a recording and what the whole file holds."""

    rig: str
    decoder: str
    experiments: list[MeasuredExperiment]
    segments: list[Segment]
    counts: dict[str, int]
    logger_stats: dict[str, Doc]  # per topic, the logger's {"count", "gaps", ...}
    run_end: Doc | None  # the source's last run_end event
    events: list[Doc]
    accounts: dict[str, Account] = field(default_factory=dict)
    # realtime: what the source was granted and its CPU's wake-up latency before sample 0
    # (its ``realtime`` event), the floor under the run's loop latency
    realtime: Doc | None = None


def _json_object(text: str) -> Doc | None:
    """A metadata value that holds a JSON object (None where it does not)."""
    try:
        got = json.loads(text)
    except ValueError:
        return None
    return got if isinstance(got, dict) else None


def measure(rec: Recording, rig: str | None = None) -> Measured:
    """Measure every experiment of an open recording."""
    rig = find_rig(rec) if rig is None else rig
    meta = rec.metadata()
    decoder = meta.get("config", {}).get("decoder", "unknown")
    chans = Channels(rec, rig)
    events = chans.events()
    records = chans.calibrations()
    raw = meta.get("calibration", {}).get("record")
    initial = _json_object(raw) if raw else None
    exps: list[MeasuredExperiment] | None = None
    if windowed.is_long(rec, rig):  # a long recording: read a few chunks at a time
        segs = experiments_of(rec, rig, None)
        try:
            plan = windowed.read(rec, rig, segs)
        except windowed.Unordered:  # a channel the windows cannot follow: held whole
            pass
        else:
            exps = []
            for s in segs:
                hold = plan.holds.get(id(s))
                if hold is None:
                    e = measure_experiment(s, plan.chans, events, records, initial, decoder)
                else:
                    e = MeasuredExperiment(s, plan.samples[id(s)], noise=hold.noise())
                    e = bookkeep(e, plan.chans, events, records, initial, decoder)
                if e is not None:
                    exps.append(e)
    if exps is None:
        segs = experiments_of(rec, rig, chans)
        exps = [e for s in segs
                if (e := measure_experiment(s, chans, events, records, initial, decoder))
                is not None]
    stats = {topic: got for topic, text in meta.get("logger_stats", {}).items()
             if (got := _json_object(text)) is not None}
    ends = [e for e in events if e.get("type") == Kind.RUN_END]
    counts = rec.counts()
    return Measured(rig, decoder, exps, segs, counts, stats, ends[-1] if ends else None,
                    events, accounting(rig, counts, stats, events), realtime_of(events))


__all__ = ["Measured", "MeasuredExperiment", "bookkeep", "experiments_of", "measure",
           "measure_experiment", "measure_responses"]
