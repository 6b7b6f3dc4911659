"""PNG figures of a recording, after Figs. 4-7 of Yu & Kim (2010), plus noise plots.

Each experiment of the recording (``experiment_start``/``experiment_end`` events) yields the
figure its ``figures`` key names: ``step`` -> Fig. 4 (ensemble of the repeated steps),
``psi_staircase`` -> Fig. 5, ``rotation`` -> Fig. 6(a), ``travel`` -> Fig. 6(b), ``velocity``
-> Fig. 7, ``resolution`` -> the 10 um staircase of Section V. The holds (or, without one, the
longest flat part of the setpoint) get the noise PSD, the cumulative rms and the Allan
deviation (``noise``). The measured estimate is drawn solid, the simulator's truth dashed, the
setpoint black. matplotlib's Agg backend; every file is written under a temporary name and
renamed, so a reader never sees half a PNG.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, find_rig, segments, slice_channel
from positioner.figure_io import pyplot, save_png

from . import noise as nz
from .steps import Ensemble, ensemble, jumps, step_figures, step_windows

# the crossover of the x/y loops (Section IV: 25.27 and 22.4 Hz), marked on the noise plots
CROSSOVER_HZ = 25.0
STYLE = {"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 8.5,
         "figure.titlesize": 12, "axes.grid": True, "grid.alpha": 0.3, "lines.linewidth": 1.0,
         "axes.formatter.useoffset": False}
EST, TRUTH, SP, ERR = "C0", "C1", "k", "C2"
Progress = Callable[[str], None]


def _t(d: dict[str, np.ndarray], t0_ns: int) -> np.ndarray:
    return (np.asarray(d["stamp_ns"]) - t0_ns) * 1e-9


def _moving_axis(sp: dict[str, np.ndarray], axes: tuple[str, ...]) -> str:
    # the axis the setpoint moves most; 1 mrad counts as 50 um
    return max(axes, key=lambda a: float(np.ptp(sp[a])) * (1.0 if a in nz.LINEAR else 0.05))


def _velocity(t: np.ndarray, y: np.ndarray, window_s: float = 0.021) -> np.ndarray:
    """Savitzky-Golay derivative (3rd order) over ``window_s``, as ``metrics.velocity_metrics``."""
    if t.size < 7:
        return np.gradient(y, t) if t.size > 1 else np.zeros_like(y)
    dt = float(np.median(np.diff(t)))
    n = min(max(int(round(window_s / dt)) | 1, 5), t.size - (1 - t.size % 2))
    return np.asarray(signal.savgol_filter(y, n, 3, deriv=1, delta=dt))


class _Data:
    def __init__(self, rec: Recording, rig: str) -> None:
        chans = nz._Channels(rec, rig)
        self.est = chans.read(ch.ESTIMATE)
        self.sp = chans.read(ch.SETPOINT)
        self.truth = chans.read(ch.TRUTH)

    @staticmethod
    def cut(d: dict[str, np.ndarray] | None, seg: Segment) -> dict[str, np.ndarray] | None:
        if d is None:
            return None
        out = slice_channel(d, seg)
        return out if out["stamp_ns"].size >= 2 else None


# -- Fig. 4: step responses -------------------------------------------------------------
def _overlay(d: dict[str, np.ndarray], axis: str, step_ns: np.ndarray, sizes: np.ndarray,
             grid: np.ndarray) -> np.ndarray:
    """Each step's response on ``grid`` (s from the step), less its pre-step level, flipped
    to rise (rows: steps), in the axis unit."""
    t_ref = int(d["stamp_ns"][0])
    t = _t(d, t_ref)
    pre = grid < 0
    rows = []
    for s_ns, size in zip(step_ns, sizes):
        ts = (s_ns - t_ref) * 1e-9 + grid
        if ts[0] < t[0] or ts[-1] > t[-1]:
            continue
        yy = np.interp(ts, t, d[axis])
        rows.append((yy - yy[pre].mean()) * math.copysign(1.0, size))
    return np.array(rows).reshape(len(rows), grid.size)


def fig_step(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
             truth: dict[str, np.ndarray] | None) -> Any:
    plt = pyplot()
    axis = _moving_axis(sp, ("x", "y", "z"))
    w = step_windows(sp, axis, nz.AXES, seg.t0_ns, seg.t1_ns)
    step_ns, sizes, ends = w.step_ns, w.sizes, w.ends_ns
    if step_ns.size == 0:
        return None
    dt = float(np.median(np.diff(est["stamp_ns"]))) * 1e-9
    post = float(np.median((ends - step_ns) * 1e-9))
    pre = min(0.05, float(np.min((step_ns - seg.t0_ns) * 1e-9)))
    grid = np.arange(-int(pre / dt), int(post / dt)) * dt
    r_est = _overlay(est, axis, step_ns, sizes, grid)
    if r_est.shape[0] == 0:
        return None
    size = float(np.mean(np.abs(sizes)))
    sc, unit = 1e6, "µm"
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1.25, 1]})
    ms = grid * 1e3
    for k, row in enumerate(r_est):
        a0.plot(ms, row * sc, color=EST, alpha=0.18, lw=0.6,
                label="each step (estimate)" if k == 0 else None)
    mean = r_est.mean(axis=0)
    a0.plot(ms, mean * sc, color=EST, lw=1.8, label=f"mean of {r_est.shape[0]} (estimate)")
    if truth is not None:
        r_tr = _overlay(truth, axis, step_ns, sizes, grid)
        if r_tr.shape[0]:
            a0.plot(ms, r_tr.mean(axis=0) * sc, "--", color=TRUTH, lw=1.4,
                    label="mean (truth)")
    a0.step(ms, np.where(grid >= 0, size, 0.0) * sc, where="post", color=SP, lw=1.0,
            label="setpoint")
    # the figures of the report (analysis.measure), not of the plot's grid
    ens = ensemble(est["stamp_ns"], est[axis], step_ns, sizes, ends, step_ns - w.starts_ns, dt,
                   w.targets)
    sf = step_figures(ens if ens is not None else Ensemble(grid, mean / size,
                                                             r_est.shape[0], size, sizes))
    txt = (f"rise 10-90 %: {sf.rise_time_s * 1e3:.1f} ms (paper < 25)\n"
           f"overshoot: {sf.overshoot_pct:.1f} % (paper ≈ 20)\n"
           f"settling ±{sf.band * 100:.0f} %: {sf.settling_time_s * 1e3:.0f} ms (paper < 220)\n"
           f"steady-state error: {sf.steady_state_error * sc:+.2f} {unit}")
    a0.text(0.98, 0.04, txt, transform=a0.transAxes, ha="right", va="bottom", fontsize=9,
            bbox={"boxstyle": "round", "fc": "white", "ec": "0.7", "alpha": 0.9})
    a0.set_xlim(ms[0], ms[-1])
    a0.set_ylim(-0.15 * size * sc, 1.45 * size * sc)
    a0.set_xlabel("time from the step (ms)")
    a0.set_ylabel(f"{axis} from the pre-step level ({unit}, steps down flipped)")
    a0.set_title(f"Ensemble of the {r_est.shape[0]} steps")
    a0.legend(loc="upper right")
    t = _t(est, seg.t0_ns)
    a1.plot(t, est[axis] * sc, color=EST, lw=0.7, label="estimate")
    if truth is not None:
        a1.plot(_t(truth, seg.t0_ns), truth[axis] * sc, "--", color=TRUTH, lw=0.7,
                label="truth")
    a1.plot(_t(sp, seg.t0_ns), sp[axis] * sc, color=SP, lw=0.9, label="setpoint")
    a1.set_xlabel("time in the experiment (s)")
    a1.set_ylabel(f"{axis} ({unit})")
    a1.set_title("The whole experiment")
    a1.legend(loc="center right")
    sub = "(a)" if axis == "x" else "(b)" if axis == "y" else ""
    fig.suptitle(f"Fig. 4{sub}: {size * sc:.0f} {unit} step response in {axis} "
                 f"- {seg.name}")
    fig.tight_layout()
    return fig


# -- Fig. 5 and the resolution staircase ------------------------------------------------
def _series(ax: Any, seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
            truth: dict[str, np.ndarray] | None, axis: str, scale: float,
            sel: tuple[float, float] | None = None) -> None:
    for d, style, color, label, lw in ((est, "-", EST, "estimate", 0.8),
                                       (truth, "--", TRUTH, "truth", 0.9),
                                       (sp, "-", SP, "setpoint", 1.1)):
        if d is None:
            continue
        t = _t(d, seg.t0_ns)
        keep = np.ones(t.size, bool) if sel is None else (t >= sel[0]) & (t <= sel[1])
        ax.plot(t[keep], d[axis][keep] * scale, style, color=color, lw=lw, label=label)


def fig_psi_staircase(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
                      truth: dict[str, np.ndarray] | None) -> Any:
    plt = pyplot()
    j = jumps(sp["psi"])
    if j.size == 0:
        return None
    t_sp = _t(sp, seg.t0_ns)
    sizes = np.degrees(sp["psi"][j] - sp["psi"][j - 1])
    groups = sorted({float(f"{abs(s):.2g}") for s in sizes}, reverse=True)
    fig, axes = plt.subplots(1, len(groups), figsize=(6 * len(groups), 4.8), squeeze=False)
    t_end = float(t_sp[-1])
    for k, (ax, g) in enumerate(zip(axes[0], groups)):
        idx = np.flatnonzero(np.isclose(np.abs(sizes), g, rtol=0.2))
        ts = t_sp[j[idx]]
        dwell = float(np.median(np.diff(ts))) if ts.size > 1 else 0.5
        lo = max(0.0, float(ts[0]) - 0.5 * dwell)
        hi = min(t_end, float(ts[-1]) + dwell)
        _series(ax, seg, est, sp, truth, "psi", math.degrees(1.0), (lo, hi))
        ax.set_xlim(lo, hi)
        ax.set_xlabel("time in the experiment (s)")
        ax.set_ylabel("ψ (deg)")
        ax.set_title(f"({'abcd'[k]}) {idx.size} steps of {g:g}°")
        ax.legend(loc="upper left")
    fig.suptitle(f"Fig. 5: staircase rotations about z - {seg.name}")
    fig.tight_layout()
    return fig


def fig_resolution(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
                   truth: dict[str, np.ndarray] | None) -> Any:
    plt = pyplot()
    axis = _moving_axis(sp, ("x", "y"))
    fig, ax = plt.subplots(figsize=(10, 4.8))
    _series(ax, seg, est, sp, truth, axis, 1e6)
    j = jumps(sp[axis])
    step = float(np.median(np.abs(np.diff(sp[axis])[j - 1]))) * 1e6 if j.size else math.nan
    ax.set_xlabel("time in the experiment (s)")
    ax.set_ylabel(f"{axis} (µm)")
    ax.legend(loc="upper right")
    fig.suptitle(f"Section V resolution: {step:.0f} µm staircase in {axis} - {seg.name}")
    fig.tight_layout()
    return fig


# -- Fig. 6 and 7: large motions --------------------------------------------------------
def _errors(ax: Any, seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
            truth: dict[str, np.ndarray] | None, axis: str, scale: float, unit: str) -> None:
    ref = np.interp(est["stamp_ns"], sp["stamp_ns"], sp[axis])
    t = _t(est, seg.t0_ns)
    if truth is not None:  # behind: it is the smaller of the two on a move
        err = nz.decoder_error(est, truth, (axis,))
        ax.plot(_t(err, seg.t0_ns), err[axis] * scale, color=ERR, lw=0.6, alpha=0.8,
                label="estimate - truth (decoder error)")
    ax.plot(t, (est[axis] - ref) * scale, color=EST, lw=0.6, alpha=0.8,
            label="estimate - setpoint")
    ax.set_ylabel(f"error ({unit})")
    ax.legend(loc="upper right", ncol=2)


def _large_motion(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
                  truth: dict[str, np.ndarray] | None, axis: str, title: str,
                  speed: bool) -> Any:
    plt = pyplot()
    angle = axis not in nz.LINEAR
    pos_scale, pos_unit = (math.degrees(1.0), "deg") if angle else (1e3, "mm")
    err_scale, err_unit = (math.degrees(1.0) * 1e3, "mdeg") if angle else (1e6, "µm")
    n = 3 if speed else 2
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.6 * n + 1.2), sharex=True,
                             gridspec_kw={"height_ratios": [1.6] + [1.0] * (n - 1)})
    name = {"psi": "ψ"}.get(axis, axis)
    _series(axes[0], seg, est, sp, truth, axis, pos_scale)
    axes[0].set_ylabel(f"{name} ({pos_unit})")
    axes[0].legend(loc="upper left")
    if speed:
        t, ts = _t(est, seg.t0_ns), _t(sp, seg.t0_ns)
        axes[1].plot(t, _velocity(t, est[axis]) * pos_scale, color=EST, lw=0.8,
                     label="estimate (21 ms Savitzky-Golay)")
        if truth is not None:
            tt = _t(truth, seg.t0_ns)
            axes[1].plot(tt, _velocity(tt, truth[axis]) * pos_scale, "--", color=TRUTH,
                         lw=0.8, label="truth")
        axes[1].plot(ts, np.gradient(sp[axis], ts) * pos_scale, color=SP, lw=1.0,
                     label="setpoint")
        axes[1].set_ylabel(f"velocity ({pos_unit}/s)")
        axes[1].legend(loc="lower right")
    _errors(axes[-1], seg, est, sp, truth, axis, err_scale, err_unit)
    err = [est[axis] - np.interp(est["stamp_ns"], sp["stamp_ns"], sp[axis])]
    if truth is not None:
        err.append(nz.decoder_error(est, truth, (axis,))[axis])
    lim = max(float(np.percentile(np.abs(e), 99.9)) for e in err) * err_scale
    if math.isfinite(lim) and lim > 0:
        axes[-1].set_ylim(-1.6 * lim, 1.6 * lim)
    axes[-1].set_xlabel("time in the experiment (s)")
    fig.suptitle(f"{title} - {seg.name}")
    fig.tight_layout()
    return fig


def fig_rotation(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
                 truth: dict[str, np.ndarray] | None) -> Any:
    rng = math.degrees(float(np.ptp(est["psi"])))
    return _large_motion(seg, est, sp, truth, "psi",
                         f"Fig. 6(a): {rng:.1f}° rotation about z", speed=False)


def fig_travel(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
               truth: dict[str, np.ndarray] | None) -> Any:
    axis = _moving_axis(sp, ("x", "y"))
    rng = float(np.ptp(est[axis])) * 1e3
    label = "Fig. 6(b)" if axis == "x" else "Section V (as Fig. 6(b))"
    return _large_motion(seg, est, sp, truth, axis,
                         f"{label}: {rng:.0f} mm travel in {axis}", speed=True)


def fig_velocity(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
                 truth: dict[str, np.ndarray] | None) -> Any:
    axis = _moving_axis(sp, ("x", "y"))
    t = _t(est, seg.t0_ns)
    vmax = float(np.max(np.abs(_velocity(t, est[axis]))))
    return _large_motion(seg, est, sp, truth, axis,
                         f"Fig. 7: position profile in {axis} (max {vmax:.2f} m/s)",
                         speed=True)


# figure key of an experiment -> (file prefix, plotter)
PLOTS: dict[str, tuple[str, Callable[..., Any]]] = {
    "step": ("fig4", fig_step),
    "psi_staircase": ("fig5", fig_psi_staircase),
    "rotation": ("fig6a", fig_rotation),
    "travel": ("fig6b", fig_travel),
    "velocity": ("fig7", fig_velocity),
    "resolution": ("sec5-resolution", fig_resolution),
}


# -- noise ------------------------------------------------------------------------------
NOISE_AXES = ("x", "y", "psi")
SIGNAL_STYLE = {"estimate": (EST, "-", "estimate"), "platen": (TRUTH, "--", "platen (truth)"),
                "decoder_error": (ERR, "-", "decoder error (estimate - truth)")}


def _noise_axes(title: str) -> tuple[Any, Any]:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(NOISE_AXES), figsize=(5.0 * len(NOISE_AXES), 4.6))
    fig.suptitle(title)
    return fig, axes


def _plain_log(ax: Any, x: bool = True, y: bool = True) -> None:
    """Log axes labelled 0.01, 1, 100 (or 1e-06): plain text reads faster than 10^k and
    draws without mathtext; minor ticks unlabelled."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fmt = FuncFormatter(lambda v, _: f"{v:g}")
    for on, axis in ((x, ax.xaxis), (y, ax.yaxis)):
        if on:
            axis.set_major_formatter(fmt)
            axis.set_minor_formatter(NullFormatter())


