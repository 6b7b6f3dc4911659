"""The source's loop timing (nodes/loop_timing.LoopTiming): the run's latency percentiles in
constant memory, equal sample by sample and block by block."""

from __future__ import annotations

import numpy as np

from positioner.nodes.loop_timing import LATENCY_BIN_NS, LoopTiming


def test_lockstep_latencies_are_exact_and_misses_counted() -> None:
    """Lockstep: every answered sample at the modelled delay d (DESIGN.md section 4, default
    0.2 ms), so every percentile is d exactly."""
    t = LoopTiming()
    for k in range(1000):
        t.record(None if k % 100 == 7 else 200_000)
    assert (t.samples, t.misses) == (1000, 10)
    assert [t.percentile_ns(q) for q in (50, 99, 99.9)] == [200_000] * 3
    assert t.max_ns == 200_000


def test_percentiles_are_numpys_to_the_bin_and_blocks_agree_with_samples() -> None:
    rng = np.random.default_rng(3)
    lat = rng.gamma(4.0, 100_000.0, 50_000).astype(np.int64)  # realtime-like, 0.4 ms mean
    lat[rng.random(lat.size) < 0.03] = -1  # misses
    one, block = LoopTiming(), LoopTiming()
    for v in lat:
        one.record(None if v < 0 else int(v))
    for i in range(0, lat.size, 2000):
        block.record_block(lat[i:i + 2000], 100)
    got = lat[lat >= 0]
    for q in (50, 99, 99.9):
        p = one.percentile_ns(q)
        assert p == block.percentile_ns(q)
        assert abs(p - np.percentile(got, q)) <= LATENCY_BIN_NS  # to the 1 us bin
    assert one.max_ns == block.max_ns == int(got.max())
    assert (one.samples, one.misses) == (block.samples, block.misses) == (lat.size,
                                                                           int((lat < 0).sum()))


def test_memory_does_not_grow_with_the_run() -> None:
    """A soak's source grew ~9 MiB a minute when every latency was kept; the histogram's
    size is fixed whatever the number of samples (and a latency beyond its range is kept
    exactly as the maximum)."""
    t = LoopTiming()
    size = t._hist.nbytes
    t.record_block(np.full(100_000, 450_000, dtype=np.int64), 100)
    assert t.window == []  # each status window's latencies go with its message
    t.record(75_000_000)
    assert t._hist.nbytes == size
    assert t.max_ns == 75_000_000 and t.percentile_ns(50) == 450_000
    assert LoopTiming().percentile_ns(50) == 0  # nothing answered
