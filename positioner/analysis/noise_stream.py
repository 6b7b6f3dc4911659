"""The noise figures of a long signal fed in windows (issue 17: a 30-minute hold is 1.8 M
samples per axis), in memory that does not grow with it but for the Allan deviation's lags.

``NoiseStream`` gives what ``noise_stats.axis_noise`` gives for the whole arrays (with
``trend="linear"``), from two passes over the same samples in the same order:

1. ``add`` (first pass): count, means, the line against time (Chan, Golub & LeVeque's
   pairwise update of the mean and co-moment, per window) and the sample period (the median
   of the stamp steps, exact, from a count of each step);
2. ``add_again`` (second pass; or ``replay``, from the samples the first pass spilled to a
   temporary file): the residual about that line (rms, peak-to-peak), the Welch
   segments as they fill (``noise_stats.periodograms``, summed), and the overlapping Allan
   deviation from the running sum, keeping the last ``2 * max(m)`` sums (``allan_taus``: m up
   to a tenth of the record, so 2.9 MB per axis of a 30-minute hold at 1 kHz).

The figures equal ``axis_noise``'s within floating-point rounding (the means and the line
are summed in another order): tests/unit/analysis/test_windowed.py holds them equal.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Sequence

import numpy as np

from .noise_stats import (
    AxisNoise,
    allan_taus,
    noise_of,
    periodograms,
    welch_density,
    welch_segment,
)


def _median(steps: dict[int, int]) -> float:
    """``np.median`` of a multiset of integers given as value -> count."""
    values = sorted(steps)
    counts = np.cumsum([steps[v] for v in values])
    n = int(counts[-1])
    lo = values[int(np.searchsorted(counts, (n - 1) // 2, side="right"))]
    hi = values[int(np.searchsorted(counts, n // 2, side="right"))]
    return (lo + hi) / 2.0


class _Tail:
    """The last rows of a stream (``rows``: from stream index ``at`` on) in one array that is
    shifted down only when full, not copied per window; ``keep`` rows are its usual need."""

    SLACK = 1 << 16  # rows of room past ``keep``: a shift every SLACK rows at most

    def __init__(self, k: int, keep: int, slack: int = SLACK) -> None:
        self._a = np.empty((keep + slack, k))
        self._lo = self._hi = 0
        self.at = 0

    @property
    def rows(self) -> np.ndarray:
        return self._a[self._lo:self._hi]

    def put(self, new: np.ndarray) -> np.ndarray:
        """Append ``new`` (b, k); returns its place in ``rows`` (writable)."""
        b, held = len(new), self._hi - self._lo
        if self._hi + b > len(self._a):
            if held + b > len(self._a):  # a window longer than the slack: room for it
                grown = np.empty((held + b + self.SLACK, self._a.shape[1]))
                grown[:held] = self.rows
                self._a = grown
            else:  # down to the start, in pieces that do not overlap (no copy of it all)
                step = max(self._lo, 1)
                for i in range(0, held, step):
                    n = min(step, held - i)
                    self._a[i:i + n] = self._a[self._lo + i:self._lo + i + n]
            self._lo, self._hi = 0, held
        out = self._a[self._hi:self._hi + b]
        out[:] = new
        self._hi += b
        return out

    def drop_before(self, index: int) -> None:
        """Forget the rows before stream index ``index``."""
        n = max(0, min(index - self.at, self._hi - self._lo))
        self._lo += n
        self.at += n


class NoiseStream:
    """``axis_noise`` of each of ``axes`` of one signal (a column per axis), in two passes
    of windows: every window to ``add``, then the same windows, in the same order, to
    ``add_again``; then ``result``. Stamps in ns; t is taken from the first one."""

    def __init__(self, axes: Sequence[str], spill: bool = False) -> None:
        self.axes = tuple(axes)
        k = len(self.axes)
        # with ``spill``, the first pass's samples also go to a temporary file (unnamed: gone
        # when closed) for ``replay``'s second pass: read back, not decoded again
        self._row = np.dtype([("stamp", "<i8"), ("y", "<f8", (k,))])
        self._spill = (tempfile.TemporaryFile(prefix="positioner-noise-")  # noqa: SIM115
                       if spill else None)  # (closed by replay, else with the stream)
        self.n = 0
        self._t0: int | None = None
        self._last: int | None = None
        self._steps: dict[int, int] = {}
        self._mt, self._m2t = 0.0, 0.0
        self._my, self._cty = np.zeros(k), np.zeros(k)
        self._second = False

    # -- pass 1 ------------------------------------------------------------------------
    def add(self, stamp_ns: np.ndarray, y: np.ndarray) -> None:
        """A window of the first pass: its stamps (n,) and values (n, axes)."""
        stamp = np.asarray(stamp_ns, dtype=np.int64)
        if not stamp.size:
            return
        if self._t0 is None:
            self._t0 = int(stamp[0])
        d = np.diff(stamp) if self._last is None else np.diff(stamp, prepend=self._last)
        for v, c in zip(*np.unique(d, return_counts=True), strict=True):
            self._steps[int(v)] = self._steps.get(int(v), 0) + int(c)
        self._last = int(stamp[-1])
        t = (stamp - self._t0) * 1e-9
        y = np.asarray(y, dtype=float).reshape(stamp.size, -1)
        nb = stamp.size
        if self._spill is not None:
            rows = np.empty(nb, self._row)
            rows["stamp"], rows["y"] = stamp, y
            self._spill.write(rows.tobytes())
        mt, my = float(t.mean()), y.mean(axis=0)
        tc = t - mt
        m2t, cty = float(np.sum(tc * tc)), (tc[:, None] * (y - my)).sum(axis=0)
        n = self.n + nb
        dt, dy = mt - self._mt, my - self._my
        self._mt += dt * nb / n
        self._my = self._my + dy * nb / n
        self._m2t += m2t + dt * dt * self.n * nb / n
        self._cty = self._cty + cty + dt * dy * self.n * nb / n
        self.n = n

    # -- pass 2 ------------------------------------------------------------------------
    def replay(self, window: int = 1 << 16) -> None:
        """The second pass from the spilled samples (``spill``), ``window`` rows at a time;
        the file is closed after."""
        if self._spill is None:
            raise ValueError("replay needs a NoiseStream made with spill=True")
        f, self._spill = self._spill, None
        with f:
            f.seek(0)
            while chunk := f.read(window * self._row.itemsize):
                rows = np.frombuffer(chunk, self._row)
                self.add_again(rows["stamp"], rows["y"])
        if not self._second:
            self._start_again()

    def _start_again(self) -> None:
        n, k = self.n, len(self.axes)
        if n < 4:
            raise ValueError(f"need at least 4 samples for a noise analysis, got {n}")
        self.fs = 1.0 / (_median(self._steps) * 1e-9)
        self.slope = self._cty / self._m2t if self._m2t > 0 else np.zeros(k)
        self._seg = welch_segment(n)
        self._step = self._seg - self._seg // 2
        self._frames = (n - self._seg) // self._step + 1
        self._done = 0  # Welch segments summed
        self._spec = np.zeros((k, self._seg // 2 + 1))
        self._buf = _Tail(k, self._seg)  # the residuals of the Welch segments to come
        self._ssq, self._lo, self._hi = np.zeros(k), np.full(k, np.inf), np.full(k, -np.inf)
        self._m = allan_taus(n, self.fs)
        self._d2 = np.zeros((self._m.size, k))
        # running sums S_i of y - mean, i = 0..n (S_0 = 0): the last 2*max(m)+1 of them
        self._keep = 2 * int(self._m.max()) + 1 if self._m.size else 1
        self._s = _Tail(k, self._keep)
        self._s.put(np.zeros((1, k)))
        self.seen = 0
        self._second = True

    def add_again(self, stamp_ns: np.ndarray, y: np.ndarray) -> None:
        """A window of the second pass (the first pass's windows again, in order)."""
        if not self._second:
            self._start_again()
        stamp = np.asarray(stamp_ns, dtype=np.int64)
        if not stamp.size:
            return
        assert self._t0 is not None
        y = np.asarray(y, dtype=float).reshape(stamp.size, -1)
        t = (stamp - self._t0) * 1e-9
        r = y - self._my - (t - self._mt)[:, None] * self.slope
        self._ssq += np.sum(r * r, axis=0)
        self._lo = np.minimum(self._lo, r.min(axis=0))
        self._hi = np.maximum(self._hi, r.max(axis=0))
        self._welch(r)
        self._allan(y)
        self.seen += stamp.size

    def _welch(self, r: np.ndarray) -> None:
        buf = self._buf
        buf.put(r)
        seg, rows = self._seg, buf.rows
        while self._done < self._frames:
            a = self._done * self._step - buf.at
            if a + seg > len(rows):
                break
            for i in range(rows.shape[1]):  # an axis at a time: its temporaries alone
                self._spec[i] += periodograms(rows[a:a + seg, i][None, :])[0]
            self._done += 1
        buf.drop_before(min(self._done * self._step, buf.at + len(rows)))

    def _allan(self, y: np.ndarray) -> None:
        hist = self._s
        last = hist.rows[-1].copy()
        new = hist.put(y - self._my)
        new[0] += last  # the running sum goes on from the last one, as np.cumsum
        np.cumsum(new, axis=0, out=new)
        rows, at = hist.rows, hist.at
        end = at + len(rows)
        first_new = end - len(new)
        for j, m in enumerate(self._m.tolist()):
            # terms k with k + 2m a new index: S_{k+2m} - 2 S_{k+m} + S_k
            k0, k1 = max(first_new - 2 * m, 0), end - 2 * m
            if k1 <= k0:
                continue
            a, z = k0 - at, k1 - at
            d = rows[a + 2 * m:z + 2 * m] - 2.0 * rows[a + m:z + m] + rows[a:z]
            self._d2[j] += np.einsum("ij,ij->j", d, d)
        hist.drop_before(max(end - self._keep, at))

    # -- the figures -------------------------------------------------------------------
    def result(self) -> dict[str, AxisNoise]:
        """Per axis, what ``axis_noise`` gives for the whole arrays."""
        if not self._second:
            self._start_again()
        if self.seen != self.n:
            raise ValueError(f"the second pass saw {self.seen} samples, the first {self.n}")
        n = self.n
        f, _ = welch_density(self._spec[0] / self._frames, self._seg, self.fs)
        tau = self._m / self.fs
        out = {}
        for i, a in enumerate(self.axes):
            _, p = welch_density(self._spec[i] / self._frames, self._seg, self.fs)
            adev = np.array([math.sqrt(self._d2[j, i] / (n - 2 * m + 1) / (2.0 * m * m))
                             for j, m in enumerate(self._m.tolist())])
            out[a] = noise_of(math.sqrt(self._ssq[i] / n), float(self._hi[i] - self._lo[i]),
                              float(self._my[i]), float(self.slope[i]), f, p, tau, adev, n)
        k = len(self.axes)
        self._s, self._buf = _Tail(k, 1, 0), _Tail(k, 1, 0)  # the lags: no longer needed
        return out


__all__ = ["NoiseStream"]
