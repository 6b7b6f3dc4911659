"""PNG figures of a recording, after Figs. 4-7 of Yu & Kim (2010), plus noise plots.

Each experiment of the recording (``experiment_start``/``experiment_end`` events) yields the
figure its ``figures`` key names: ``step`` -> Fig. 4 (ensemble of the repeated steps),
``psi_staircase`` -> Fig. 5, ``rotation`` -> Fig. 6(a), ``travel`` -> Fig. 6(b), ``velocity``
-> Fig. 7, ``resolution`` -> the 10 um staircase of Section V (``figures_paper``). The holds
(or, without one, the longest flat part of the setpoint) get the noise PSD, the cumulative rms
and the Allan deviation (``figures_noise``). The measured estimate is drawn solid, the
simulator's truth dashed, the setpoint black. matplotlib's Agg backend; every file is written
under a temporary name and renamed, so a reader never sees half a PNG.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, find_rig, segments, slice_channel
from positioner.figure_io import pyplot, save_png

from . import noise as nz
from . import windowed
from .figures_noise import NOISE_AXES, NOISE_PLOTS, Figures
from .figures_paper import PLOTS
from .figures_style import STYLE
from .measure import Measured, experiments_of
from .reading import Channels, Columns, by_stamp

if TYPE_CHECKING:
    from matplotlib.figure import Figure

Progress = Callable[[str], None]


@dataclass
class _Data:
    """The estimate, the setpoint and the truth of a recording (None: absent)."""

    est: Columns | None
    sp: Columns | None
    truth: Columns | None

    @classmethod
    def whole(cls, rec: Recording, rig: str) -> _Data:
        """Each channel read whole, once."""
        chans = Channels(rec, rig)
        return cls(chans.read(ch.ESTIMATE), chans.read(ch.SETPOINT), chans.read(ch.TRUTH))

    @staticmethod
    def cut(d: Columns | None, seg: Segment) -> Columns | None:
        if d is None:
            return None
        out = slice_channel(d, seg)
        return out if out["stamp_ns"].size >= 2 else None


@dataclass
class Sources:
    """What the figures of a recording are drawn from: each experiment with a paper figure
    (its estimate, setpoint and truth) and each noise part's figures (signal -> axis)."""

    experiments: list[tuple[Segment, Columns, Columns, Columns | None]] = field(
        default_factory=list)
    noise: list[tuple[nz.Part, Figures]] = field(default_factory=list)


def _noise_parts(rec: Recording, rig: str, sp: Columns | None) -> list[nz.Part]:
    """The holds; without one, the longest flat part of the setpoint (named ``flat``)."""
    parts = nz.find_parts(rec, rig, sp, "auto")
    holds = [p for p in parts if p.kind == "hold"]
    if holds or not parts:
        return holds
    p = max(parts, key=lambda q: q.t1_ns - q.t0_ns)
    return [nz.Part("flat", p.kind, p.experiment, p.t0_ns, p.t1_ns)]


def _gathered(rec: Recording, rig: str, data: _Data, segs: list[Segment],
              long_holds: dict[tuple[str, int], Figures]) -> Sources:
    """The sources from the channels in ``data`` (whole, or what the windows gathered) and
    the noise of the long holds streamed in windows (by experiment name and start)."""
    out = Sources()
    for seg in segs if data.est is not None else []:
        est, sp = data.cut(data.est, seg), data.cut(data.sp, seg)
        if est is None or sp is None or seg.is_calibration_scan:
            continue
        if any(key in PLOTS for key in seg.figures):
            out.experiments.append((seg, est, sp, data.cut(data.truth, seg)))
    skip_ns = int(nz.HOLD_SKIP_S * 1e9)
    for part in _noise_parts(rec, rig, data.sp):
        streamed = long_holds.get((part.experiment, part.t0_ns - skip_ns))
        if streamed is not None:
            if streamed:
                out.noise.append((part, streamed))
            continue
        sig = nz.part_signals(data.est, data.truth, part) if data.est is not None else {}
        if not sig or sig["estimate"]["stamp_ns"].size < 16:
            continue
        out.noise.append((part, nz.signals_noise(sig, NOISE_AXES)))
    return out


