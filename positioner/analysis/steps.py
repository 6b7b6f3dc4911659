"""Step responses: where the steps of a setpoint are, their averaged response, and its figures.

Section V of Yu & Kim (2010), Fig. 4: "The results demonstrate a rise time of less than 25 ms,
a maximum overshoot of about 20%, and a settling time of less than 220 ms without any
steady-state errors in the x- and y-axes." This module measures those four figures, once:

- a *step* is an isolated change of the reference between two samples (a ramp changes on
  consecutive samples and is a move, not a step);
- the steps of one axis and one size are averaged, sign-normalised, into an *ensemble*
  (the mean of ``(y - y_before) / step``), which averages the sensor noise down by the square
  root of their number; the same figures of each step alone give the spread;
- the figures (``step_figures``) of a normalised response ``r`` (0 before, 1 at the target):
  rise time from the first 10 % to the first 90 % crossing (linear interpolation) of a
  3-sample centred average; overshoot from a least-squares parabola over +-6 ms around the
  peak of a 9-sample average, searched within 100 ms of the 90 % crossing (the maximum of the
  raw samples is biased upward by the noise); settling time, the last entry into a band of
  max(2 %, 3 sigma) around the target on the 9-sample average (sigma: that average's noise
  on the pre-step plateau and the tail); steady-state error, the mean of the last 30 % of the
  window less the setpoint, signed positive beyond it in the step's direction, in the axis
  unit (without the setpoint: less the pre-step level plus the step).

For a noise-free response (sigma = 0) the band is the classical 2 %, and the figures are the
textbook ones up to the averaging's smoothing (tests/unit/analysis/test_steps.py holds them against the
closed form of a second-order step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PRE_STEP_S = 0.100  # pre-step plateau used for y_before and its noise
PEAK_FIT_HALF_S = 0.006  # quadratic fit of the peak over +-6 ms
PEAK_SEARCH_S = 0.100  # the peak is searched within 100 ms of the 90 % crossing
TAIL_FRACTION = 0.30  # steady state: the last 30 % of the window
BAND_MIN = 0.02  # the 2 % settling band
SIZE_RTOL = 0.05  # steps whose sizes differ by less than 5 % are one group


def first_crossing(t: np.ndarray, r: np.ndarray, level: float) -> float:
    """Time of the first sample-interpolated crossing of ``r`` upward through ``level``."""
    above = np.flatnonzero(r >= level)
    if above.size == 0:
        return math.nan
    i = int(above[0])
    if i == 0:
        return float(t[0])
    r0, r1 = r[i - 1], r[i]
    return float(t[i - 1] + (level - r0) / (r1 - r0) * (t[i] - t[i - 1]))


def settling_time(t: np.ndarray, r: np.ndarray, band: float, t_step: float = 0.0) -> float:
    """When the normalised response r (target 1) enters ``band`` for the last time, from
    ``t_step``: 0 if it never leaves, NaN if it is outside at the last sample."""
    err = np.abs(r - 1.0) - band
    outside = np.flatnonzero(err > 0)
    if outside.size == 0:
        return 0.0
    i = int(outside[-1])
    if i == r.size - 1:
        return math.nan
    e0, e1 = err[i], err[i + 1]  # e0 > 0 >= e1: interpolate where the error enters the band
    return float(t[i] + e0 / (e0 - e1) * (t[i + 1] - t[i]) - t_step)


def moving_average(r: np.ndarray, n: int = 3) -> np.ndarray:
    """Centred n-sample moving average; the ends average what is there."""
    k = np.ones(n)
    return np.asarray(np.convolve(r, k, "same") / np.convolve(np.ones_like(r), k, "same"))


def changes(ref: np.ndarray) -> np.ndarray:
    """Indices k where the reference changes between samples k-1 and k."""
    ref = np.asarray(ref, dtype=float)
    if ref.size < 2:
        return np.zeros(0, dtype=np.int64)
    scale = max(float(np.max(np.abs(ref))), 1e-12)
    return np.flatnonzero(np.abs(np.diff(ref)) > 1e-9 * scale) + 1


def jumps(ref: np.ndarray) -> np.ndarray:
    """Indices k of the *steps* of a reference: changes at k with none at k-1 or k+1 (a ramp
    changes on consecutive samples)."""
    c = changes(ref)
    if c.size == 0:
        return c
    isolated = np.ones(c.size, dtype=bool)
    isolated[1:] &= np.diff(c) > 1
    isolated[:-1] &= np.diff(c) > 1
    return c[isolated]


@dataclass(frozen=True)
class StepWindows:
    """The steps of one axis of a setpoint: their stamps, signed sizes, and each one's
    observation window (from the previous change of the reference in any axis to just before
    the next one, within the experiment)."""

    step_ns: np.ndarray
    sizes: np.ndarray
    starts_ns: np.ndarray
    ends_ns: np.ndarray
    targets: np.ndarray  # the setpoint after each step


def step_windows(sp: dict[str, np.ndarray], axis: str, axes: tuple[str, ...],
                 t0_ns: int, t1_ns: int) -> StepWindows:
    """The steps of ``axis`` in a setpoint channel (columns ``stamp_ns`` and ``axes``) of an
    experiment running from ``t0_ns`` to ``t1_ns``."""
    stamps = np.asarray(sp["stamp_ns"])
    j = jumps(sp[axis])
    every = np.unique(np.concatenate([changes(sp[a]) for a in axes]))
    at = stamps[every]
    nxt = np.searchsorted(at, stamps[j], side="right")
    # without a next change the window runs to the experiment's end, or one sample period
    # past the last sample (the last sample is inside the window)
    period = int(np.median(np.diff(stamps))) if stamps.size > 1 else 1
    ends = np.where(nxt < every.size, at[np.minimum(nxt, max(every.size - 1, 0))],
                    min(int(t1_ns), int(stamps[-1]) + period)) if j.size \
        else np.zeros(0, np.int64)
    prv = np.searchsorted(at, stamps[j], side="left") - 1
    starts = np.where(prv >= 0, at[np.maximum(prv, 0)],
                      max(int(t0_ns), int(stamps[0]))) if j.size else np.zeros(0, np.int64)
    return StepWindows(stamps[j], sp[axis][j] - sp[axis][j - 1], starts, ends, sp[axis][j])


def size_groups(sizes: np.ndarray) -> list[np.ndarray]:
    """Index sets of steps of about one |size| (within 5 %), largest first."""
    mags = np.abs(np.asarray(sizes, dtype=float))
    groups: list[np.ndarray] = []
    left = np.arange(mags.size)
    while left.size:
        ref = mags[left].max()
        sel = np.abs(mags[left] - ref) <= SIZE_RTOL * ref
        groups.append(left[sel])
        left = left[~sel]
    return groups


@dataclass(frozen=True)
class Ensemble:
    """Sign-normalised mean response of several steps of one axis.

    t: time from the step (s), negative over the pre-step plateau; r: mean of
    (y - y_before)/step over the steps (``each`` holds them one by one); size: mean |step|,
    in the axis unit; sizes: the signed steps averaged.
    """

    t: np.ndarray
    r: np.ndarray
    n_steps: int
    size: float
    sizes: np.ndarray
    each: np.ndarray | None = None
    errors: np.ndarray | None = None  # per step: tail mean less the setpoint, sign-normalised

    def scaled(self, scale: float) -> Ensemble:
        """The same steps judged against ``scale`` as their final level (the size times it);
        the errors against the setpoint no longer apply."""
        each = None if self.each is None else self.each / scale
        return Ensemble(self.t, self.r / scale, self.n_steps, self.size * scale, self.sizes,
                        each)


def ensemble(stamp_ns: np.ndarray, y: np.ndarray, step_ns: np.ndarray, steps: np.ndarray,
             ends_ns: np.ndarray, pre_ns: np.ndarray, dt: float,
             targets: np.ndarray | None = None) -> Ensemble | None:
    """Average the steps commanded at ``step_ns`` (signed sizes ``steps``), each observed from
    ``pre_ns`` before it to just before ``ends_ns`` (the next change, or the segment end), on a
    common grid of period ``dt``. Steps whose window is shorter than half the longest are
    dropped (the last step of a truncated recording). With ``targets`` (the setpoint after
    each step) each step's steady-state error is its tail's mean less its target, signed
    positive beyond the target in the step's direction."""
    if step_ns.size == 0:
        return None
    t_s = (stamp_ns - stamp_ns[0]) * 1e-9
    avail = (ends_ns - step_ns) * 1e-9
    keep = avail >= 0.5 * avail.max()
    if not keep.any():
        return None
    post = float(avail[keep].min())
    pre = float(min(PRE_STEP_S, (pre_ns[keep] * 1e-9).min()))
    n_pre, n_post = int(math.floor(pre / dt + 1e-9)), int(math.floor(post / dt + 1e-9))
    if n_pre < 3 or n_post < 10:
        return None
    grid = np.arange(-n_pre, n_post) * dt
    n_tail = max(1, int(round(TAIL_FRACTION * n_post)))
    tg = np.full(step_ns.size, np.nan) if targets is None else np.asarray(targets, float)
    rs, used, errs = [], [], []
    for s_ns, size, target in zip(step_ns[keep], steps[keep], tg[keep]):
        ts = (s_ns - stamp_ns[0]) * 1e-9 + grid
        if ts[0] < t_s[0] - dt / 2 or ts[-1] > t_s[-1] + dt / 2:
            continue
        yy = np.interp(ts, t_s, y)
        before = float(np.mean(yy[:n_pre]))
        rs.append((yy - before) / size)
        used.append(size)
        errs.append((float(np.mean(yy[-n_tail:])) - target) * math.copysign(1.0, size))
    if not rs:
        return None
    each = np.array(rs)
    return Ensemble(grid, each.mean(axis=0), len(rs), float(np.mean(np.abs(used))),
                    np.array(used), each, None if targets is None else np.array(errs))


