"""Performance metrics on recorded signals (pure numpy/scipy; t in s, y in SI units).

Each metric measures a claim of Section V of Yu & Kim (2010) (the step response of Fig. 4 and
the position noise have their own modules, ``steps`` and ``noise``): resolution (10 um steps distinguishable), travel (220 mm x, 200 mm y, 18.6 deg
about z), velocity profile (Fig. 7: 0.3 m/s at 3.6 m/s^2, < 5 % overshoot at the step ends),
and, beyond the paper, loop latency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypedDict

import numpy as np
from numpy.typing import NDArray

# DESIGN.md section 7 ("cyclic decoding error ... at most 10 um rms"): the decoding error that
# repeats with the field's pitch. A scan at 8 mm/s crosses a pitch in 6.4 s, so even its 9th
# harmonic lies below 2 Hz; the error is low-passed at 100 Hz (sensor noise above it is not
# cyclic) and its mean removed (a constant offset is the platen frame's, not an error).
CYCLIC_LOWPASS_HZ = 100.0
# Savitzky-Golay window of the speed and acceleration of a move: wide enough to average the
# sensor noise, short against Fig. 7's 0.1 s moves
SAVGOL_WINDOW_S = 0.021


def cyclic_error_rms(t: np.ndarray, error: np.ndarray,
                     cutoff_hz: float = CYCLIC_LOWPASS_HZ) -> float:
    """RMS of a decoding error (estimate less truth) low-passed at ``cutoff_hz`` (2nd-order
    Butterworth, forward and backward) with its mean removed."""
    t, e = np.asarray(t, dtype=float), np.asarray(error, dtype=float)
    if e.size < 16:
        return math.nan
    fs = 1.0 / float(np.median(np.diff(t)))
    if cutoff_hz < 0.5 * fs:
        from scipy import signal  # here: importing scipy.signal costs ~1 s (a hold needs none)

        b, a = signal.butter(2, cutoff_hz / (0.5 * fs))
        e = signal.filtfilt(b, a, e)
    e = e - e.mean()
    return float(np.sqrt(np.mean(e * e)))


class StaircaseMetrics(TypedDict):
    """What ``staircase_metrics`` finds (SI units of the signal)."""

    levels: NDArray[np.float64]  # mean of each plateau
    sigmas: NDArray[np.float64]  # per plateau, ddof=1
    counts: NDArray[np.int64]  # samples per plateau
    step_sizes: NDArray[np.float64]  # signed differences of adjacent levels
    sigma: float  # pooled
    threshold: float  # 2*sqrt(2)*sigma
    separation: NDArray[np.float64]  # |step| / (sqrt(2)*sigma)
    distinguishable: bool
    significant: bool


def staircase_metrics(
    t: np.ndarray, y: np.ndarray, step_times: np.ndarray, dwell_s: float, settle_s: float
) -> StaircaseMetrics:
    """Plateau levels and whether adjacent plateaus of a staircase are distinguishable.

    Plateau 0 is the level before the first step, over ``[t_0 - dwell_s + settle_s, t_0)``;
    plateau ``k`` (after step ``k-1``) spans ``[t_k + settle_s, min(t_k + dwell_s, t_{k+1}))``.

    ``distinguishable`` (the resolution claim, Section V): every measured step exceeds
    ``2*sqrt(2)*sigma``, sigma being the pooled per-sample noise of the plateaus. The
    difference of one sample from each of two adjacent plateaus has standard deviation
    ``sqrt(2)*sigma``; a step of twice that keeps the levels' +-sqrt(2)*sigma bands apart, so
    a single reading on either side tells them apart at ~2 sigma (about 98 % one-sided for
    Gaussian noise). ``significant`` is the weaker, averaged criterion: every step exceeds 3x
    the standard error of the difference of the two plateau means.

    Returns a :class:`StaircaseMetrics`.
    """
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    steps = np.asarray(step_times, dtype=float)
    if steps.size == 0 or not 0 <= settle_s < dwell_s:
        raise ValueError("need at least one step time and 0 <= settle_s < dwell_s")
    starts = np.concatenate([[steps[0] - dwell_s], steps]) + settle_s
    ends = np.concatenate([[steps[0]], np.minimum(steps + dwell_s, np.append(steps[1:], np.inf))])
    levels, sigmas, counts = [], [], []
    for lo, hi in zip(starts, ends):
        sel = y[(t >= lo) & (t < hi)]
        if sel.size < 2:
            raise ValueError(f"plateau [{lo:.4g}, {hi:.4g}) s holds fewer than 2 samples")
        levels.append(sel.mean())
        sigmas.append(sel.std(ddof=1))
        counts.append(sel.size)
    lv, sg, n = np.array(levels), np.array(sigmas), np.array(counts)
    sigma = float(np.sqrt(np.sum((n - 1) * sg**2) / np.sum(n - 1)))
    sizes = np.diff(lv)
    stderr = np.sqrt(sg[:-1] ** 2 / n[:-1] + sg[1:] ** 2 / n[1:])
    threshold = 2.0 * math.sqrt(2.0) * sigma
    with np.errstate(divide="ignore"):
        separation = np.abs(sizes) / (math.sqrt(2.0) * sigma)
    return {
        "levels": lv,
        "sigmas": sg,
        "counts": n,
        "step_sizes": sizes,
        "sigma": sigma,
        "threshold": threshold,
        "separation": separation,
        "distinguishable": bool(np.all(np.abs(sizes) > threshold)),
        "significant": bool(np.all(np.abs(sizes) > 3.0 * stderr)),
    }


@dataclass(frozen=True)
class TravelMetrics:
    """Range covered by one axis: ``range = maximum - minimum`` (Fig. 6)."""

    range: float
    minimum: float
    maximum: float


def travel_metrics(y: np.ndarray) -> TravelMetrics:
    """Travel range of a recorded position (or angle) signal."""
    y = np.asarray(y, dtype=float)
    lo, hi = float(np.min(y)), float(np.max(y))
    return TravelMetrics(range=hi - lo, minimum=lo, maximum=hi)


@dataclass(frozen=True)
class VelocityMetrics:
    """Velocity profile figures (Fig. 7).

    max_speed / max_accel: largest |dy/dt| and |d2y/dt2| from Savitzky-Golay derivatives.
    overshoot_pct: per move of the reference, the largest excursion of y past the move's end
        value in the move's direction, from the end of the move to the start of the next
        (or the end of the record), in % of the move distance; 0 if none.
    fast_windows_s: per move, (first, last) time where the speed is >= 95 % of max_speed,
        searched from the move's start to the next move's start; (nan, nan) if never.
        Fig. 7 claims 0.3 m/s "between 0.2 s and 0.3 s" for its first move.
    """

    max_speed: float
    max_accel: float
    overshoot_pct: tuple[float, ...]
    fast_windows_s: tuple[tuple[float, float], ...]


def _moves(y_ref: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) sample index of each run where the reference changes."""
    d = np.abs(np.diff(y_ref))
    moving = d > 1e-12 * max(float(np.ptp(y_ref)), 1e-300)
    edges = np.diff(np.concatenate([[0], moving.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def velocity_metrics(
    t: np.ndarray, y: np.ndarray, y_ref: np.ndarray, window_s: float = SAVGOL_WINDOW_S,
    polyorder: int = 3
) -> VelocityMetrics:
    """Speed, acceleration, end-of-move overshoot and fast window of ``y`` against the
    reference ``y_ref`` (same times). ``window_s`` is the Savitzky-Golay window (odd samples,
    at least ``polyorder + 2``): wide enough to average the noise, short against the moves."""
    t, y, y_ref = (np.asarray(a, dtype=float) for a in (t, y, y_ref))
    dt = float(np.median(np.diff(t)))
    n = max(int(round(window_s / dt)) | 1, polyorder + 2 | 1)
    from scipy import signal  # here: importing scipy.signal costs ~1 s (a hold needs none)

    vel = signal.savgol_filter(y, n, polyorder, deriv=1, delta=dt)
    acc = signal.savgol_filter(y, n, polyorder, deriv=2, delta=dt)
    speed = np.abs(vel)
    fast = speed >= 0.95 * speed.max()
    overshoot, windows = [], []
    moves = _moves(y_ref)
    for j, (first, last) in enumerate(moves):
        distance = y_ref[last] - y_ref[first]
        stop = moves[j + 1][0] if j + 1 < len(moves) else y.size - 1
        past = (y[last : stop + 1] - y_ref[last]) * math.copysign(1.0, distance)
        overshoot.append(max(0.0, float(past.max())) / abs(distance) * 100.0)
        hits = first + np.flatnonzero(fast[first : stop + 1])
        windows.append((float(t[hits[0]]), float(t[hits[-1]])) if hits.size else (math.nan,) * 2)
    return VelocityMetrics(
        max_speed=float(speed.max()),
        max_accel=float(np.abs(acc).max()),
        overshoot_pct=tuple(overshoot),
        fast_windows_s=tuple(windows),
    )


@dataclass(frozen=True)
class LatencyPercentiles:
    """Latency distribution in seconds (inputs are integer nanoseconds)."""

    p50_s: float
    p99_s: float
    p999_s: float
    max_s: float
    count: int


def latency_percentiles(ns: np.ndarray) -> LatencyPercentiles:
    """p50, p99, p99.9 and max of latencies given in nanoseconds (linear interpolation)."""
    x = np.asarray(ns, dtype=float) * 1e-9
    if x.size == 0:
        raise ValueError("no latency samples")
    p50, p99, p999 = np.percentile(x, [50.0, 99.0, 99.9])
    return LatencyPercentiles(float(p50), float(p99), float(p999), float(x.max()), int(x.size))