def _windowed(rec: Recording, rig: str, measured: Measured | None) -> Sources:
    """A long recording's sources read a few chunks at a time (``windowed.read``, as the
    report reads it): the experiments it gathers (a short one, or one whose setpoint moves)
    and the long holds' noise, streamed, or taken from ``measured`` (the report's, which
    streamed the same figures); never a whole channel of a long hold."""
    segs = experiments_of(rec, rig, None)
    plan = windowed.read(rec, rig, segs, noise=measured is None)

    def rows(c: ch.Channel) -> Columns | None:
        # taken out of the plan, and one experiment's rows as they are: no second copy
        got = [d for s in segs if (d := plan.chans.rows.pop((id(s), c.suffix), None))
               is not None]
        return by_stamp(got[0] if len(got) == 1 else windowed.concat(got)) if got else None

    data = _Data(rows(ch.ESTIMATE), rows(ch.SETPOINT), rows(ch.TRUTH))
    if measured is None:
        noise = {id(s): h.noise() for s in segs if (h := plan.holds.get(id(s))) is not None}
    else:
        got = {(e.segment.name, e.segment.t0_ns): e.noise for e in measured.experiments}
        noise = {id(s): got.get((s.name, s.t0_ns), {}) for s in segs if id(s) in plan.long_holds}
    long_holds = {(s.name, s.t0_ns): {sig: {a: per[a] for a in NOISE_AXES if a in per}
                                      for sig, per in noise[id(s)].items()}
                  for s in segs if id(s) in noise}
    return _gathered(rec, rig, data, segments(rec, rig), long_holds)


def sources(rec: Recording, rig: str, measured: Measured | None = None) -> Sources:
    """What ``write_all`` draws. A long recording (``windowed.is_long``) is read in windows,
    unless a channel's order forbids it (``windowed.Unordered``); ``measured``, the report
    of the same recording (``measure``), spares the long holds' noise a second pass."""
    if windowed.is_long(rec, rig):
        try:
            return _windowed(rec, rig, measured)
        except windowed.Unordered:
            pass
    return _gathered(rec, rig, _Data.whole(rec, rig), segments(rec, rig), {})


def _unique(name: str, taken: set[str]) -> str:
    k, out = 2, name
    while out in taken:
        out, k = f"{name}-{k}", k + 1
    taken.add(out)
    return out


def write_all(recording: str | os.PathLike[str], out_dir: str | os.PathLike[str],
              progress: Progress | None = None, measured: Measured | None = None) -> list[Path]:
    """Write every figure the recording holds into ``out_dir`` (created if missing); returns
    the paths written, in order. ``progress`` is called with each file's name; ``measured``:
    the recording's report already made (``sources``)."""
    plt = pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    taken: set[str] = set()

    def emit(fig: Figure | None, stem: str) -> None:
        if fig is None:
            return
        try:
            path = save_png(fig, out / f"{_unique(stem, taken)}.png")
        finally:
            plt.close(fig)
        written.append(path)
        if progress is not None:
            progress(path.name)

    with Recording(recording) as rec, plt.rc_context(STYLE):
        try:
            rig = find_rig(rec)
        except ValueError:
            return written
        src = sources(rec, rig, measured if measured is not None and measured.rig == rig
                      else None)
        for seg, est, sp, truth in src.experiments:
            for key in seg.figures:
                if key in PLOTS:
                    prefix, plot = PLOTS[key]
                    emit(plot(seg, est, sp, truth), f"{prefix}-{seg.name}")
        for part, figs in src.noise:
            for prefix, noise_plot in NOISE_PLOTS:
                emit(noise_plot(part, figs), f"{prefix}-{part.name}")
    return written


__all__ = ["Sources", "sources", "write_all"]
