"""Metrics against closed-form signals whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from positioner.analysis.metrics import (
    latency_percentiles,
    staircase_metrics,
    travel_metrics,
    velocity_metrics,
)
from positioner.control.trajectory import Trapezoid


def _staircase(sigma: float, seed: int):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 3.3, 1e-3)
    steps = 0.3 + 0.3 * np.arange(10)
    level = 10e-6 * np.array([0, 1, 2, 3, 4, 5, 4, 3, 2, 1, 0])  # stair-x: 10 um steps
    y = level[np.searchsorted(steps, t, side="right")] + rng.normal(0.0, sigma, t.size)
    return t, y, steps, level


def test_staircase_levels_and_distinguishable_with_3_um_noise() -> None:
    t, y, steps, level = _staircase(3e-6, seed=3)
    m = staircase_metrics(t, y, steps, dwell_s=0.3, settle_s=0.05)
    assert np.allclose(m["levels"], level, atol=1e-6)
    assert np.allclose(np.abs(m["step_sizes"]), 10e-6, atol=1.5e-6)
    assert m["sigma"] == pytest.approx(3e-6, rel=0.05)
    assert m["threshold"] == pytest.approx(2 * math.sqrt(2) * m["sigma"])
    assert m["distinguishable"] and m["significant"]


def test_staircase_with_paper_noise_is_significant_but_not_distinguishable_per_sample() -> None:
    # 10 um steps under 6 um rms noise: 10 < 2*sqrt(2)*6 = 17 um.
    t, y, steps, _ = _staircase(6e-6, seed=4)
    m = staircase_metrics(t, y, steps, dwell_s=0.3, settle_s=0.05)
    assert not m["distinguishable"]
    assert m["significant"]
    assert np.all(m["separation"] < 2.0)


def test_travel_metrics_range_fig6b() -> None:
    y = np.linspace(-0.110, 0.110, 1001)
    m = travel_metrics(y[::-1])
    assert m.range == pytest.approx(0.220) and m.minimum == -0.110 and m.maximum == 0.110


def _fig7():
    # Fig. 7: 0.3 m/s at 3.6 m/s^2, cruising from 0.2 s to 0.3 s; out and back.
    move = Trapezoid(0.055, 0.3, 3.6, t0=0.2 - 0.3 / 3.6, return_dwell=0.3)
    t = np.arange(0.0, 1.5, 1e-3)
    return t, move.sample(t)[0], move


def test_velocity_metrics_of_trapezoid() -> None:
    t, ref, _ = _fig7()
    m = velocity_metrics(t, ref, ref)
    # A cubic Savitzky-Golay derivative rounds the velocity's corners, overshooting by < 0.5 %.
    assert m.max_speed == pytest.approx(0.3, rel=5e-3)
    assert m.max_accel == pytest.approx(3.6, rel=1e-3)
    (lo, hi), back = m.fast_windows_s
    assert lo == pytest.approx(0.2, abs=0.01) and hi == pytest.approx(0.3, abs=0.01)
    assert back[0] == pytest.approx(0.3 + 0.3 / 3.6 + 0.3 + 0.3 / 3.6, abs=0.01)  # return leg
    assert m.overshoot_pct == (0.0, 0.0)


def test_velocity_metrics_overshoot_at_move_end() -> None:
    t, ref, _ = _fig7()
    t_end = 0.2 - 0.3 / 3.6 + 2 * 0.3 / 3.6 + 0.1  # end of the first move
    tau = 0.05
    amp = 0.03 * 0.055 * math.e / tau  # bump a*s*exp(-s/tau) peaks at a*tau/e = 3 % of 55 mm
    s = np.clip(t - t_end, 0.0, None)
    y = ref + amp * s * np.exp(-s / tau)
    m = velocity_metrics(t, y, ref)
    assert m.overshoot_pct[0] == pytest.approx(3.0, rel=0.01)
    assert m.overshoot_pct[1] == 0.0
    assert len(m.overshoot_pct) == 2


def test_latency_percentiles_in_seconds() -> None:
    ns = np.arange(1, 1001, dtype=np.int64) * 1000  # 1 us .. 1 ms
    p = latency_percentiles(ns)
    assert p.p50_s == pytest.approx(500.5e-6)
    assert p.p99_s == pytest.approx(np.percentile(ns, 99) * 1e-9)
    assert p.p999_s == pytest.approx(np.percentile(ns, 99.9) * 1e-9)
    assert p.max_s == pytest.approx(1e-3) and p.count == 1000