@dataclass(frozen=True)
class StepFigures:
    """The figures of one (averaged) normalised step response; times from the step."""

    rise_time_s: float
    overshoot_pct: float
    peak_time_s: float
    settling_time_s: float
    band: float  # settling band, fraction of the step
    plateau_sigma: float  # of the 9-sample average, fraction of the step
    steady_state_error: float  # axis unit, mean of the tail minus target
    n_steps: int
    settling_time_raw_s: float = math.nan  # the same band on the unsmoothed mean response


def response_figures(t_all: np.ndarray, r_all: np.ndarray, size: float, n_steps: int = 1,
                     error: float | None = None) -> StepFigures:
    """Rise, overshoot, settling and steady-state error of a normalised step response
    ``r_all`` on the uniform grid ``t_all`` (s from the step; negative before it; at least
    three samples on each side). Definitions in the module docstring."""
    post = t_all >= 0
    t, r = t_all[post], r_all[post]
    dt = float(t_all[1] - t_all[0])
    smooth = moving_average(r_all, 3)[post]
    t10, t90 = first_crossing(t, smooth, 0.1), first_crossing(t, smooth, 0.9)
    rise = t90 - t10
    overshoot, t_peak = math.nan, math.nan
    if math.isfinite(t90):
        search = (t >= t90) & (t <= t90 + PEAK_SEARCH_S)
        if search.any():
            wide = moving_average(r_all, 9)[post]
            k = int(np.flatnonzero(search)[np.argmax(wide[search])])
            h = max(2, int(round(PEAK_FIT_HALF_S / dt)))
            lo, hi = max(0, k - h), min(r.size, k + h + 1)
            tt = t[lo:hi] - t[k]
            a, b, c = np.polyfit(tt, r[lo:hi], 2)
            if a < 0 and tt[0] <= -b / (2 * a) <= tt[-1]:
                tv = -b / (2 * a)
                peak = c - b * b / (4 * a)
            else:  # no interior maximum: the fit's largest value in the window
                vals = np.polyval([a, b, c], tt)
                tv, peak = float(tt[np.argmax(vals)]), float(vals.max())
            overshoot = max(0.0, peak - 1.0) * 100.0
            t_peak = float(t[k] + tv)
    # Without the 9-sample smoothing a 3-sigma band is crossed by noise alone about once in
    # 370 samples and one stray sample would set the settling time; 9 ms is short against the
    # 220 ms criterion. Sigma: the larger of the pre-step plateau's and the tail's (the
    # platen's slow wander shows only over the longer tail).
    smooth9 = moving_average(r_all, 9)
    pre = smooth9[t_all < 0][4:]  # drop the average's edge
    n_tail = max(1, int(round(TAIL_FRACTION * r.size)))
    tail = smooth9[post][-n_tail:-4] if n_tail > 8 else smooth9[post][-n_tail:]
    sigma = max(float(np.std(pre, ddof=1)) if pre.size > 1 else 0.0,
                float(np.std(tail, ddof=1)) if tail.size > 1 else 0.0)
    band = max(BAND_MIN, 3.0 * sigma)
    settle = settling_time(t[:-4], smooth9[post][:-4], band)
    settle_raw = settling_time(t, r, band)
    sse = (float(np.mean(r[-n_tail:])) - 1.0) * size if error is None else error
    return StepFigures(rise, overshoot, t_peak, settle, band, sigma, sse, n_steps, settle_raw)


