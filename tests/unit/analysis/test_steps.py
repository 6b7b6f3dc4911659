"""Step-response figures (analysis/steps.py) against the closed form of a second-order step.

Section V, Fig. 4: "a rise time of less than 25 ms, a maximum overshoot of about 20%, and a
settling time of less than 220 ms without any steady-state errors". The closed forms: for
wn^2 / (s^2 + 2 zeta wn s + wn^2) the overshoot is exp(-zeta pi / sqrt(1 - zeta^2)), the peak
comes at pi / wd, and the 10-90 % rise and the 2 % settling are roots of the response.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from positioner.analysis import steps

# zeta for exactly 20 % overshoot: -ln(0.2) / sqrt(pi^2 + ln(0.2)^2)
ZETA = -math.log(0.2) / math.hypot(math.pi, math.log(0.2))
WN = 2 * math.pi * 20.0  # rad/s


def second_order_step(tau: np.ndarray | float, zeta: float = ZETA, wn: float = WN) -> np.ndarray:
    """Unit step response of wn^2/(s^2 + 2 zeta wn s + wn^2), zero for tau < 0."""
    tau = np.asarray(tau, dtype=float)
    wd = wn * math.sqrt(1 - zeta**2)
    s = np.clip(tau, 0.0, None)
    r = 1 - np.exp(-zeta * wn * s) / math.sqrt(1 - zeta**2) * np.sin(wd * s + math.acos(zeta))
    return np.where(tau >= 0, r, 0.0)


def closed_form(zeta: float = ZETA, wn: float = WN) -> dict[str, float]:
    wd = wn * math.sqrt(1 - zeta**2)
    t10 = brentq(lambda s: float(second_order_step(s, zeta, wn)) - 0.1, 0.0, math.pi / wd)
    t90 = brentq(lambda s: float(second_order_step(s, zeta, wn)) - 0.9, 0.0, math.pi / wd)
    dense = np.arange(0.0, 1.0, 1e-7)
    r = second_order_step(dense, zeta, wn)
    settle = float(dense[np.flatnonzero(np.abs(r - 1) > 0.02)[-1]])
    return {"rise": t90 - t10, "overshoot": 100 * math.exp(-zeta * math.pi / math.sqrt(
        1 - zeta**2)), "peak": math.pi / wd, "settling": settle}


def test_noise_free_step_matches_the_closed_form() -> None:
    dt = 1e-5
    t = np.arange(-0.05, 0.6, dt)
    f = steps.response_figures(t, second_order_step(t), size=100e-6)
    ref = closed_form()
    assert ref["overshoot"] == pytest.approx(20.0, rel=1e-9)
    assert f.rise_time_s == pytest.approx(ref["rise"], abs=2 * dt)
    # the peak's parabola spans +-6 ms, where the response is not quite a parabola: its
    # height is biased by (wd h)^4 / 24 of the 20 % swing at most, well under 0.3 points
    assert f.overshoot_pct == pytest.approx(ref["overshoot"], abs=0.3)
    assert f.peak_time_s == pytest.approx(ref["peak"], abs=5e-4)
    assert f.band == 0.02  # no noise: the classical 2 % band
    assert f.settling_time_s == pytest.approx(ref["settling"], abs=1e-4)
    assert abs(f.steady_state_error) < 1e-12


def test_sampled_at_1_khz_the_figures_stay_within_a_sample() -> None:
    t = np.arange(-0.1, 0.4, 1e-3)
    zeta = 0.5  # Fig. 4(b) size, overshoot exp(-pi/sqrt(3)) = 16.3 %
    f = steps.response_figures(t, second_order_step(t, zeta), size=20e-6)
    ref = closed_form(zeta)
    assert f.rise_time_s == pytest.approx(ref["rise"], abs=1e-3)
    assert f.overshoot_pct == pytest.approx(ref["overshoot"], abs=1.0)
    assert f.settling_time_s == pytest.approx(ref["settling"], abs=5e-3)


def test_a_response_that_never_arrives_has_no_rise_and_never_settles() -> None:
    t = np.arange(-0.1, 0.4, 1e-3)
    f = steps.response_figures(t, np.where(t >= 0, 0.5, 0.0), size=1.0)
    assert math.isnan(f.rise_time_s) and math.isnan(f.settling_time_s)
    assert f.steady_state_error == pytest.approx(-0.5)


def test_steps_are_isolated_changes_and_ramps_are_not() -> None:
    ref = np.zeros(100)
    ref[10:] = 1.0  # a step at 10
    ref[40:50] += np.linspace(0.1, 1.0, 10)  # a ramp from 40 to 49
    ref[50:] += 1.0
    ref[70:] -= 0.5  # a step down at 70
    assert steps.jumps(ref).tolist() == [10, 70]
    assert steps.changes(ref).size == 12


def test_size_groups_split_steps_of_different_sizes() -> None:
    sizes = np.array([0.1, 0.1, 0.1, 0.01, 0.0101, -0.1, 0.01])
    groups = steps.size_groups(sizes)
    assert [g.tolist() for g in groups] == [[0, 1, 2, 5], [3, 4, 6]]


def test_ensemble_of_noisy_steps_and_the_spread_of_single_steps() -> None:
    """Eight steps of 100 um with 6 um rms noise (step-x and Section V's noise): the mean
    response finds the closed form's figures; single steps scatter, and the scatter of their
    steady-state error is the noise averaged over the tail, sigma / sqrt(n_tail)."""
    rng = np.random.default_rng(5)
    dt, size, sigma = 1e-3, 100e-6, 6e-6
    t = np.arange(0.0, 6.6, dt)
    step_at = 0.2 + 0.8 * np.arange(8)
    y = np.zeros(t.size)
    for ts in step_at:
        y += size * (second_order_step(t - ts) - second_order_step(t - ts - 0.4))
    y += rng.normal(0.0, sigma, t.size)
    stamp = np.round(t * 1e9).astype(np.int64)
    s_ns = np.round(step_at * 1e9).astype(np.int64)
    e = steps.ensemble(stamp, y, s_ns, np.full(8, size), s_ns + 400_000_000,
                       np.full(8, 200_000_000), dt)
    assert e is not None and e.n_steps == 8 and e.each is not None and e.each.shape[0] == 8
    f = steps.step_figures(e)
    ref = closed_form()
    assert f.rise_time_s == pytest.approx(ref["rise"], abs=1.5e-3)
    assert f.overshoot_pct == pytest.approx(20.0, abs=3.0)
    each = steps.each_figures(e)
    sse = steps.spread(np.array([g.steady_state_error for g in each]))
    n_tail = round(0.3 * int((e.t >= 0).sum()))
    assert sse.n == 8
    # the std of 8 draws scatters by ~25 %; 2x either way cannot pass by luck
    assert sigma / math.sqrt(n_tail) / 2 < sse.std < 2 * sigma / math.sqrt(n_tail)
    over = steps.spread(np.array([g.overshoot_pct for g in each]))
    assert over.minimum <= f.overshoot_pct <= over.maximum and over.std > 0


def test_spread_of_nothing_finite_is_empty() -> None:
    s = steps.spread(np.array([math.nan, math.inf]))
    assert s.n == 0 and math.isnan(s.mean)
