"""The noise figures of one signal: rms, spectrum, where the variance lies, and drift.

Section V of Yu & Kim (2010): "the position noise is 6 um rms in both the x- and y-axes. The
position noise is mainly caused by the Hall-effect sensors' electronics and the unsteady
airflow through the aerostatic bearings." One rms does not say which; the spectrum does.
Sensor noise the loop does not follow is white in the decoder's error and lies mostly above
the crossover (about 25 Hz, Section IV); the platen's own motion (sensor noise fed back, and
the bearings' disturbance) lies below it; drift shows in the Allan deviation at long tau.

Pure functions on arrays, SI units in and SI units out; ``analysis.noise`` picks the stretches
of a recording they are applied to.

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
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .units import num

# bands of the report, Hz: below the air bearings' slow wander, up to the loop's crossover
# (25.27 / 22.4 Hz, Section IV), up to 100 Hz, and the rest up to Nyquist (500 Hz at 1 kHz)
BANDS_HZ: tuple[tuple[float, float], ...] = ((0.0, 1.0), (1.0, 10.0), (10.0, 100.0),
                                             (100.0, math.inf))
NPERSEG = 1024  # shortest Welch segment: 1.02 s at 1 kHz, 0.98 Hz resolution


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
    (tests/unit/analysis/test_noise.py holds them equal), in numpy alone, because importing
    scipy.signal costs more than the whole analysis of a hold."""
    y = np.asarray(y, dtype=float)
    seg = welch_segment(y.size) if nperseg is None else min(y.size, nperseg)
    step = seg - seg // 2
    count = (y.size - seg) // step + 1
    frames = np.lib.stride_tricks.sliding_window_view(y, seg)[::step][:count]
    return welch_density(periodograms(frames).mean(axis=0), seg, fs)


def _hann(seg: int) -> np.ndarray:
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(seg) / seg)


def periodograms(frames: np.ndarray) -> np.ndarray:
    """|rfft|**2 of each row of ``frames`` (Welch segments), each less its least-squares
    line, times the periodic Hann window; their mean over the rows is ``welch_density``'s
    input (``psd`` takes them all at once, the windowed ``NoiseStream`` a few at a time)."""
    seg = frames.shape[1]
    x = np.arange(seg, dtype=float) - (seg - 1) / 2.0  # centred: the line's slope and mean
    slope = (frames * x).sum(axis=1) / float(np.sum(x * x))
    frames = frames - frames.mean(axis=1, keepdims=True) - slope[:, None] * x
    return np.asarray(np.abs(np.fft.rfft(frames * _hann(seg), axis=1)) ** 2)


def welch_density(mean_spec: np.ndarray, seg: int, fs: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(f in Hz, one-sided PSD) from the mean of a record's ``periodograms`` of ``seg``-long
    segments."""
    win = _hann(seg)
    p = mean_spec / (fs * float(win @ win))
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
    f: NDArray[np.float64]  # PSD frequencies, Hz
    psd: NDArray[np.float64]  # unit**2/Hz
    cum_rms: NDArray[np.float64]  # unit, rms below each frequency
    f50_hz: float
    f90_hz: float
    bands_hz: tuple[tuple[float, float], ...]
    band_rms: tuple[float, ...]
    tau_s: NDArray[np.float64]
    adev: NDArray[np.float64]
    adev_slope: float  # log-log slope of ADEV over the whole tau range
    samples: int

    def to_json(self, scale: float, spectra: bool = False) -> dict[str, object]:
        """The figures times ``scale`` (1e6 for um / urad); PSD arrays only with ``spectra``."""
        out: dict[str, object] = {
            "samples": self.samples,
            "rms": num(self.rms * scale),
            "pp": num(self.pp * scale),
            "mean": num(self.mean * scale),
            "slope_per_s": num(self.slope_per_s * scale),
            "psd_rms": num(self.cum_rms[-1] * scale) if self.cum_rms.size else None,
            "f50_hz": num(self.f50_hz),
            "f90_hz": num(self.f90_hz),
            "bands": [{"lo_hz": lo, "hi_hz": None if math.isinf(hi) else hi,
                       "rms": num(r * scale)}
                      for (lo, hi), r in zip(self.bands_hz, self.band_rms)],
            "allan": {"tau_s": [float(v) for v in self.tau_s],
                      "adev": [num(v * scale) for v in self.adev],
                      "slope": num(self.adev_slope)},
        }
        if spectra:
            out["psd"] = {"f_hz": [float(v) for v in self.f],
                          "psd": [num(v * scale * scale) for v in self.psd],
                          "cum_rms": [num(v * scale) for v in self.cum_rms]}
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
    return noise_of(rms, pp, float(y.mean()), slope, f, p, tau, adev, int(y.size), bands)


def noise_of(rms: float, pp: float, mean: float, slope: float, f: np.ndarray, p: np.ndarray,
             tau: np.ndarray, adev: np.ndarray, samples: int,
             bands: Sequence[tuple[float, float]] = BANDS_HZ) -> AxisNoise:
    """The figures of one signal from its rms, pp, mean, trend, PSD and Allan deviation (the
    rest follow from the PSD); ``axis_noise`` and the windowed ``NoiseStream`` end here."""
    return AxisNoise(
        rms=rms, pp=pp, mean=mean, slope_per_s=slope, f=f, psd=p,
        cum_rms=cumulative_rms(f, p), f50_hz=variance_frequency(f, p, 0.5),
        f90_hz=variance_frequency(f, p, 0.9), bands_hz=tuple(bands),
        band_rms=tuple(band_rms(f, p, bands)), tau_s=tau, adev=adev,
        adev_slope=log_slope(tau, adev), samples=samples)

__all__ = ["BANDS_HZ", "NPERSEG", "AxisNoise", "allan_deviation", "allan_taus", "axis_noise",
           "band_rms", "cumulative_rms", "detrend", "line_slope", "log_slope", "noise_of",
           "periodograms", "psd", "rms_pp", "variance_frequency", "welch_density",
           "welch_segment"]
