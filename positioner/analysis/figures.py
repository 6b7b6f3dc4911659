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
from pathlib import Path
from typing import TYPE_CHECKING

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, find_rig, segments, slice_channel
from positioner.figure_io import pyplot, save_png

from . import noise as nz
from .figures_noise import NOISE_AXES, NOISE_PLOTS
from .figures_paper import PLOTS
from .figures_style import STYLE
from .reading import Channels, Columns

if TYPE_CHECKING:
    from matplotlib.figure import Figure

Progress = Callable[[str], None]


class _Data:
    """The estimate, the setpoint and the truth of a recording, each read once."""

    def __init__(self, rec: Recording, rig: str) -> None:
        chans = Channels(rec, rig)
        self.est = chans.read(ch.ESTIMATE)
        self.sp = chans.read(ch.SETPOINT)
        self.truth = chans.read(ch.TRUTH)

    @staticmethod
    def cut(d: Columns | None, seg: Segment) -> Columns | None:
        if d is None:
            return None
        out = slice_channel(d, seg)
        return out if out["stamp_ns"].size >= 2 else None


def _noise_parts(rec: Recording, rig: str, data: _Data) -> list[nz.Part]:
    """The holds; without one, the longest flat part of the setpoint (named ``flat``)."""
    parts = nz.find_parts(rec, rig, data.sp, "auto")
    holds = [p for p in parts if p.kind == "hold"]
    if holds or not parts:
        return holds
    p = max(parts, key=lambda q: q.t1_ns - q.t0_ns)
    return [nz.Part("flat", p.kind, p.experiment, p.t0_ns, p.t1_ns)]


def _unique(name: str, taken: set[str]) -> str:
    k, out = 2, name
    while out in taken:
        out, k = f"{name}-{k}", k + 1
    taken.add(out)
    return out


def write_all(recording: str | os.PathLike[str], out_dir: str | os.PathLike[str],
              progress: Progress | None = None) -> list[Path]:
    """Write every figure the recording holds into ``out_dir`` (created if missing); returns
    the paths written, in order. ``progress`` is called with each file's name."""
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
        data = _Data(rec, rig)
        if data.est is None:
            return written
        for seg in segments(rec, rig):
            est, sp = data.cut(data.est, seg), data.cut(data.sp, seg)
            if est is None or sp is None or seg.is_calibration_scan:
                continue
            truth = data.cut(data.truth, seg)
            for key in seg.figures:
                if key in PLOTS:
                    prefix, plot = PLOTS[key]
                    emit(plot(seg, est, sp, truth), f"{prefix}-{seg.name}")
        for part in _noise_parts(rec, rig, data):
            sig = nz.part_signals(data.est, data.truth, part)
            if not sig or sig["estimate"]["stamp_ns"].size < 16:
                continue
            figs = nz.signals_noise(sig, NOISE_AXES)
            for prefix, noise_plot in NOISE_PLOTS:
                emit(noise_plot(part, figs), f"{prefix}-{part.name}")
    return written


__all__ = ["write_all"]
