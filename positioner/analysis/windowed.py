"""A long recording measured a few chunks at a time (issue 17 item 6: a 30-minute hold is
1.8 M samples per channel; held whole, its channels and the chunks behind them took 2 GB).

``measure`` (``analysis.measure``) comes here when the estimate holds more than
``LONG_SAMPLES`` messages. The file is read in batches of chunks (``Recording.batches``),
never a whole channel:

1. every sample channel's ``stamp_ns`` and ``seq``, the setpoint and ``status/loop``: each
   experiment's message counts and ``seq`` gaps (``count_channel``'s figures), whether its
   setpoint moves (``steps.changes``'s test), and the loop windows (one per 100 samples,
   kept whole);
2. the estimate, the setpoint and the truth: an experiment of at most ``LONG_SAMPLES``
   estimates, or one whose setpoint moves, is gathered and measured as ``measure`` measures
   any (``measure_responses``: identical figures, only its own rows held, and of them
   ``AXIS_FIELDS``); a long hold
   feeds the first pass of its ``NoiseStream`` (estimate, platen, decoder error);
3. the long holds' second pass, a signal at a time, from the samples the first spilled
   to temporary files (unnamed, removed when read: 56 bytes a sample and signal, 300 MB of
   disk for a 30-minute hold with truth), not decoded from the recording again.

Each experiment's bookkeeping (latency, channels, calibration, faults) is ``measure``'s.
A channel whose stamps go back in the file, or whose ``seq`` does not rise, is not read so
(``Unordered``): ``measure`` then holds it whole as before.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, slice_channel

from . import noise as nz
from .noise_stream import NoiseStream
from .reading import ChannelCount, Channels, Columns, by_stamp
from .units import AXES

# an experiment with more estimates than this (2 minutes at 1 kHz) is not held whole when it
# is a hold; a recording with more is read in batches
LONG_SAMPLES = 120_000
AXIS_FIELDS = ("stamp_ns", "seq", *AXES)  # what a hold's noise and the responses read
MOVE_TOLERANCE = 1e-9  # steps.changes: a change larger than this times the largest |value|


class Unordered(Exception):
    """A channel the windows cannot follow (stamps back in file order, ``seq`` not rising)."""


def is_long(rec: Recording, rig: str) -> bool:
    """Whether the recording's estimate holds more than ``LONG_SAMPLES`` messages."""
    return rec.counts().get(ch.key(rig, ch.ESTIMATE), 0) > LONG_SAMPLES


@dataclass
class _Count:
    """``count_channel`` of one channel in one experiment, from its rows in windows."""

    n: int = 0
    first_ns: int = 0
    last_ns: int = 0
    first_seq: int = 0
    last_seq: int = 0

    def add(self, stamp: np.ndarray, seq: np.ndarray, topic: str) -> None:
        if not stamp.size:
            return
        s = np.asarray(seq, dtype=np.int64)
        if (self.n and s[0] <= self.last_seq) or (np.diff(s) <= 0).any():
            raise Unordered(f"{topic}: seq does not rise")
        if not self.n:
            self.first_ns, self.first_seq = int(stamp[0]), int(s[0])
        self.n += stamp.size
        self.last_ns, self.last_seq = int(stamp[-1]), int(s[-1])

    def result(self) -> ChannelCount:
        if not self.n:
            return ChannelCount(0, 0)
        return ChannelCount(self.n, self.last_seq - self.first_seq - (self.n - 1),
                            self.first_ns, self.last_ns)


@dataclass
class _Moves:
    """Per axis, what ``steps.changes`` needs to say whether a setpoint moves: its largest
    |value| and |step between samples|, over the experiment's rows in windows."""

    n: int = 0
    top: np.ndarray = field(default_factory=lambda: np.zeros(len(AXES)))
    step: np.ndarray = field(default_factory=lambda: np.zeros(len(AXES)))
    last: np.ndarray | None = None

    def add(self, sp: Columns) -> None:
        if not sp["stamp_ns"].size:
            return
        q = np.column_stack([np.asarray(sp[a], dtype=float) for a in AXES])
        self.top = np.maximum(self.top, np.abs(q).max(axis=0))
        d = np.abs(np.diff(q if self.last is None else np.vstack([self.last, q]), axis=0))
        if d.size:
            self.step = np.maximum(self.step, d.max(axis=0))
        self.last, self.n = q[-1], self.n + len(q)

    def moved(self) -> list[str]:
        if self.n < 2:
            return []
        scale = np.maximum(self.top, 1e-12)
        return [a for i, a in enumerate(AXES) if self.step[i] > MOVE_TOLERANCE * scale[i]]