def _still(ax: Any, figs: dict[str, dict[str, nz.AxisNoise]], a: str) -> bool:
    """True (and the panel says so) when no signal moves in axis ``a``: nothing to log-plot."""
    if any(per[a].rms > 0 for per in figs.values()):
        return False
    ax.text(0.5, 0.5, f"{_label(a)}: no variation recorded", transform=ax.transAxes,
            ha="center", va="center", color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.grid(False)
    return True


def _label(a: str) -> str:
    return {"psi": "ψ", "theta": "θ", "phi": "φ"}.get(a, a)


def _unit(a: str) -> tuple[float, str]:
    sc, unit = nz.unit_of(a)
    return sc, unit.replace("u", "µ", 1)


def fig_noise_psd(part: nz.Part, figs: dict[str, dict[str, nz.AxisNoise]]) -> Any:
    fig, axes = _noise_axes(f"Noise PSD (Section V: 6 µm rms in x and y) - {part.name}")
    for ax, a in zip(axes, NOISE_AXES):
        if _still(ax, figs, a):
            continue
        sc, unit = _unit(a)
        for name, per in figs.items():
            color, style, label = SIGNAL_STYLE[name]
            n = per[a]
            ax.loglog(n.f[1:], n.psd[1:] * sc * sc, style, color=color, lw=0.9,
                      label=f"{label}: {n.rms * sc:.2f} {unit} rms")
        ax.axvline(CROSSOVER_HZ, color="0.4", ls=":", lw=1.0)
        ax.text(CROSSOVER_HZ * 1.05, 0.97, "crossover", transform=ax.get_xaxis_transform(),
                va="top", fontsize=8, color="0.3")
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel(f"PSD of {_label(a)} ({unit}²/Hz)")
        _plain_log(ax)
        ax.set_title(_label(a))
        ax.legend(loc="lower left")
    fig.tight_layout()
    return fig


def fig_noise_cumrms(part: nz.Part, figs: dict[str, dict[str, nz.AxisNoise]]) -> Any:
    fig, axes = _noise_axes(f"Cumulative rms below each frequency - {part.name}")
    for ax, a in zip(axes, NOISE_AXES):
        if _still(ax, figs, a):
            continue
        sc, unit = _unit(a)
        for name, per in figs.items():
            color, style, label = SIGNAL_STYLE[name]
            n = per[a]
            ax.semilogx(n.f[1:], n.cum_rms[1:] * sc, style, color=color, lw=1.2,
                        label=f"{label}: 50 % < {n.f50_hz:.0f} Hz, 90 % < {n.f90_hz:.0f} Hz")
            for fr, mk in ((n.f50_hz, "o"), (n.f90_hz, "s")):
                if math.isfinite(fr):
                    ax.plot(fr, np.interp(fr, n.f, n.cum_rms) * sc, mk, color=color, ms=4)
        ax.axvline(CROSSOVER_HZ, color="0.4", ls=":", lw=1.0)
        ax.set_ylim(bottom=0)
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel(f"rms of {_label(a)} below f ({unit})")
        _plain_log(ax, y=False)
        ax.set_title(f"{_label(a)} (● 50 %, ■ 90 % of the variance)")
        ax.legend(loc="lower right", fontsize=7.5)
    fig.tight_layout()
    return fig


def fig_noise_allan(part: nz.Part, figs: dict[str, dict[str, nz.AxisNoise]]) -> Any:
    fig, axes = _noise_axes(f"Overlapping Allan deviation - {part.name}")
    for ax, a in zip(axes, NOISE_AXES):
        if _still(ax, figs, a):
            continue
        sc, unit = _unit(a)
        first = None
        for name, per in figs.items():
            color, style, label = SIGNAL_STYLE[name]
            n = per[a]
            if n.tau_s.size == 0:
                continue
            ax.loglog(n.tau_s, n.adev * sc, style, color=color, marker=".", ms=3, lw=1.0,
                      label=f"{label} (slope {n.adev_slope:+.2f})")
            first = first or n
        if first is not None:  # reference slopes through the estimate's first and last point
            tau, a0, a1 = first.tau_s, first.adev[0] * sc, first.adev[-1] * sc
            ax.loglog(tau, a0 * (tau / tau[0]) ** -0.5, ":", color="0.5", lw=0.9,
                      label="white noise: slope -1/2")
            ax.loglog(tau, a1 * (tau / tau[-1]) ** 0.5, "-.", color="0.5", lw=0.9,
                      label="random walk: slope +1/2")
        ax.set_xlabel("τ (s)")
        ax.set_ylabel(f"Allan deviation of {_label(a)} ({unit})")
        _plain_log(ax)
        ax.set_title(_label(a))
        ax.legend(loc="best", fontsize=7.5)
    fig.tight_layout()
    return fig


NOISE_PLOTS: tuple[tuple[str, Callable[..., Any]], ...] = (
    ("noise-psd", fig_noise_psd), ("noise-cumrms", fig_noise_cumrms),
    ("noise-allan", fig_noise_allan))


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

    def emit(fig: Any, stem: str) -> None:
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
            for prefix, plot in NOISE_PLOTS:
                emit(plot(part, figs), f"{prefix}-{part.name}")
    return written


__all__ = ["PLOTS", "write_all"]
