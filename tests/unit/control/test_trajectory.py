"""Reference trajectories: shapes of Section V of Yu & Kim (2010) and calculus invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from positioner.control.reference import reference
from positioner.control.trajectory import (
    Hold,
    Scan,
    Staircase,
    Step,
    Trajectory,
    Trapezoid,
)

EPS = 1e-9


def _limits(profile, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(pos, vel) just left and just right of ``t``."""
    p, v, _ = profile.sample(np.array([t - EPS, t + EPS]))
    return p, v


def test_trapezoid_reaches_vmax_amax_and_distance_fig7() -> None:
    # Section V / Fig. 7: 0.3 m/s reached with 3.6 m/s^2, cruising between 0.2 s and 0.3 s.
    vmax, amax = 0.3, 3.6
    t0 = 0.2 - vmax / amax
    distance = vmax**2 / amax + vmax * 0.1
    tr = Trapezoid(distance, vmax, amax, t0=t0)
    t = np.linspace(0.0, 0.6, 60001)
    p, v, a = tr.sample(t)
    assert v.max() == pytest.approx(vmax, abs=1e-12)
    assert a.max() == pytest.approx(amax, abs=1e-12)
    assert a.min() == pytest.approx(-amax, abs=1e-12)
    assert p[-1] == distance
    cruise = t[np.isclose(v, vmax, atol=1e-9)]
    assert cruise[0] == pytest.approx(0.2, abs=1e-4)
    assert cruise[-1] == pytest.approx(0.3, abs=1e-4)
    assert tr.end_time == pytest.approx(0.3 + vmax / amax)


def test_trapezoid_returns_to_zero_after_dwell() -> None:
    tr = Trapezoid(-0.05, 0.3, 3.6, t0=0.1, return_dwell=0.2)
    p, v, _ = tr.sample(np.array([0.0, tr.end_time - 1e-12, tr.end_time, 100.0]))
    assert p[-1] == 0.0 and v[-1] == 0.0
    assert p.min() <= 0.0
    assert tr.sample(np.linspace(0, 2, 20001))[0].min() == pytest.approx(-0.05)


def test_short_trapezoid_is_triangular() -> None:
    tr = Trapezoid(0.001, 0.3, 3.6)
    _, v, _ = tr.sample(np.linspace(0, 1, 100001))
    assert tr.peak_speed == pytest.approx(math.sqrt(0.001 * 3.6))
    assert v.max() == pytest.approx(tr.peak_speed, rel=1e-3)


@pytest.mark.parametrize(
    "profile",
    [
        Trapezoid(0.055, 0.3, 3.6, t0=0.1, return_dwell=0.3),
        Trapezoid(0.001, 0.3, 3.6, t0=0.0),
        Scan(-0.01, 0.2, 0.008, 0.1, t0=0.5),
    ],
)
def test_moves_are_c1_at_every_break_point(profile) -> None:
    for t_k in profile.segments().starts[1:]:
        p, v = _limits(profile, float(t_k))
        assert abs(p[1] - p[0]) < 1e-9
        assert abs(v[1] - v[0]) < 1e-7


def test_scan_runs_at_constant_speed_fig6b() -> None:
    # Section V: travel of 220 mm in x scanned at 8 mm/s.
    scan = Scan(-0.110, 0.110, 0.008, 0.1, t0=0.5)
    t = np.linspace(0.0, 30.0, 300001)
    p, v, _ = scan.sample(t)
    blend = 0.008 / 0.1
    cruise = (t > 0.5 + blend) & (t < scan.end_time - blend)
    assert np.all(np.abs(v[cruise] - 0.008) < 1e-12)
    assert p[0] == -0.110 and p[-1] == 0.110
    assert scan.end_time == pytest.approx(0.5 + 0.22 / 0.008 + blend)


def test_scan_shorter_than_its_blends_is_refused() -> None:
    with pytest.raises(ValueError, match="shorter than the blends"):
        Scan(0.0, 1e-4, 0.3, 0.1)


def test_step_takes_its_value_at_t0_fig4() -> None:
    p, v, a = Step(100e-6, t0=0.1).sample(np.array([0.0, 0.0999999, 0.1, 1.0]))
    assert p.tolist() == [0.0, 0.0, 100e-6, 100e-6]
    assert not v.any() and not a.any()


def test_staircase_levels_up_and_down() -> None:
    # Section V: "resolution better than 10 um": 10 um steps every 0.3 s.
    st_ = Staircase(10e-6, 4, 0.3, t0=0.2, back_down=True)
    assert np.allclose(st_.step_times, 0.2 + 0.3 * np.arange(8))
    mid = np.concatenate([[0.1], st_.step_times + 0.15])
    p, _, _ = st_.sample(mid)
    assert np.allclose(p, 1e-5 * np.array([0, 1, 2, 3, 4, 3, 2, 1, 0]), atol=1e-18)
    assert st_.end_time == pytest.approx(0.2 + 0.3 * 7)