class Join:
    """The rows of two channels with the same ``key`` (``seq`` for a hold's estimate and
    truth, as ``noise.align``; ``stamp_ns`` for the Rerun export's error), both rising,
    window by window: rows past the lower of the two last keys wait for the next window."""

    def __init__(self, key: str = "seq") -> None:
        self.key = key
        self._e: Columns | None = None
        self._t: Columns | None = None

    def add(self, est: Columns, tru: Columns) -> tuple[Columns, Columns]:
        e = est if self._e is None else concat([self._e, est])
        t = tru if self._t is None else concat([self._t, tru])
        k = self.key
        if not e[k].size or not t[k].size:
            self._e, self._t = e, t
            return _take(e, slice(0, 0)), _take(t, slice(0, 0))
        bound = min(int(e[k][-1]), int(t[k][-1]))
        ke = int(np.searchsorted(e[k], bound, side="right"))
        kt = int(np.searchsorted(t[k], bound, side="right"))
        self._e, self._t = _take(e, slice(ke, None)), _take(t, slice(kt, None))
        _, ie, it = np.intersect1d(e[k][:ke], t[k][:kt], assume_unique=True,
                                   return_indices=True)
        return _take(e, ie), _take(t, it)

    def end(self) -> tuple[Columns, Columns] | None:
        if self._e is None or self._t is None:
            return None
        _, ie, it = np.intersect1d(self._e[self.key], self._t[self.key], assume_unique=True,
                                   return_indices=True)
        return _take(self._e, ie), _take(self._t, it)


def concat(parts: list[Columns]) -> Columns:
    """The rows of several windows of one channel, in order, as one set of columns."""
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _take(d: Columns, sel: slice | np.ndarray) -> Columns:
    return {k: v[sel] for k, v in d.items()}


def _axes(d: Columns) -> np.ndarray:
    return np.column_stack([np.asarray(d[a], dtype=float) for a in AXES])


class _Hold:
    """A long hold's ``NoiseStream`` per signal (``noise.part_signals``'s), fed window by
    window: the estimate; with truth, the platen and the decoder's error. Their first pass
    spills the samples to temporary files; the second pass reads them back, a signal at a
    time (each holds its Allan lags alone)."""

    def __init__(self, seg: Segment, truth: bool) -> None:
        self.part = Segment("", 0, seg.t0_ns + int(nz.HOLD_SKIP_S * 1e9), seg.t1_ns)
        self.streams = {"estimate": NoiseStream(AXES, spill=True)}
        if truth:
            self.streams["platen"] = NoiseStream(AXES, spill=True)
            self.streams["decoder_error"] = NoiseStream(AXES, spill=True)
        self._join = Join()
        self._noise: dict[str, dict[str, nz.AxisNoise]] = {}

    def feed(self, est: Columns, tru: Columns | None) -> None:
        """A window of the first pass."""
        e = slice_channel(est, self.part)
        self.streams["estimate"].add(e["stamp_ns"], _axes(e))
        if "platen" in self.streams:
            t = slice_channel(tru, self.part) if tru is not None else _take(e, slice(0, 0))
            self._pair(*self._join.add(e, t))

    def end(self) -> None:
        """The first pass is over: the second, from the spilled samples."""
        if "platen" in self.streams and (got := self._join.end()) is not None:
            self._pair(*got)
        if self.streams["estimate"].n < 10:  # measure_hold: no noise figures
            self.streams = {}
        elif "platen" in self.streams and self.streams["platen"].n < 4:
            del self.streams["platen"], self.streams["decoder_error"]
        for name, s in self.streams.items():
            s.replay()
            self._noise[name] = s.result()

    def _pair(self, e: Columns, t: Columns) -> None:
        self.streams["platen"].add(t["stamp_ns"], _axes(t))
        self.streams["decoder_error"].add(e["stamp_ns"], _axes(e) - _axes(t))

    def noise(self) -> dict[str, dict[str, nz.AxisNoise]]:
        """The figures (``noise.signals_noise``'s), once ``end`` has run."""
        return self._noise


class WindowedChannels(Channels):
    """``Channels`` for ``measure_experiment`` and ``bookkeep`` from what the windows kept:
    each gathered experiment's estimate, setpoint and truth, the whole ``status/loop``, and
    each experiment's channel counts."""

    def __init__(self, rec: Recording, rig: str, loop: Columns | None) -> None:
        super().__init__(rec, rig)
        self._cache[ch.key(rig, ch.LOOP)] = loop
        self.rows: dict[tuple[int, str], Columns | None] = {}
        self.counts: dict[tuple[int, str], ChannelCount] = {}

    def read(self, c: ch.Channel) -> Columns | None:
        if c != ch.LOOP:
            raise AssertionError(f"{c.suffix} is read in windows, not whole")
        return super().read(c)

    def seg(self, c: ch.Channel, s: Segment) -> Columns | None:
        if c == ch.LOOP:
            return super().seg(c, s)
        return self.rows.get((id(s), c.suffix))

    def count(self, c: ch.Channel, s: Segment) -> ChannelCount:
        return self.counts.get((id(s), c.suffix), ChannelCount(0, 0))


