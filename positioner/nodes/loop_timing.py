"""The source's loop timing: sample-to-command latency and deadline misses, windowed for the
10 Hz status messages and over the whole run for its ``run_end`` event."""

from __future__ import annotations

import math

import numpy as np

# the run's latencies, as a histogram: constant memory over any run length (a list of every
# sample's grew the source by ~9 MiB a minute in realtime); 1 us bins up to 20 ms, longer
# ones in the last bin, the maximum kept exactly
LATENCY_BIN_NS = 1_000
LATENCY_BINS = 20_000


class LoopTiming:
    """Sample-to-command latency and deadline misses; windowed percentiles, and the whole
    run's from a histogram of 1 us bins."""

    def __init__(self) -> None:
        self.samples = 0
        self.misses = 0
        self.window: list[int] = []
        self._hist = np.zeros(LATENCY_BINS, dtype=np.int64)  # answered latencies
        self.max_ns = 0

    def record(self, latency_ns: int | None) -> None:
        self.samples += 1
        if latency_ns is None:
            self.misses += 1
        else:
            self.window.append(latency_ns)
            self._hist[min(max(latency_ns, 0) // LATENCY_BIN_NS, LATENCY_BINS - 1)] += 1
            self.max_ns = max(self.max_ns, latency_ns)

    def record_block(self, latencies: np.ndarray, every: int) -> list[tuple[int, int, int, int,
                                                                           int, int]]:
        """``record`` of a block of samples at once (latency -1: a miss). Returns, for each
        status window that closes in the block (every ``every`` samples since the start), its
        index in the block, the samples and misses so far and its p50, p99 and max."""
        out = []
        lat = np.asarray(latencies, dtype=np.int64)
        answered = lat[lat >= 0]
        if answered.size:  # the run's histogram, once for the whole block
            self._hist += np.bincount(np.minimum(answered // LATENCY_BIN_NS, LATENCY_BINS - 1),
                                      minlength=LATENCY_BINS)
            self.max_ns = max(self.max_ns, int(answered.max()))
        start = 0
        while start < lat.size:
            stop = min(lat.size, start + every - self.samples % every)
            part = lat[start:stop]
            got = part[part >= 0]
            self.samples += part.size
            self.misses += int(part.size - got.size)
            self.window.extend(got.tolist())
            if self.samples % every == 0:
                out.append((stop - 1, self.samples, self.misses, *self.take_window()))
            start = stop
        return out

    def percentile_ns(self, q: float) -> int:
        """The run's q-th percentile of the answered latencies, to the bin (its lower edge,
        never above the maximum); 0 when none was answered."""
        cum = np.cumsum(self._hist)
        n = int(cum[-1])
        if n == 0:
            return 0
        rank = max(1, math.ceil(q / 100.0 * n))
        return min(int(np.searchsorted(cum, rank)) * LATENCY_BIN_NS, self.max_ns)

    def take_window(self) -> tuple[int, int, int]:
        w = np.array(self.window or [0], dtype=np.int64)
        self.window = []
        if w.min() == w.max():  # lockstep: every latency the modelled delay
            return int(w[0]), int(w[0]), int(w[0])
        return (int(np.percentile(w, 50)), int(np.percentile(w, 99)), int(w.max()))
