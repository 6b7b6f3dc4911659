"""A study's figures (PNG): the CDF of the cyclic decoding error over the drawn rigs, and the
overshoot against each swept parameter."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd  # type: ignore[import-untyped]  # (no pandas-stubs among the dependencies)

from positioner.analysis.figures_style import STYLE
from positioner.figure_io import pyplot, save_png


def _groups(frame: pd.DataFrame, by: Sequence[str]) -> list[tuple[str, pd.DataFrame]]:
    if not by:
        return [("", frame)]
    out = []
    for key, part in frame.groupby(list(by), sort=True):
        key = key if isinstance(key, tuple) else (key,)
        out.append((", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
                              for k, v in zip(by, key)), part))
    return out


def cdf_cyclic(frame: pd.DataFrame, out: Path, by: Sequence[str] = ()) -> Path | None:
    """Empirical CDF of the cyclic error in x and y after the fit, one curve per group of the
    swept parameters, the 95th percentile marked (None: no run measured it)."""
    cols = [("cyclic_x_um_truth", "x"), ("cyclic_y_um_truth", "y")]
    if not any(c in frame and np.isfinite(frame[c].to_numpy(dtype=float)).any()
               for c, _ in cols):
        return None
    plt = pyplot()
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True)
        for ax, (col, axis) in zip(axes, cols):
            for label, part in _groups(frame, by):
                v = np.sort(part[col].to_numpy(dtype=float))
                v = v[np.isfinite(v)]
                if not v.size:
                    continue
                p = np.arange(0, v.size + 1) / v.size  # from 0 below the smallest
                p95 = float(np.percentile(v, 95))
                line, = ax.step(np.concatenate([v[:1], v]), p, where="post",
                                label=f"{label + ': ' if label else ''}p95 {p95:.2f} um "
                                      f"({v.size} rigs)")
                ax.axvline(p95, color=line.get_color(), linestyle=":", linewidth=0.8)
            ax.axhline(0.95, color="0.5", linewidth=0.6)
            ax.set_xlabel(f"cyclic decoding error in {axis}, um rms")
            ax.set_title(f"{axis}: decoded less true, over the calibration scan")
            ax.legend(loc="lower right")
        axes[0].set_ylabel("fraction of runs")
        fig.suptitle("Cyclic error after the reference-free calibration (against truth: "
                     "simulation only)")
        fig.tight_layout()
        path = save_png(fig, out)
        plt.close(fig)
    return path


def overshoot_against(frame: pd.DataFrame, param: str, out: Path) -> Path | None:
    """Overshoot of the estimate (each run a point; the median and the 5-95 % range per
    value) against one swept parameter (None: no run measured an overshoot)."""
    if "overshoot_pct" not in frame or param not in frame:
        return None
    part = frame[np.isfinite(frame["overshoot_pct"].to_numpy(dtype=float))]
    if not len(part):
        return None
    plt = pyplot()
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        x = part[param].to_numpy(dtype=float)
        y = part["overshoot_pct"].to_numpy(dtype=float)
        ax.plot(x, y, "o", color="C0", alpha=0.45, markersize=4, label="each run (estimate)")
        if "overshoot_pct_truth" in part:
            yt = part["overshoot_pct_truth"].to_numpy(dtype=float)
            ax.plot(x, yt, "x", color="C1", alpha=0.45, markersize=4,
                    label="each run, platen (truth: simulation only)")
        values = np.unique(x)
        if param != "stage_seed" and values.size <= 30:  # the rigs are a population
            med = [float(np.median(y[x == v])) for v in values]
            lo = [float(np.percentile(y[x == v], 5)) for v in values]
            hi = [float(np.percentile(y[x == v], 95)) for v in values]
            ax.plot(values, med, "-", color="k", label="median (estimate)")
            ax.fill_between(values, lo, hi, color="0.6", alpha=0.3, label="5-95 % (estimate)")
        ax.axhline(20.0, color="0.4", linestyle="--", linewidth=0.8,
                   label="Section V: about 20 %")
        ax.set_xlabel(param.replace("_", " "))
        ax.set_ylabel("overshoot, %")
        ax.set_title(f"Step overshoot against {param.replace('_', ' ')}")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = save_png(fig, out)
        plt.close(fig)
    return path