@dataclass
class Plan:
    """What the windows found of each experiment: the gathered ones' channels, the long
    holds' noise streams, and the channels (``WindowedChannels``) to measure them with."""

    chans: WindowedChannels
    holds: dict[int, _Hold]  # id(segment) -> its streams
    samples: dict[int, int]  # id(segment) -> estimates in it
    long_holds: set[int] = field(default_factory=set)  # id(segment): streamed, not gathered


def _rows(data: Columns, s: Segment) -> Columns:
    stamp = data["stamp_ns"]
    a, b = np.searchsorted(stamp, [s.t0_ns, s.t1_ns], side="left")
    return {k: v[a:b] for k, v in data.items()}


def read(rec: Recording, rig: str, segs: list[Segment], noise: bool = True) -> Plan:
    """Read the recording in windows for ``segs`` (``Unordered``: it cannot be). Without
    ``noise``, the long holds are found (``Plan.long_holds``) but their noise not streamed
    (the figures take it from the report's measurement)."""
    topics = rec.topics()
    sample = [c for c in ch.CHANNELS if not c.message.startswith("json:")
              and ch.key(rig, c) in topics]
    order: dict[str, int] = {}  # per topic, the last stamp seen: stamps must not go back

    def ordered(topic: str, stamp: np.ndarray) -> None:
        if not stamp.size:
            return
        if (np.diff(stamp) < 0).any() or stamp[0] < order.get(topic, stamp[0]):
            raise Unordered(f"{topic}: stamps go back in file order")
        order[topic] = int(stamp[-1])

    # 1: counts, setpoint moves, the loop
    counts = {(id(s), c.suffix): _Count() for s in segs for c in sample}
    moves = {id(s): _Moves() for s in segs}
    loop: list[Columns] = []
    want: dict[str, tuple[str, ...] | None] = {ch.key(rig, c): ("stamp_ns", "seq")
                                                for c in sample}
    for c in (ch.SETPOINT, ch.LOOP):
        if ch.key(rig, c) in want:
            want[ch.key(rig, c)] = None
    for batch in rec.batches(want):
        for c in sample:
            k = ch.key(rig, c)
            cols = batch[k]
            ordered(k, cols["stamp_ns"])
            for s in segs:
                got = _rows(cols, s)
                counts[(id(s), c.suffix)].add(got["stamp_ns"], got["seq"], k)
                if c == ch.SETPOINT:
                    moves[id(s)].add(got)
            if c == ch.LOOP:
                loop.append(cols)
    chans = WindowedChannels(rec, rig, by_stamp(concat(loop)) if loop and
                             sum(len(p["stamp_ns"]) for p in loop) else None)
    chans.counts = {key: n.result() for key, n in counts.items()}
    est_n = {id(s): chans.counts.get((id(s), ch.ESTIMATE.suffix), ChannelCount(0, 0)).messages
             for s in segs}
    has_truth = ch.TRUTH in sample
    # a hold as ``measure_experiment`` finds one: no setpoint, or one that does not move
    long = {id(s) for s in segs
            if est_n[id(s)] > LONG_SAMPLES
            and (moves[id(s)].n == 0 or (moves[id(s)].n >= 2 and not moves[id(s)].moved()))}
    holds = {id(s): _Hold(s, has_truth) for s in segs if id(s) in long} if noise else {}
    gather = [s for s in segs if id(s) not in long and est_n[id(s)] >= 10]
    if not gather and not holds:
        return Plan(chans, holds, est_n, long)

    # 2: the gathered experiments' rows, the holds' first pass (their second reads back
    # what it spilled)
    signals = [c for c in (ch.ESTIMATE, ch.SETPOINT, ch.TRUTH) if c in sample]
    parts: dict[tuple[int, str], list[Columns]] = {}
    use = signals if gather else [c for c in signals if c != ch.SETPOINT]
    for batch in rec.batches({ch.key(rig, c): AXIS_FIELDS for c in use}):
        by = {c.suffix: batch[ch.key(rig, c)] for c in use}
        for s in gather:
            for suffix, d in by.items():
                got = _rows(d, s)
                if got["stamp_ns"].size:
                    parts.setdefault((id(s), suffix), []).append(got)
        for h in holds.values():
            h.feed(by[ch.ESTIMATE.suffix], by.get(ch.TRUTH.suffix))
    chans.rows = {key: concat(p) for key, p in parts.items()}
    del parts
    for h in holds.values():
        h.end()
    return Plan(chans, holds, est_n, long)


__all__ = ["AXIS_FIELDS", "LONG_SAMPLES", "Join", "Plan", "Unordered", "WindowedChannels", "concat",
           "is_long", "read"]
