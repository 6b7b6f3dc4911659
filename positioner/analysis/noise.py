"""Position noise per axis: rms, spectrum, where the variance lies, and drift.

Section V of Yu & Kim (2010): "the position noise is 6 um rms in both the x- and y-axes. The
position noise is mainly caused by the Hall-effect sensors' electronics and the unsteady
airflow through the aerostatic bearings." One rms does not say which; the spectrum does.
Sensor noise the loop does not follow is white in the decoder's error and lies mostly above
the crossover (about 25 Hz, Section IV); the platen's own motion (sensor noise fed back, and
the bearings' disturbance) lies below it; drift shows in the Allan deviation at long tau.

The functions on arrays are pure (SI units in, SI units out). ``noise_report`` reads a
recording, picks its holds (experiments with the ``noise`` figure) or the flat parts of the
setpoint, and returns a JSON-able dict in um / urad (the report is an edge, STYLE.md habit 4).

Conventions, once:
- rms and peak-to-peak are taken about a least-squares line against time (``trend="linear"``,
  as the paper table does) or about the mean (``trend="mean"``).
- The PSD is one-sided (unit**2/Hz), Welch's method, Hann window, linear detrend per segment.
  Its rectangle sum ``sum(psd) * df`` is the variance (Parseval for the windowed periodogram,
  which scipy normalises to the window's energy), so ``cumulative_rms`` is
  ``sqrt(cumsum(psd) * df)`` and its last value is the rms of the detrended record.
- The Allan deviation is the overlapping one (IEEE Std 952-1997, Annex C; Riley, NIST
  SP 1065, eq. 11 on the running sum): the rms difference of adjacent tau-long averages over
  sqrt(2).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, find_rig, segments, slice_channel

SCHEMA = "positioner.noise/1"
AXES = ("x", "y", "z", "theta", "phi", "psi")
LINEAR = ("x", "y", "z")
# bands of the report, Hz: below the air bearings' slow wander, up to the loop's crossover
# (25.27 / 22.4 Hz, Section IV), up to 100 Hz, and the rest up to Nyquist (500 Hz at 1 kHz)
BANDS_HZ: tuple[tuple[float, float], ...] = ((0.0, 1.0), (1.0, 10.0), (10.0, 100.0),
                                             (100.0, math.inf))
NPERSEG = 1024  # shortest Welch segment: 1.02 s at 1 kHz, 0.98 Hz resolution
HOLD_SKIP_S = 0.2  # as the paper table: the first 200 ms of a hold may still carry a transient
FLAT_MIN_SAMPLES = 500  # a flat part shorter than 0.5 s at 1 kHz says little about < 2 Hz
FLAT_SETTLE_S = 0.3  # past the settling time (< 220 ms, Section V) after a setpoint change
FLAT_ATOL = 1e-12  # m or rad: a setpoint that moves less than this between samples is flat


# -- pure functions on arrays -------------------------------------------------------------
def detrend(y: np.ndarray, t: np.ndarray | None = None, trend: str = "linear") -> np.ndarray:
    """``y`` less its least-squares line against ``t`` (or the sample index), or its mean."""
    y = np.asarray(y, dtype=float)
    if trend == "mean":
        return y - y.mean()
    if trend != "linear":
        raise ValueError(f"trend must be 'linear' or 'mean', not {trend!r}")
    if y.size < 2:
        return y - y.mean()
    x = np.arange(y.size, dtype=float) if t is None else np.asarray(t, dtype=float)
    x = x - x.mean()  # conditioning: stamps in s since the run began
    return y - y.mean() - line_slope(x, y) * x


def line_slope(x: np.ndarray, y: np.ndarray) -> float:
    """Slope of the least-squares line of ``y`` against ``x`` (closed form; 0 if x is
    constant)."""
    xc = np.asarray(x, dtype=float) - float(np.mean(x))
    sxx = float(np.sum(xc * xc))  # sums, not BLAS dot: no thread start-up on a busy machine
    return float(np.sum(xc * np.asarray(y, dtype=float))) / sxx if sxx > 0 else 0.0


def rms_pp(y: np.ndarray, t: np.ndarray | None = None, trend: str = "linear"
           ) -> tuple[float, float]:
    """(rms, peak-to-peak) of ``y`` about its trend; rms is the population rms (divide by N),
    the paper's "6 um rms"."""
    r = detrend(y, t, trend)
    if r.size == 0:
        return math.nan, math.nan
    return float(np.sqrt(np.mean(r * r))), float(np.ptp(r))