def test_trajectory_adds_profiles_to_start_and_the_compiled_reference_matches_sample() -> None:
    start = np.array([0.01, -0.02, 1e-4, 0.0, 0.0, 0.05])
    traj = Trajectory(
        start,
        {
            "x": [Step(1e-4, 0.1), Trapezoid(0.02, 0.3, 3.6, 0.3, return_dwell=0.1)],
            "psi": [
                Staircase(math.radians(0.1), 3, 0.2, 0.1),
                Staircase(math.radians(0.01), 3, 0.2, 0.8),
            ],
            "z": [Hold(1e-5)],
        },
    )
    t = np.linspace(-0.5, 2.0, 2501)
    pos, vel, acc = traj.sample(t)
    assert pos.shape == vel.shape == acc.shape == (t.size, 6)
    p1, v1, a1 = np.empty(6), np.empty(6), np.empty(6)
    for i in range(0, t.size, 37):  # the loop's compiled lookup against the vectorised one
        reference(float(t[i]), traj.knots, traj.table, p1, v1, a1)
        assert np.allclose(p1, pos[i], atol=1e-15)
        assert np.allclose(v1, vel[i], atol=1e-15)
        assert np.allclose(a1, acc[i], atol=1e-15)
    assert np.allclose(pos[0], start + [0, 0, 1e-5, 0, 0, 0])
    assert pos[-1, 5] == pytest.approx(0.05 + math.radians(0.3) + math.radians(0.03))
    assert pos[-1, 0] == pytest.approx(0.01 + 1e-4)


def test_at_returns_fresh_arrays() -> None:
    traj = Trajectory(np.zeros(6), {"y": [Trapezoid(0.05, 0.3, 3.6)]})
    _, _, acc = traj.at(0.01)
    acc[:] = 99.0
    assert traj.at(0.01)[2][1] == pytest.approx(3.6)


def test_extrema_are_exact_bounds() -> None:
    traj = Trajectory(
        np.zeros(6),
        {"y": [Trapezoid(-0.05, 0.3, 3.6, 0.1, return_dwell=0.1)], "x": [Step(2e-5, 0.2)]},
    )
    ext = traj.extrema(t_end=2.0)
    pos, vel, acc = traj.sample(np.linspace(0.0, 2.0, 200001))
    assert np.allclose(ext.pos_min, pos.min(axis=0), atol=1e-12)
    assert np.allclose(ext.pos_max, pos.max(axis=0), atol=1e-12)
    assert np.allclose(ext.speed_max, np.abs(vel).max(axis=0), atol=1e-6)
    assert np.allclose(ext.accel_max, np.abs(acc).max(axis=0))
    # A window before the move sees only the rest pose.
    early = traj.extrema(t_end=0.05)
    assert not early.pos_min.any() and not early.speed_max.any()


def test_unknown_axis_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown axes"):
        Trajectory(np.zeros(6), {"w": [Hold(0.0)]})


moves = st.one_of(
    st.builds(
        Trapezoid,
        distance=st.floats(-0.1, 0.1).filter(lambda d: abs(d) > 1e-6),
        vmax=st.floats(0.001, 0.3),
        amax=st.floats(0.01, 3.6),
        t0=st.floats(0.0, 0.5),
        return_dwell=st.one_of(st.none(), st.floats(0.0, 0.3)),
    ),
    st.builds(
        lambda a, d, v, t0: Scan(a, a + d, v, 3.0, t0),
        st.floats(-0.05, 0.05),
        st.floats(0.01, 0.1),
        st.floats(0.001, 0.05),
        st.floats(0.0, 0.5),
    ),
)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(moves, min_size=1, max_size=3))
def test_position_is_integral_of_velocity_and_velocity_of_acceleration(profiles) -> None:
    traj = Trajectory(np.zeros(6), {"x": profiles})
    t = np.linspace(0.0, traj.end_time + 0.1, 20001)
    pos, vel, acc = traj.sample(t)
    dt = t[1] - t[0]
    p_int = pos[0, 0] + np.concatenate([[0.0], np.cumsum(0.5 * (vel[1:, 0] + vel[:-1, 0]) * dt)])
    v_int = np.concatenate([[0.0], np.cumsum(0.5 * (acc[1:, 0] + acc[:-1, 0]) * dt)])
    # The trapezoid rule is exact on linear pieces; at a knot the acceleration jumps by at
    # most 2*amax, which costs <= |jump|*dt**2/8 in position and <= |jump|*dt/2 in velocity.
    n_knots = sum(len(p.segments().starts) for p in profiles)
    jump = 2 * 3.6
    assert np.max(np.abs(p_int - pos[:, 0])) < n_knots * jump * dt**2 / 8 + 1e-12
    assert np.max(np.abs(v_int - vel[:, 0])) < n_knots * jump * dt / 2 + 1e-12
