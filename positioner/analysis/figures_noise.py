"""The noise figures of a hold (or of the longest flat part of the setpoint): per axis of x, y
and psi, the PSD, the rms below each frequency and the Allan deviation of each signal (the
estimate, the platen's truth, the decoder's error), the loop's crossover marked."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from positioner.figure_io import pyplot

from .figures_style import ERR, EST, TRUTH
from .noise import Part
from .noise_stats import AxisNoise
from .units import unit

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

# the crossover of the x/y loops (Section IV: 25.27 and 22.4 Hz), marked on the noise plots
CROSSOVER_HZ = 25.0
# a part's noise figures: signal -> axis -> figures (``noise.signals_noise``)
Figures = dict[str, dict[str, AxisNoise]]
NoisePlot = Callable[[Part, Figures], "Figure"]
NOISE_AXES = ("x", "y", "psi")
SIGNAL_STYLE = {"estimate": (EST, "-", "estimate"), "platen": (TRUTH, "--", "platen (truth)"),
                "decoder_error": (ERR, "-", "decoder error (estimate - truth)")}


def _noise_axes(title: str) -> tuple[Figure, list[Axes]]:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(NOISE_AXES), figsize=(5.0 * len(NOISE_AXES), 4.6))
    fig.suptitle(title)
    return fig, list(axes)


def _plain_log(ax: Axes, x: bool = True, y: bool = True) -> None:
    """Log axes labelled 0.01, 1, 100 (or 1e-06): plain text reads faster than 10^k and
    draws without mathtext; minor ticks unlabelled."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fmt = FuncFormatter(lambda v, _: f"{v:g}")
    for on, axis in ((x, ax.xaxis), (y, ax.yaxis)):
        if on:
            axis.set_major_formatter(fmt)
            axis.set_minor_formatter(NullFormatter())


def _still(ax: Axes, figs: Figures, a: str) -> bool:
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
    sc, u = unit(a)
    return sc, u.replace("u", "µ", 1)


def fig_noise_psd(part: Part, figs: Figures) -> Figure:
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


def fig_noise_cumrms(part: Part, figs: Figures) -> Figure:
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


def fig_noise_allan(part: Part, figs: Figures) -> Figure:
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


NOISE_PLOTS: tuple[tuple[str, NoisePlot], ...] = (
    ("noise-psd", fig_noise_psd), ("noise-cumrms", fig_noise_cumrms),
    ("noise-allan", fig_noise_allan))


__all__ = ["CROSSOVER_HZ", "NOISE_AXES", "NOISE_PLOTS", "fig_noise_allan", "fig_noise_cumrms",
           "fig_noise_psd"]
