"""The paper's figures from a recording's experiments, after Yu & Kim (2010): Fig. 4 (the
ensemble of the repeated steps), Fig. 5 (the psi staircases), Fig. 6(a) (the rotation),
Fig. 6(b) (the travel), Fig. 7 (the velocity profile) and the 10 um staircase of Section V's
resolution. Each plotter takes an experiment's columns and returns a figure (None when the
experiment has nothing to draw); ``PLOTS`` maps an experiment's ``figures`` key to one."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from scipy import signal

from positioner.datasets.segments import Segment
from positioner.figure_io import pyplot

from .figures_style import ERR, EST, SP, TRUTH
from .metrics import SAVGOL_WINDOW_S
from .noise import decoder_error
from .reading import Columns
from .steps import Ensemble, ensemble, jumps, step_figures, step_windows
from .units import AXES, LINEAR

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

# an experiment's figure: (experiment, estimate, setpoint, truth) -> the figure, or None
Plot = Callable[[Segment, Columns, Columns, "Columns | None"], "Figure | None"]


def _t(d: Columns, t0_ns: int) -> np.ndarray:
    return (np.asarray(d["stamp_ns"]) - t0_ns) * 1e-9


def _moving_axis(sp: Columns, axes: tuple[str, ...]) -> str:
    # the axis the setpoint moves most; 1 mrad counts as 50 um
    return max(axes, key=lambda a: float(np.ptp(sp[a])) * (1.0 if a in LINEAR else 0.05))


def _velocity(t: np.ndarray, y: np.ndarray, window_s: float = SAVGOL_WINDOW_S) -> np.ndarray:
    """Savitzky-Golay derivative (3rd order) over ``window_s``, as ``metrics.velocity_metrics``."""
    if t.size < 7:
        return np.gradient(y, t) if t.size > 1 else np.zeros_like(y)
    dt = float(np.median(np.diff(t)))
    n = min(max(int(round(window_s / dt)) | 1, 5), t.size - (1 - t.size % 2))
    return np.asarray(signal.savgol_filter(y, n, 3, deriv=1, delta=dt))


# -- Fig. 4: step responses -------------------------------------------------------------
def _overlay(d: Columns, axis: str, step_ns: np.ndarray, sizes: np.ndarray,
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


def fig_step(seg: Segment, est: Columns, sp: Columns,
             truth: Columns | None) -> Figure | None:
    plt = pyplot()
    axis = _moving_axis(sp, ("x", "y", "z"))
    w = step_windows(sp, axis, AXES, seg.t0_ns, seg.t1_ns)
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
def _series(ax: Axes, seg: Segment, est: Columns, sp: Columns,
            truth: Columns | None, axis: str, scale: float,
            sel: tuple[float, float] | None = None) -> None:
    for d, style, color, label, lw in ((est, "-", EST, "estimate", 0.8),
                                       (truth, "--", TRUTH, "truth", 0.9),
                                       (sp, "-", SP, "setpoint", 1.1)):
        if d is None:
            continue
        t = _t(d, seg.t0_ns)
        keep = np.ones(t.size, bool) if sel is None else (t >= sel[0]) & (t <= sel[1])
        ax.plot(t[keep], d[axis][keep] * scale, style, color=color, lw=lw, label=label)


def fig_psi_staircase(seg: Segment, est: Columns, sp: Columns,
                      truth: Columns | None) -> Figure | None:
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


def fig_resolution(seg: Segment, est: Columns, sp: Columns,
                   truth: Columns | None) -> Figure | None:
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
def _errors(ax: Axes, seg: Segment, est: Columns, sp: Columns,
            truth: Columns | None, axis: str, scale: float, unit: str) -> None:
    ref = np.interp(est["stamp_ns"], sp["stamp_ns"], sp[axis])
    t = _t(est, seg.t0_ns)
    if truth is not None:  # behind: it is the smaller of the two on a move
        err = decoder_error(est, truth, (axis,))
        ax.plot(_t(err, seg.t0_ns), err[axis] * scale, color=ERR, lw=0.6, alpha=0.8,
                label="estimate - truth (decoder error)")
    ax.plot(t, (est[axis] - ref) * scale, color=EST, lw=0.6, alpha=0.8,
            label="estimate - setpoint")
    ax.set_ylabel(f"error ({unit})")
    ax.legend(loc="upper right", ncol=2)


def _large_motion(seg: Segment, est: Columns, sp: Columns,
                  truth: Columns | None, axis: str, title: str,
                  speed: bool) -> Figure:
    plt = pyplot()
    angle = axis not in LINEAR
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
        err.append(decoder_error(est, truth, (axis,))[axis])
    lim = max(float(np.percentile(np.abs(e), 99.9)) for e in err) * err_scale
    if math.isfinite(lim) and lim > 0:
        axes[-1].set_ylim(-1.6 * lim, 1.6 * lim)
    axes[-1].set_xlabel("time in the experiment (s)")
    fig.suptitle(f"{title} - {seg.name}")
    fig.tight_layout()
    return fig


def fig_rotation(seg: Segment, est: Columns, sp: Columns,
                 truth: Columns | None) -> Figure | None:
    rng = math.degrees(float(np.ptp(est["psi"])))
    return _large_motion(seg, est, sp, truth, "psi",
                         f"Fig. 6(a): {rng:.1f}° rotation about z", speed=False)


def fig_travel(seg: Segment, est: Columns, sp: Columns,
               truth: Columns | None) -> Figure | None:
    axis = _moving_axis(sp, ("x", "y"))
    rng = float(np.ptp(est[axis])) * 1e3
    label = "Fig. 6(b)" if axis == "x" else "Section V (as Fig. 6(b))"
    return _large_motion(seg, est, sp, truth, axis,
                         f"{label}: {rng:.0f} mm travel in {axis}", speed=True)


def fig_velocity(seg: Segment, est: Columns, sp: Columns,
                 truth: Columns | None) -> Figure | None:
    axis = _moving_axis(sp, ("x", "y"))
    t = _t(est, seg.t0_ns)
    vmax = float(np.max(np.abs(_velocity(t, est[axis]))))
    return _large_motion(seg, est, sp, truth, axis,
                         f"Fig. 7: position profile in {axis} (max {vmax:.2f} m/s)",
                         speed=True)


# figure key of an experiment -> (file prefix, plotter)
PLOTS: dict[str, tuple[str, Plot]] = {
    "step": ("fig4", fig_step),
    "psi_staircase": ("fig5", fig_psi_staircase),
    "rotation": ("fig6a", fig_rotation),
    "travel": ("fig6b", fig_travel),
    "velocity": ("fig7", fig_velocity),
    "resolution": ("sec5-resolution", fig_resolution),
}


__all__ = ["PLOTS", "Plot", "fig_psi_staircase", "fig_resolution", "fig_rotation", "fig_step",
           "fig_travel", "fig_velocity"]
