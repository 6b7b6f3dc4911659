"""The platen's response to what the setpoint commands, per axis, with no knowledge of the
paper (DESIGN.md section 7):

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
  part, the acceleration on the ramps, and with truth the cyclic decoding error.

SI units (m, rad, s); the columns are an experiment's (``reading.Channels.seg``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from positioner.datasets.segments import Segment

from . import noise as nz
from .metrics import (
    SAVGOL_WINDOW_S,
    StaircaseMetrics,
    TravelMetrics,
    VelocityMetrics,
    cyclic_error_rms,
    staircase_metrics,
    travel_metrics,
    velocity_metrics,
)
from .noise_stats import AxisNoise
from .reading import Columns
from .steps import (
    Ensemble,
    Spread,
    StepFigures,
    changes,
    each_figures,
    ensemble,
    size_groups,
    spread,
    step_figures,
    step_windows,
)
from .units import AXES

STAIR_SETTLE_FRACTION = 0.5  # a plateau is read from half its dwell on (past the settling)
SPREAD_FIGURES = ("rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error")


@dataclass(frozen=True)
class StepSet:
    """The steps of one axis and one size in one signal (``estimate`` or ``truth``)."""

    axis: str
    source: str
    ensemble: Ensemble
    figures: StepFigures  # of the ensemble's mean response
    each: tuple[StepFigures, ...]  # of each step alone
    scale: float = math.nan  # truth: the platen's step over the commanded one

    def spreads(self) -> dict[str, Spread]:
        """The spread of each of ``SPREAD_FIGURES`` over the steps one at a time."""
        return {name: spread(np.array([getattr(f, name) for f in self.each]))
                for name in SPREAD_FIGURES}


@dataclass(frozen=True)
class Staircase:
    """The plateaus of an axis whose steps repeat in one direction."""

    axis: str
    commanded: np.ndarray  # signed commanded steps
    step_times_s: np.ndarray  # from the experiment's first estimate sample
    dwell_s: float
    settle_s: float
    metrics: StaircaseMetrics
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


# -- steps and staircases -------------------------------------------------------------
def _dt(est: Columns) -> float:
    s = est["stamp_ns"]
    return float(np.median(np.diff(s))) * 1e-9 if s.size > 1 else 1e-3


def measure_steps(seg: Segment, est: Columns, sp: Columns,
                  truth: Columns | None) -> list[StepSet]:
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


def measure_staircase(est: Columns, sp: Columns, axis: str,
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
def measure_hold(seg: Segment, est: Columns, truth: Columns | None
                 ) -> dict[str, dict[str, AxisNoise]]:
    """Noise of every axis of the estimate, and with truth of the platen and the decoder's
    error, after the first ``nz.HOLD_SKIP_S``."""
    part = nz.Part(seg.name, "hold", seg.name, seg.t0_ns + int(nz.HOLD_SKIP_S * 1e9), seg.t1_ns)
    sig = nz.part_signals(est, truth, part)
    if not sig or sig["estimate"]["stamp_ns"].size < 10:
        return {}
    return nz.signals_noise(sig, AXES)


# -- moves ------------------------------------------------------------------------------
def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def is_ramp(ref: np.ndarray) -> bool:
    """Whether a reference moves on consecutive samples (a ramp, not only steps)."""
    c = changes(ref)
    return bool(c.size >= 2 and np.any(np.diff(c) == 1))


def _scan(est: Columns, sp: Columns, axis: str) -> tuple[float, float, float]:
    """(speed of the estimate, window s, commanded speed) over the constant-velocity part of
    the longest move of the reference; NaNs where there is none."""
    nan = (math.nan, math.nan, math.nan)
    ts = (sp["stamp_ns"] - sp["stamp_ns"][0]) * 1e-9
    if ts.size <= 3:
        return nan
    v = np.gradient(sp[axis], ts)
    runs = _runs(np.abs(v) > 1e-9)
    if not runs:
        return nan
    a, b = max(runs, key=lambda r: r[1] - r[0])
    vm_ref = float(np.median(v[a:b]))
    flat = np.zeros(v.size, dtype=bool)
    flat[a:b] = np.abs(v[a:b] - vm_ref) <= 0.01 * abs(vm_ref)
    if not flat.any():
        return nan
    c, d = max(_runs(flat), key=lambda r: r[1] - r[0])
    sel = (est["stamp_ns"] >= sp["stamp_ns"][c]) & (est["stamp_ns"] < sp["stamp_ns"][d - 1])
    if sel.sum() <= 10:
        return nan
    tt = (est["stamp_ns"][sel] - est["stamp_ns"][sel][0]) * 1e-9
    return abs(float(np.polyfit(tt, est[axis][sel], 1)[0])), float(tt[-1]), abs(vm_ref)


def _ramp_accel(te: np.ndarray, y: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(of the platen, of the reference) the profile's acceleration as the paper quotes it:
    the median |a| where the reference accelerates at more than half its peak
    (velocity_metrics' max_accel includes the transients at the corners of the profile)."""
    if te.size <= 8:
        return math.nan, math.nan
    dt = float(np.median(np.diff(te)))
    n = max(int(round(SAVGOL_WINDOW_S / dt)) | 1, 5)
    if n >= te.size:
        return math.nan, math.nan
    from scipy import signal  # here: importing scipy.signal costs ~1 s

    acc = signal.savgol_filter(y, n, 3, deriv=2, delta=dt)
    acc_ref = signal.savgol_filter(ref, n, 3, deriv=2, delta=dt)
    peak = float(np.abs(acc_ref).max())
    ramp = np.abs(acc_ref) > 0.5 * peak if peak > 0 else np.zeros(te.size, bool)
    if not ramp.any():
        return math.nan, math.nan
    return float(np.median(np.abs(acc[ramp]))), float(np.median(np.abs(acc_ref[ramp])))


def measure_motion(seg: Segment, est: Columns, sp: Columns,
                   truth: Columns | None, axis: str) -> Motion:
    te = (est["stamp_ns"] - seg.t0_ns) * 1e-9
    ref = np.interp(est["stamp_ns"], sp["stamp_ns"], sp[axis])
    vm = velocity_metrics(te, est[axis], ref) if te.size > 8 else None
    scan_speed, scan_window_s, scan_commanded = _scan(est, sp, axis)
    ramp_accel, ramp_accel_commanded = _ramp_accel(te, est[axis], ref)
    cyclic, cyclic_samples = math.nan, 0
    if truth is not None:
        ie, it = nz.align(est, truth)
        if ie.size >= 16:
            cyclic = cyclic_error_rms(est["stamp_ns"][ie] * 1e-9,
                                      est[axis][ie] - truth[axis][it])
            cyclic_samples = int(ie.size)
    return Motion(axis, travel_metrics(est[axis]), float(np.ptp(sp[axis])), vm,
                  scan_speed=scan_speed, scan_window_s=scan_window_s,
                  scan_commanded=scan_commanded, ramp_accel=ramp_accel,
                  ramp_accel_commanded=ramp_accel_commanded,
                  first_fast_s=vm.fast_windows_s[0] if vm is not None and vm.fast_windows_s
                  else (math.nan, math.nan),
                  cyclic_error_rms=cyclic, cyclic_samples=cyclic_samples)


__all__ = ["STAIR_SETTLE_FRACTION", "Motion", "Staircase", "StepSet", "is_ramp",
           "measure_hold", "measure_motion", "measure_staircase", "measure_steps"]