def step_figures(e: Ensemble) -> StepFigures:
    """The figures of an ensemble's mean response; its steady-state error, where the targets
    are known, is the mean of the steps' errors against the setpoint."""
    err = None if e.errors is None else float(np.mean(e.errors))
    return response_figures(e.t, e.r, e.size, e.n_steps, err)


@dataclass(frozen=True)
class Spread:
    """A figure over the steps taken one at a time: mean, standard deviation (ddof=1; NaN for
    one step), min, max, over the steps where it is finite (``n``)."""

    mean: float
    std: float
    minimum: float
    maximum: float
    n: int


def spread(values: np.ndarray) -> Spread:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return Spread(math.nan, math.nan, math.nan, math.nan, 0)
    return Spread(float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else math.nan,
                  float(v.min()), float(v.max()), int(v.size))


def each_figures(e: Ensemble) -> list[StepFigures]:
    """The figures of every step of an ensemble, one at a time (their spread is the
    repeatability; each is noisier than the mean by about sqrt(n_steps))."""
    if e.each is None:
        return []
    errs = [None] * len(e.sizes) if e.errors is None else [float(v) for v in e.errors]
    return [response_figures(e.t, r, abs(float(s)), 1, err)
            for r, s, err in zip(e.each, e.sizes, errs)]


__all__ = ["Ensemble", "Spread", "StepFigures", "StepWindows", "changes", "each_figures",
           "ensemble", "first_crossing", "jumps", "moving_average", "response_figures",
           "settling_time", "size_groups", "spread", "step_figures", "step_windows"]