def welch_segment(n: int) -> int:
    """Welch segment length for ``n`` samples: at least ``NPERSEG``, else an eighth of the
    record (a power of two), so that a long record resolves its low frequencies; never more
    than ``n``. Content below about 1/segment is removed by the per-segment detrend: the
    Allan deviation shows it."""
    return min(n, max(NPERSEG, 2 ** int(math.log2(max(n, 1) / 8)) if n >= 8 else 1))


def psd(y: np.ndarray, fs: float, nperseg: int | None = None
        ) -> tuple[np.ndarray, np.ndarray]:
    """One-sided PSD (unit**2/Hz) by Welch's method: periodic Hann window, half overlap,
    linear detrend per segment, density scaling; ``nperseg`` default ``welch_segment``.
    Returns (f in Hz, psd): the estimate of ``scipy.signal.welch`` with those settings
    (tests/unit/test_noise.py holds them equal), in numpy alone, because importing
    scipy.signal costs more than the whole analysis of a hold."""
    y = np.asarray(y, dtype=float)
    seg = welch_segment(y.size) if nperseg is None else min(y.size, nperseg)
    step = seg - seg // 2
    count = (y.size - seg) // step + 1
    frames = np.lib.stride_tricks.sliding_window_view(y, seg)[::step][:count]
    x = np.arange(seg, dtype=float) - (seg - 1) / 2.0  # centred: the line's slope and mean
    slope = (frames * x).sum(axis=1) / float(np.sum(x * x))
    frames = frames - frames.mean(axis=1, keepdims=True) - slope[:, None] * x
    win = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(seg) / seg)
    spec = np.abs(np.fft.rfft(frames * win, axis=1)) ** 2
    p = spec.mean(axis=0) / (fs * float(win @ win))
    p[1:seg // 2 + (seg % 2)] *= 2.0  # one-sided: all but DC and (even seg) Nyquist
    return np.fft.rfftfreq(seg, 1.0 / fs), p


def cumulative_rms(f: np.ndarray, p: np.ndarray) -> np.ndarray:
    """sqrt of the PSD summed from 0 Hz up to each bin (rectangle rule, bin width ``df``):
    the rms of the part of the signal below each frequency."""
    f, p = np.asarray(f, dtype=float), np.asarray(p, dtype=float)
    df = float(f[1] - f[0]) if f.size > 1 else 0.0
    return np.sqrt(np.cumsum(p) * df)


def variance_frequency(f: np.ndarray, p: np.ndarray, fraction: float) -> float:
    """The frequency below which ``fraction`` of the variance lies (linear interpolation of
    the cumulative variance between bin centres); NaN for a zero spectrum."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must lie in (0, 1], not {fraction}")
    cum = cumulative_rms(f, p) ** 2
    if cum.size == 0 or cum[-1] <= 0:
        return math.nan
    target = fraction * cum[-1]
    k = int(np.searchsorted(cum, target))
    if k == 0:
        return float(f[0])
    c0, c1 = cum[k - 1], cum[k]
    return float(f[k - 1] + (target - c0) / (c1 - c0) * (f[k] - f[k - 1]))


def band_rms(f: np.ndarray, p: np.ndarray,
             bands: Sequence[tuple[float, float]] = BANDS_HZ) -> list[float]:
    """rms in each band ``lo <= f < hi`` (bins by their centre): the squares add up to the
    total variance when the bands tile 0 Hz to Nyquist."""
    f, p = np.asarray(f, dtype=float), np.asarray(p, dtype=float)
    df = float(f[1] - f[0]) if f.size > 1 else 0.0
    return [float(np.sqrt(np.sum(p[(f >= lo) & (f < hi)]) * df)) for lo, hi in bands]


def allan_taus(n: int, fs: float, per_decade: int = 8, min_m: int = 1,
               max_fraction: float = 0.1) -> np.ndarray:
    """Cluster sizes m (samples), log-spaced from ``min_m`` to ``max_fraction`` of the record."""
    top = max(min_m, int(max_fraction * n))
    if n < 3 or top < min_m:
        return np.zeros(0, dtype=int)
    decades = math.log10(top / min_m) if top > min_m else 0.0
    m = np.unique(np.round(min_m * np.logspace(0, decades, max(2, int(decades * per_decade)
                                                              + 1))).astype(int))
    return m[(m >= min_m) & (m <= top) & (2 * m < n)]


def allan_deviation(y: np.ndarray, fs: float, m: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of the samples ``y`` (taken at ``fs``) at tau = m / fs.

    With S the running sum of y (S_0 = 0), the average over samples k..k+m-1 is
    (S_{k+m} - S_k) / m, and AVAR(m) = sum_k (S_{k+2m} - 2 S_{k+m} + S_k)^2 / (2 m^2 (N-2m+1)),
    k = 0..N-2m (IEEE Std 952-1997 Annex C, overlapping estimator). Returns (tau in s, ADEV in
    the unit of y). Default m: ``allan_taus``.
    """
    y = np.asarray(y, dtype=float)
    m = allan_taus(y.size, fs) if m is None else np.asarray(m, dtype=int)
    s = np.concatenate([[0.0], np.cumsum(y - y.mean())])
    n = y.size
    adev = np.empty(m.size)
    for i, mm in enumerate(m):
        if mm < 1 or 2 * mm > n:
            adev[i] = math.nan
            continue
        d = s[2 * mm:] - 2.0 * s[mm:n + 1 - mm] + s[:n + 1 - 2 * mm]
        adev[i] = math.sqrt(float(np.mean(d * d)) / (2.0 * mm * mm))
    return m / fs, adev


def log_slope(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of log(y) against log(x) (finite, positive points only)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if ok.sum() < 2:
        return math.nan
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


@dataclass(frozen=True)
class AxisNoise:
    """Noise figures of one signal, in its own unit (SI in, SI out)."""

    rms: float
    pp: float
    mean: float
    slope_per_s: float  # the removed trend (0 with trend="mean")
    f: np.ndarray  # PSD frequencies, Hz
    psd: np.ndarray  # unit**2/Hz
    cum_rms: np.ndarray  # unit, rms below each frequency
    f50_hz: float
    f90_hz: float
    bands_hz: tuple[tuple[float, float], ...]
    band_rms: tuple[float, ...]
    tau_s: np.ndarray
    adev: np.ndarray
    adev_slope: float  # log-log slope of ADEV over the whole tau range
    samples: int

    def to_json(self, scale: float, spectra: bool = False) -> dict[str, Any]:
        """The figures times ``scale`` (1e6 for um / urad); PSD arrays only with ``spectra``."""
        out: dict[str, Any] = {
            "samples": self.samples,
            "rms": _num(self.rms * scale),
            "pp": _num(self.pp * scale),
            "mean": _num(self.mean * scale),
            "slope_per_s": _num(self.slope_per_s * scale),
            "psd_rms": _num(self.cum_rms[-1] * scale) if self.cum_rms.size else None,
            "f50_hz": _num(self.f50_hz),
            "f90_hz": _num(self.f90_hz),
            "bands": [{"lo_hz": lo, "hi_hz": None if math.isinf(hi) else hi,
                       "rms": _num(r * scale)}
                      for (lo, hi), r in zip(self.bands_hz, self.band_rms)],
            "allan": {"tau_s": [float(v) for v in self.tau_s],
                      "adev": [_num(v * scale) for v in self.adev],
                      "slope": _num(self.adev_slope)},
        }
        if spectra:
            out["psd"] = {"f_hz": [float(v) for v in self.f],
                          "psd": [_num(v * scale * scale) for v in self.psd],
                          "cum_rms": [_num(v * scale) for v in self.cum_rms]}
        return out


def axis_noise(y: np.ndarray, fs: float, t: np.ndarray | None = None, trend: str = "linear",
               bands: Sequence[tuple[float, float]] = BANDS_HZ, nperseg: int | None = None
               ) -> AxisNoise:
    """Every figure of one signal sampled at ``fs`` (``t`` in s for the trend, else the index
    over ``fs``)."""
    y = np.asarray(y, dtype=float)
    if y.size < 4:
        raise ValueError(f"need at least 4 samples for a noise analysis, got {y.size}")
    tt = np.arange(y.size) / fs if t is None else np.asarray(t, dtype=float)
    r = detrend(y, tt, trend)
    slope = 0.0 if trend == "mean" else line_slope(tt, y)
    rms, pp = float(np.sqrt(np.mean(r * r))), float(np.ptp(r))
    f, p = psd(r, fs, nperseg)
    tau, adev = allan_deviation(y, fs)
    return AxisNoise(
        rms=rms, pp=pp, mean=float(y.mean()), slope_per_s=slope, f=f, psd=p,
        cum_rms=cumulative_rms(f, p), f50_hz=variance_frequency(f, p, 0.5),
        f90_hz=variance_frequency(f, p, 0.9), bands_hz=tuple(bands),
        band_rms=tuple(band_rms(f, p, bands)), tau_s=tau, adev=adev,
        adev_slope=log_slope(tau, adev), samples=int(y.size))


def align(estimate: dict[str, np.ndarray], truth: dict[str, np.ndarray]
          ) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into estimate, into truth) of the samples both hold: by ``seq`` when both
    carry it (the estimate answers the sensor sample of the same seq), else by ``stamp_ns``."""
    key = "seq" if "seq" in estimate and "seq" in truth else "stamp_ns"
    a, b = np.asarray(estimate[key]), np.asarray(truth[key])
    if a.shape == b.shape and (a == b).all() and (np.diff(a) > 0).all():
        return np.arange(a.size), np.arange(b.size)  # the usual case: the same samples
    _, ie, it = np.intersect1d(np.asarray(estimate[key]), np.asarray(truth[key]),
                               assume_unique=False, return_indices=True)
    return ie, it


def decoder_error(estimate: dict[str, np.ndarray], truth: dict[str, np.ndarray],
                  axes: Sequence[str] = AXES) -> dict[str, np.ndarray]:
    """estimate - truth per axis on the aligned samples, with the estimate's ``stamp_ns``;
    ``truth`` comes back on the same samples as ``platen`` is what the platen did."""
    ie, it = align(estimate, truth)
    out = {"stamp_ns": np.asarray(estimate["stamp_ns"])[ie]}
    for a in axes:
        out[a] = np.asarray(estimate[a], dtype=float)[ie] - np.asarray(truth[a], dtype=float)[it]
    return out


@dataclass(frozen=True)
class FlatPart:
    """Samples ``t0_ns <= stamp_ns < t1_ns`` over which the setpoint was constant (after the
    settle time)."""

    t0_ns: int
    t1_ns: int
    samples: int  # setpoint samples in the part


def flat_parts(stamp_ns: np.ndarray, setpoint: dict[str, np.ndarray] | np.ndarray,
               min_samples: int = FLAT_MIN_SAMPLES, settle_s: float = FLAT_SETTLE_S,
               atol: float = FLAT_ATOL) -> list[FlatPart]:
    """Parts where the setpoint is constant in all axes for at least ``min_samples`` samples,
    each begun ``settle_s`` after the change before it (and after the record's start: the
    platen may still be settling from whatever came before). ``setpoint``: the columns of
    ``setpoint/pose`` (the six axes are used) or an (N, k) array."""
    stamp = np.asarray(stamp_ns, dtype=np.int64)
    if isinstance(setpoint, dict):
        q = np.column_stack([np.asarray(setpoint[a], dtype=float) for a in AXES])
    else:
        q = np.asarray(setpoint, dtype=float).reshape(stamp.size, -1)
    if stamp.size == 0:
        return []
    change = np.any(np.abs(np.diff(q, axis=0)) > atol, axis=1)
    # run k starts at sample starts[k] (first sample at the new value) and ends before ends[k]
    starts = np.concatenate([[0], np.flatnonzero(change) + 1])
    ends = np.concatenate([starts[1:], [stamp.size]])
    settle_ns = int(round(settle_s * 1e9))
    out = []
    for a, b in zip(starts, ends):
        t0 = int(stamp[a]) + settle_ns
        first = int(np.searchsorted(stamp[a:b], t0)) + a
        n = int(b - first)
        if n >= min_samples:
            t1 = int(stamp[b]) if b < stamp.size else int(stamp[-1]) + 1
            out.append(FlatPart(int(stamp[first]), t1, n))
    return out


# -- the report ---------------------------------------------------------------------------
def _num(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def unit_of(axis: str) -> tuple[float, str]:
    """(scale, unit) the report uses for an axis: um for x, y, z, urad for the angles."""
    return (1e6, "um") if axis in LINEAR else (1e6, "urad")


def _fs(stamp_ns: np.ndarray) -> float:
    return 1.0 / (float(np.median(np.diff(stamp_ns))) * 1e-9)


def _window(data: dict[str, np.ndarray] | None, t0_ns: int, t1_ns: int
            ) -> dict[str, np.ndarray] | None:
    if data is None:
        return None
    out = slice_channel(data, Segment("", 0, t0_ns, t1_ns))
    return out if out["stamp_ns"].size else None


@dataclass(frozen=True)
class Part:
    """A stretch analysed for noise: a hold experiment or a flat part of the setpoint."""

    name: str
    kind: str  # "hold" | "flat"
    experiment: str  # the experiment it lies in ("" outside any)
    t0_ns: int
    t1_ns: int


def part_signals(estimate: dict[str, np.ndarray], truth: dict[str, np.ndarray] | None,
                 part: Part) -> dict[str, dict[str, np.ndarray]]:
    """The signals whose noise a part shows: ``estimate`` (what the controller sees), and with
    truth ``platen`` (the truth: the platen's own motion) and ``decoder_error`` (estimate -
    truth on the same samples)."""
    est = _window(estimate, part.t0_ns, part.t1_ns)
    if est is None:
        return {}
    out = {"estimate": est}
    tru = _window(truth, part.t0_ns, part.t1_ns)
    if tru is not None:
        ie, it = align(est, tru)
        if ie.size >= 4:
            out["platen"] = {k: np.asarray(v)[it] for k, v in tru.items() if k in (*AXES,
                                                                                    "stamp_ns")}
            out["decoder_error"] = decoder_error(est, tru)
    return out


def signals_noise(signals: dict[str, dict[str, np.ndarray]], axes: Sequence[str] = AXES,
                  trend: str = "linear") -> dict[str, dict[str, AxisNoise]]:
    """``axis_noise`` of every axis of every signal of a part (``part_signals``)."""
    out: dict[str, dict[str, AxisNoise]] = {}
    for name, d in signals.items():
        stamp = np.asarray(d["stamp_ns"])
        if stamp.size < 4:
            continue
        fs = _fs(stamp)
        t = (stamp - stamp[0]) * 1e-9
        out[name] = {a: axis_noise(d[a], fs, t, trend) for a in axes if a in d}
    return out


class _Channels:
    def __init__(self, rec: Recording, rig: str) -> None:
        self.rec, self.rig, self.topics = rec, rig, rec.topics()

    def read(self, c: ch.Channel) -> dict[str, np.ndarray] | None:
        k = ch.key(self.rig, c)
        if k not in self.topics:
            return None
        d = self.rec.read(k)
        if not d["stamp_ns"].size:
            return None
        order = np.argsort(d["stamp_ns"], kind="stable")
        return {f: np.asarray(v)[order] for f, v in d.items()}


def find_parts(rec: Recording, rig: str, setpoint: dict[str, np.ndarray] | None,
               which: str = "auto", min_samples: int = FLAT_MIN_SAMPLES,
               settle_s: float = FLAT_SETTLE_S) -> list[Part]:
    """The stretches to analyse. ``which``: ``holds`` (experiments with the ``noise``
    figure, less their first ``HOLD_SKIP_S``), ``flat`` (flat parts of the setpoint over the
    whole run), ``all`` (both), ``auto`` (the holds, else the flat parts)."""
    if which not in ("auto", "holds", "flat", "all"):
        raise ValueError(f"parts must be one of auto, holds, flat, all; not {which!r}")
    segs = segments(rec, rig)
    holds = [Part(s.name, "hold", s.name, s.t0_ns + int(HOLD_SKIP_S * 1e9), s.t1_ns)
             for s in segs if "noise" in s.figures and s.t1_ns > s.t0_ns]
    flats: list[Part] = []
    if setpoint is not None and (which in ("flat", "all") or (which == "auto" and not holds)):
        for k, fp in enumerate(flat_parts(setpoint["stamp_ns"], setpoint, min_samples,
                                          settle_s)):
            inside = [s.name for s in segs if s.t0_ns <= fp.t0_ns < s.t1_ns]
            flats.append(Part(f"flat-{k}", "flat", inside[0] if inside else "",
                              fp.t0_ns, fp.t1_ns))
    return (holds if which != "flat" else []) + flats


def noise_report(recording: str | os.PathLike[str] | Recording, parts: str = "auto",
                 rig: str | None = None, trend: str = "linear", spectra: bool = False,
                 min_samples: int = FLAT_MIN_SAMPLES, settle_s: float = FLAT_SETTLE_S
                 ) -> dict[str, Any]:
    """Noise figures of a recording's holds or flat parts (``find_parts``), for
    ``estimate/pose`` and, where the simulator recorded ``truth/pose``, for the platen's own
    motion and the decoder's error. JSON-able; values in um (x, y, z) and urad (angles)."""
    own = not isinstance(recording, Recording)
    rec = recording if isinstance(recording, Recording) else Recording(recording)
    try:
        rig = find_rig(rec) if rig is None else rig
        chans = _Channels(rec, rig)
        est, truth, sp = chans.read(ch.ESTIMATE), chans.read(ch.TRUTH), chans.read(ch.SETPOINT)
        out_parts = []
        if est is not None:
            for part in find_parts(rec, rig, sp, parts, min_samples, settle_s):
                sig = part_signals(est, truth, part)
                if not sig or sig["estimate"]["stamp_ns"].size < 4:
                    continue
                figures = signals_noise(sig, AXES, trend)
                entry: dict[str, Any] = {
                    "name": part.name, "kind": part.kind, "experiment": part.experiment,
                    "t0_ns": part.t0_ns, "t1_ns": part.t1_ns,
                    "duration_s": (part.t1_ns - part.t0_ns) * 1e-9,
                    "samples": int(sig["estimate"]["stamp_ns"].size),
                }
                for name, per_axis in figures.items():
                    entry[name] = {a: {"unit": unit_of(a)[1],
                                       **n.to_json(unit_of(a)[0], spectra)}
                                   for a, n in per_axis.items()}
                out_parts.append(entry)
        return {
            "schema": SCHEMA,
            "recording": str(rec.path),
            "rig": rig,
            "decoder": rec.metadata().get("config", {}).get("decoder", "unknown"),
            "truth": truth is not None,
            "trend": trend,
            "psd": {"method": "welch", "window": "hann", "nperseg_min": NPERSEG,
                    "nperseg": "max(nperseg_min, 2**floor(log2(N/8))), at most N",
                    "detrend": "linear", "scaling": "density", "one_sided": True},
            "allan": {"estimator": "overlapping", "tau_max_fraction": 0.1},
            "bands_hz": [[lo, None if math.isinf(hi) else hi] for lo, hi in BANDS_HZ],
            "flat": {"min_samples": min_samples, "settle_s": settle_s, "atol": FLAT_ATOL},
            "hold_skip_s": HOLD_SKIP_S,
            "parts": out_parts,
        }
    finally:
        if own:
            rec.close()


def report_path(recording: str | os.PathLike[str]) -> Path:
    """Where a report of ``run.mcap`` goes by default: ``run.noise.json`` beside it."""
    p = Path(recording)
    return p.with_name(p.name.removesuffix(".part").removesuffix(".mcap") + ".noise.json")


__all__ = ["AXES", "BANDS_HZ", "SCHEMA", "AxisNoise", "FlatPart", "Part", "align",
           "allan_deviation", "allan_taus", "axis_noise", "band_rms", "cumulative_rms",
           "decoder_error", "detrend", "find_parts", "flat_parts", "log_slope",
           "noise_report", "part_signals", "psd", "report_path", "rms_pp", "signals_noise",
           "unit_of", "variance_frequency", "welch_segment"]
