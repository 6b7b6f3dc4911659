"""Metrics against closed-form signals whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from positioner.analysis.metrics import (
    latency_percentiles,
    noise_psd,
    noise_rms,
    staircase_metrics,
    step_metrics,
    travel_metrics,
    velocity_metrics,
)
from positioner.control.trajectory import Trapezoid

# Section V: overshoot "about 20 %"; zeta for exactly 20 %: -ln(0.2)/sqrt(pi^2 + ln(0.2)^2).
ZETA = -math.log(0.2) / math.hypot(math.pi, math.log(0.2))
WN = 2 * math.pi * 20.0  # rad/s


def second_order_step(tau: np.ndarray | float, zeta: float = ZETA, wn: float = WN):
    """Unit step response of wn^2/(s^2 + 2 zeta wn s + wn^2), zero for tau < 0."""
    tau = np.asarray(tau, dtype=float)
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)
    s = np.clip(tau, 0.0, None)
    r = 1 - np.exp(-zeta * wn * s) / math.sqrt(1 - zeta**2) * np.sin(wd * s + phi)
    return np.where(tau >= 0, r, 0.0)


def test_step_metrics_match_second_order_closed_form() -> None:
    t = np.arange(0.0, 1.0, 1e-5)
    t_step, y0, size = 0.1, 0.002, 100e-6  # Fig. 4(a): 100 um step in x
    y = y0 + size * second_order_step(t - t_step)
    m = step_metrics(t, y, t_step, y0, y0 + size)
    wd = WN * math.sqrt(1 - ZETA**2)
    closed_form = 100 * math.exp(-ZETA * math.pi / math.sqrt(1 - ZETA**2))
    assert m.overshoot_pct == pytest.approx(closed_form, rel=1e-4)
    assert m.overshoot_pct == pytest.approx(20.0, rel=1e-4)
    assert m.peak_time_s == pytest.approx(math.pi / wd, abs=2e-5)
    assert m.peak == pytest.approx(y0 + 1.2 * size, rel=1e-6)
    t10 = brentq(lambda s: second_order_step(s) - 0.1, 0.0, math.pi / wd)
    t90 = brentq(lambda s: second_order_step(s) - 0.9, 0.0, math.pi / wd)
    assert m.rise_time_s == pytest.approx(t90 - t10, abs=1e-6)
    # Settling: last time |r - 1| = band, found on a dense grid.
    dense = np.arange(0.0, 0.9, 1e-7)
    r = second_order_step(dense)
    for band, got in ((0.02, m.settling_time_2pct_s), (0.05, m.settling_time_5pct_s)):
        expected = dense[np.flatnonzero(np.abs(r - 1) > band)[-1]]
        assert got == pytest.approx(expected, abs=2e-6)
    assert abs(m.steady_state_error) < 1e-12


def test_step_metrics_downward_step() -> None:
    # Fig. 4(b) size, downward, zeta = 0.5: overshoot exp(-pi/sqrt(3)) = 16.3 %.
    t = np.arange(0.0, 1.0, 1e-5)
    y = -20e-6 * second_order_step(t - 0.2, zeta=0.5)
    m = step_metrics(t, y, 0.2, 0.0, -20e-6)
    assert m.overshoot_pct == pytest.approx(100 * math.exp(-math.pi / math.sqrt(3)), rel=1e-4)
    assert m.peak < -20e-6


def test_step_metrics_steady_state_error_is_tail_mean_minus_target() -> None:
    t = np.arange(0.0, 1.0, 1e-3)
    offset = 1e-6
    y = 20e-6 * second_order_step(t - 0.2, zeta=0.7) + offset * (t >= 0.2)
    m = step_metrics(t, y, 0.2, 0.0, 20e-6)
    assert m.steady_state_error == pytest.approx(offset, rel=1e-6)


def test_step_that_never_settles_reports_nan() -> None:
    t = np.arange(0.0, 0.5, 1e-3)
    y = 0.5 * (t >= 0.1)
    m = step_metrics(t, y, 0.1, 0.0, 1.0)
    assert math.isnan(m.rise_time_s) and math.isnan(m.settling_time_2pct_s)
    assert m.overshoot_pct == 0.0


def test_noise_rms_of_white_noise_with_trend() -> None:
    # Section V: 6 um rms position noise.
    rng = np.random.default_rng(1)
    sigma = 6e-6
    t = np.arange(200_000) * 1e-3
    noise = rng.normal(0.0, sigma, t.size)
    assert noise_rms(noise, detrend=False) == pytest.approx(sigma, rel=0.01)
    drifting = noise + 1e-6 * t + 0.05
    assert noise_rms(drifting, detrend=True) == pytest.approx(sigma, rel=0.01)
    assert noise_rms(drifting, detrend=True, t=t) == pytest.approx(sigma, rel=0.01)
    assert noise_rms(drifting, detrend=False) > 5 * sigma


def test_noise_psd_of_white_noise_is_flat_at_2_sigma2_over_fs() -> None:
    rng = np.random.default_rng(2)
    fs, sigma = 1000.0, 6e-6
    t = np.arange(100_000) / fs
    f, p = noise_psd(t, rng.normal(0.0, sigma, t.size))
    assert f[-1] == pytest.approx(fs / 2)
    assert np.mean(p[1:-1]) == pytest.approx(2 * sigma**2 / fs, rel=0.02)
    # Parseval: integral of the one-sided PSD is the variance.
    assert np.sum(p) * (f[1] - f[0]) == pytest.approx(sigma**2, rel=0.02)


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
