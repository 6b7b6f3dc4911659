"""``analyze --rerun`` of a long recording (issue 17 item 6: a 30-minute hold is 1.8 M samples
per channel; ``export_recording`` held its three pose channels whole), a few chunks at a time.

Read in batches (``Recording.batches``, as ``windowed`` reads the report), every series is an
envelope: of every ``every`` samples (``every = ceil(samples / ENVELOPE_PAIRS)``, so at most
``ENVELOPE_PAIRS`` pairs a series whatever the length), per axis the smallest and the largest
value, in the order they came, at the first and the last stamp of those samples. A line
through them covers every excursion of the series (nothing is lost that a plot of the whole
could show at that zoom), and with ``every`` of 1 or 2 it is the series itself. The error is
setpoint - truth (else - estimate) on the samples of the same ``stamp_ns``, joined across
batches, then enveloped; the platen's transform is decimated to ``FRAME_RATE_HZ`` as ever, from
every sample. The file says so: a ``TextLog`` line on ``events`` at the first stamp names
``every``, and the export's counts carry it as ``decimation``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording

from . import windowed
from .reading import Columns
from .rerun_layout import ERROR, ESTIMATE, SETPOINT, TRUTH
from .rerun_view import RerunSink
from .units import AXES

ENVELOPE_PAIRS = 100_000  # per series at most this many (min, max) pairs: 200 000 points
GROUPS = ((TRUTH, ch.TRUTH), (ESTIMATE, ch.ESTIMATE), (SETPOINT, ch.SETPOINT))


def envelope(t_ns: np.ndarray, v: np.ndarray, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Of every ``every`` rows of ``v`` (n, k) (the last group may be shorter), per column the
    extreme that came first at the group's first stamp and the other at its last; a group of
    one row is that row. Returns the stamps (int64 ns) and the values, in time order."""
    n = t_ns.size
    if every <= 1 or n == 0:
        return t_ns, v
    full = n // every * every
    ts, vs = [], []
    for a, b in ((0, full), (full, n)):
        m = b - a
        if m == 0:
            continue
        size = every if b == full else m
        groups = m // size
        if size == 1:
            ts.append(t_ns[a:b])
            vs.append(v[a:b])
            continue
        vv = v[a:b].reshape(groups, size, v.shape[1])
        tt = t_ns[a:b].reshape(groups, size)
        lo, hi = vv.argmin(axis=1), vv.argmax(axis=1)
        vmin = np.take_along_axis(vv, lo[:, None, :], axis=1)[:, 0]
        vmax = np.take_along_axis(vv, hi[:, None, :], axis=1)[:, 0]
        first = np.where(lo <= hi, vmin, vmax)
        second = np.where(lo <= hi, vmax, vmin)
        ts.append(np.column_stack([tt[:, 0], tt[:, -1]]).reshape(-1))
        vs.append(np.stack([first, second], axis=1).reshape(-1, v.shape[1]))
    return np.concatenate(ts), np.concatenate(vs)


class _Series:
    """One group's envelope over batches: the rows short of a whole group wait for the next."""

    def __init__(self, every: int) -> None:
        self.every = every
        self._t = np.zeros(0, np.int64)
        self._v = np.zeros((0, len(AXES)))

    def add(self, t_ns: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.concatenate([self._t, np.asarray(t_ns, dtype=np.int64)])
        vv = np.concatenate([self._v, v])
        cut = t.size // self.every * self.every
        self._t, self._v = t[cut:], vv[cut:]
        return envelope(t[:cut], vv[:cut], self.every)

    def end(self) -> tuple[np.ndarray, np.ndarray]:
        return envelope(self._t, self._v, self.every)


def _poses(d: Columns) -> np.ndarray:
    return np.column_stack([np.asarray(d[a], dtype=np.float64) for a in AXES])


def _td(t_ns: np.ndarray) -> np.ndarray:
    return np.asarray(t_ns, dtype=np.int64).astype("timedelta64[ns]")


def send_windowed(sink: RerunSink, rec: Recording, rig: str,
                  events: Sequence[Mapping[str, object]],
                  progress: Callable[[float, float], None] | None = None) -> int:
    """A long recording's poses, their error, the platen and the events into ``sink`` (its
    scene already logged), a few chunks at a time; returns ``every``. ``progress(done,
    total)``: samples of the reference channel read."""
    from .reading import stamp_of
    from .rerun_layout import event_text

    topics = rec.topics()
    keys = {g: ch.key(rig, c) for g, c in GROUPS if ch.key(rig, c) in topics}
    counts = rec.counts()
    n = max((counts.get(k, 0) for k in keys.values()), default=0)
    every = max(1, math.ceil(n / ENVELOPE_PAIRS))
    ref = next((g for g in (TRUTH, ESTIMATE) if g in keys), None)
    error = ref is not None and SETPOINT in keys
    series = {g: _Series(every) for g in (*keys, ERROR)}
    join = windowed.Join("stamp_ns")  # the error: setpoint and reference of the same stamp
    noted = every == 1
    done = 0

    def send(group: str, got: tuple[np.ndarray, np.ndarray]) -> None:
        if got[0].size:
            sink._series(group, _td(got[0]), got[1])

    def send_error(got: tuple[Columns, Columns] | None) -> None:
        if got is not None:
            sp, r = got
            send(ERROR, series[ERROR].add(sp["stamp_ns"], _poses(sp) - _poses(r)))

    for batch in rec.batches({k: windowed.AXIS_FIELDS for k in keys.values()}):
        for g, k in keys.items():
            d = batch[k]
            if not noted and d["stamp_ns"].size:
                sink.event(int(d["stamp_ns"][0]) * 1e-9, f"analyze --rerun: a long recording "
                           f"({n} samples a channel): each series is the min and max of every "
                           f"{every} samples, at their first and last stamp")
                noted = True
            send(g, series[g].add(d["stamp_ns"], _poses(d)))
        if ref is not None:
            r = batch[keys[ref]]
            sink._frames(_td(r["stamp_ns"]), _poses(r))
            done += r["stamp_ns"].size
            if error:
                send_error(join.add(batch[keys[SETPOINT]], r))
            if progress is not None:
                progress(done, counts.get(keys[ref], 0))
    if error:
        send_error(join.end())
    for g, s in series.items():
        send(g, s.end())
    for ev in events:
        text, level = event_text(ev)
        sink.event(stamp_of(ev) * 1e-9, text, level)
    sink.flush()
    return every


__all__ = ["ENVELOPE_PAIRS", "envelope", "send_windowed"]
