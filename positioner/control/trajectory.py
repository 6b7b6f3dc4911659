"""Reference trajectories for the six axes (pure numpy; SI units: m, rad, s).

Every profile is a piecewise constant-acceleration curve: a sorted list of segment starts
(the first at -inf) with the position, velocity and acceleration at each start. Profiles on
one axis add up; a :class:`Trajectory` merges all of them into one table of segments over the
union of break points, so evaluating it (``reference``, compiled) is a binary search plus one
quadratic per axis.

The shapes follow the experiments of Section V of Yu & Kim (2010): steps (Fig. 4), staircases
(Fig. 5, "resolution better than 10 um"), constant-velocity scans at 8 mm/s (Fig. 6(b)) and a
trapezoidal velocity profile reaching 0.3 m/s at 3.6 m/s^2 (Fig. 7).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from positioner.stage.limits import AXES


@dataclass(frozen=True)
class Segments:
    """Piecewise constant-acceleration curve: segment ``k`` starts at ``starts[k]``.

    ``starts[0]`` is ``-inf`` and that first segment is at rest (``v[0] == a[0] == 0``).
    Within segment ``k``: ``pos = p[k] + v[k]*tau + a[k]*tau**2/2`` with ``tau = t - starts[k]``.
    Evaluation is right-continuous at each start (a step takes its new value at ``t0``).
    """

    starts: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray

    @staticmethod
    def build(rows: Sequence[tuple[float, float, float, float]], before: float) -> Segments:
        """Segments from ``before`` (the value at rest before the first row) and rows
        ``(start, p, v, a)`` in increasing start order; zero-length segments are dropped."""
        starts, p, v, a = [-math.inf], [before], [0.0], [0.0]
        for t_k, p_k, v_k, a_k in rows:
            if t_k < starts[-1]:
                raise ValueError(f"segment starts must increase, got {t_k} after {starts[-1]}")
            if t_k == starts[-1]:
                for col in (starts, p, v, a):
                    col.pop()
            for col, value in ((starts, t_k), (p, p_k), (v, v_k), (a, a_k)):
                col.append(value)
        return Segments(np.array(starts), np.array(p), np.array(v), np.array(a))

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pos, vel, acc) at times ``t`` (any shape)."""
        t = np.asarray(t, dtype=float)
        k = np.searchsorted(self.starts, t, side="right") - 1
        k = np.maximum(k, 0)
        tau = np.where(k == 0, 0.0, t - self.starts[k])
        v, a = self.v[k], self.a[k]
        return self.p[k] + v * tau + 0.5 * a * tau * tau, v + a * tau, a.copy()


class Profile(Protocol):
    """One reference shape on one axis, as an offset from the trajectory's start pose."""

    @property
    def end_time(self) -> float:
        """Time (s) after which the profile is constant."""
        ...

    def segments(self) -> Segments: ...

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


class _SegmentsMixin:
    def segments(self) -> Segments:  # pragma: no cover - overridden
        raise NotImplementedError

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pos, vel, acc), each the shape of ``t``."""
        return self.segments().sample(t)

    @property
    def end_time(self) -> float:
        starts = self.segments().starts
        return float(starts[-1]) if len(starts) > 1 else 0.0


def _move_rows(
    t0: float, p0: float, distance: float, vmax: float, amax: float
) -> tuple[list[tuple[float, float, float, float]], float]:
    """Rows of a rest-to-rest move of signed ``distance`` with trapezoidal velocity.

    Accelerate at ``amax`` to ``vmax``, cruise, decelerate at ``amax``. A move shorter than
    ``vmax**2/amax`` never reaches ``vmax`` (triangular profile). Returns (rows, end time).
    Knot positions are computed in closed form, and the final one is exactly ``p0+distance``.
    """
    if vmax <= 0 or amax <= 0:
        raise ValueError(f"speed and acceleration must be > 0, got {vmax}, {amax}")
    s = math.copysign(1.0, distance)
    d = abs(distance)
    if d == 0.0:
        return [], t0
    t_acc = vmax / amax
    if d >= vmax * t_acc:
        v_peak, t_cruise = vmax, (d - vmax * t_acc) / vmax
    else:
        t_acc = math.sqrt(d / amax)
        v_peak, t_cruise = amax * t_acc, 0.0
    d_acc = 0.5 * amax * t_acc * t_acc
    t1, t2 = t0 + t_acc, t0 + t_acc + t_cruise
    t3 = t2 + t_acc
    rows = [
        (t0, p0, 0.0, s * amax),
        (t1, p0 + s * d_acc, s * v_peak, 0.0),
        (t2, p0 + s * (d_acc + v_peak * t_cruise), s * v_peak, -s * amax),
        (t3, p0 + distance, 0.0, 0.0),
    ]
    return rows, t3


@dataclass(frozen=True)
class Hold(_SegmentsMixin):
    """Constant offset ``value`` (m or rad) at all times."""

    value: float = 0.0

    def segments(self) -> Segments:
        return Segments.build([], before=self.value)


@dataclass(frozen=True)
class Step(_SegmentsMixin):
    """Ideal step of ``amplitude`` at ``t0`` (Fig. 4: 100 um in x, 20 um in y).

    The reference jumps; velocity and acceleration stay zero (the impulse is not represented).
    """

    amplitude: float
    t0: float = 0.0

    def segments(self) -> Segments:
        return Segments.build([(self.t0, self.amplitude, 0.0, 0.0)], before=0.0)


@dataclass(frozen=True)
class Staircase(_SegmentsMixin):
    """``n`` steps of ``height`` every ``dwell`` s from ``t0``; with ``back_down`` the same
    ``n`` steps down again, one ``dwell`` after the top, ending at 0 (Section V, Fig. 5)."""

    height: float
    n: int
    dwell: float
    t0: float = 0.0
    back_down: bool = False

    def __post_init__(self) -> None:
        if self.n < 1 or self.dwell <= 0:
            raise ValueError(f"staircase needs n >= 1 and dwell > 0, got {self.n}, {self.dwell}")

    @property
    def step_times(self) -> np.ndarray:
        """Times (s) of every step, up and (if any) down."""
        count = 2 * self.n if self.back_down else self.n
        return self.t0 + self.dwell * np.arange(count)

    @property
    def levels(self) -> np.ndarray:
        """Level (m or rad) before the first step, then after each step."""
        up = self.height * np.arange(self.n + 1)
        return np.concatenate([up, up[-2::-1]]) if self.back_down else up

    def segments(self) -> Segments:
        rows = [(float(t), float(p), 0.0, 0.0) for t, p in zip(self.step_times, self.levels[1:])]
        return Segments.build(rows, before=0.0)


@dataclass(frozen=True)
class Scan(_SegmentsMixin):
    """Constant-velocity move from ``start`` to ``end`` at ``speed`` from ``t0`` (Fig. 6(b):
    8 mm/s), blended in and out at constant ``accel`` so the reference is C1; then holds.

    ``start``/``end`` are offsets from the trajectory's start pose; before ``t0`` it holds
    ``start``. Refuses a scan too short to reach ``speed`` (it would not be a scan).
    """

    start: float
    end: float
    speed: float
    accel: float
    t0: float = 0.0

    def __post_init__(self) -> None:
        if self.speed <= 0 or self.accel <= 0:
            raise ValueError(f"scan speed and accel must be > 0, got {self.speed}, {self.accel}")
        if abs(self.end - self.start) < self.speed**2 / self.accel:
            raise ValueError(
                f"scan of {abs(self.end - self.start)} is shorter than the blends "
                f"speed**2/accel = {self.speed**2 / self.accel}: raise accel or lower speed"
            )

    def segments(self) -> Segments:
        rows, _ = _move_rows(self.t0, self.start, self.end - self.start, self.speed, self.accel)
        return Segments.build(rows, before=self.start)


@dataclass(frozen=True)
class Trapezoid(_SegmentsMixin):
    """Move of signed ``distance`` with trapezoidal velocity (``vmax``, ``amax``) from ``t0``;
    with ``return_dwell`` set, moves back to 0 that many seconds after arriving (Fig. 7:
    0.3 m/s at 3.6 m/s^2). Too short a move to reach ``vmax`` becomes triangular."""

    distance: float
    vmax: float
    amax: float
    t0: float = 0.0
    return_dwell: float | None = None

    def __post_init__(self) -> None:
        if self.vmax <= 0 or self.amax <= 0:
            raise ValueError(f"trapezoid vmax and amax must be > 0, got {self.vmax}, {self.amax}")
        if self.return_dwell is not None and self.return_dwell < 0:
            raise ValueError(f"return_dwell must be >= 0, got {self.return_dwell}")

    @property
    def peak_speed(self) -> float:
        """Cruise speed reached: ``vmax``, or less for a triangular profile."""
        return min(self.vmax, math.sqrt(abs(self.distance) * self.amax))

    def segments(self) -> Segments:
        rows, t_end = _move_rows(self.t0, 0.0, self.distance, self.vmax, self.amax)
        if self.return_dwell is not None:
            back, _ = _move_rows(
                t_end + self.return_dwell, self.distance, -self.distance, self.vmax, self.amax
            )
            rows = rows + back
        return Segments.build(rows, before=0.0)


@dataclass(frozen=True)
class Extrema:
    """Per-axis bounds of a trajectory over a time window (arrays of 6, SI)."""

    pos_min: np.ndarray
    pos_max: np.ndarray
    speed_max: np.ndarray
    accel_max: np.ndarray


class Trajectory:
    """Six-axis reference: ``start`` pose (6, SI; order x, y, z, theta, phi, psi) plus the
    sum of each axis's profiles."""

    __slots__ = ("_a", "_knots", "_p", "_v", "end_time", "profiles", "start", "table")

    def __init__(self, start: np.ndarray, profiles: Mapping[str, Sequence[Profile]]) -> None:
        self.start = np.asarray(start, dtype=float).reshape(6).copy()
        unknown = set(profiles) - set(AXES)
        if unknown:
            raise ValueError(f"unknown axes {sorted(unknown)}; axes are {AXES}")
        self.profiles = {ax: tuple(profiles.get(ax, ())) for ax in AXES}
        per_axis = {ax: [p.segments() for p in ps] for ax, ps in self.profiles.items()}
        finite = [s.starts[1:] for segs in per_axis.values() for s in segs]
        knots = np.unique(np.concatenate([np.empty(0), *finite]))
        self.end_time = float(knots[-1]) if knots.size else 0.0
        knots = np.concatenate([[-math.inf], knots])
        # Each profile is one quadratic within a merged segment: sum their values at its start.
        eval_at = knots.copy()
        eval_at[0] = knots[1] - 1.0 if knots.size > 1 else 0.0  # any time in the rest segment
        p = np.tile(self.start, (knots.size, 1))
        v = np.zeros_like(p)
        a = np.zeros_like(p)
        for i, ax in enumerate(AXES):
            for seg in per_axis[ax]:
                pi, vi, ai = seg.sample(eval_at)
                p[:, i] += pi
                v[:, i] += vi
                a[:, i] += ai
        v[0], a[0] = 0.0, 0.0
        self._knots = knots
        self._p, self._v, self._a = p, v, a
        # per segment, [p 6, v 6, a 6]: what the compiled ``reference`` evaluates
        self.table = np.ascontiguousarray(np.hstack([p, v, a]))

    @property
    def knots(self) -> np.ndarray:
        """Segment starts (the first is -inf)."""
        return self._knots

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pos, vel, acc), each of shape ``(N, 6)`` for ``N`` times ``t``."""
        t = np.asarray(t, dtype=float).reshape(-1)
        k = np.maximum(np.searchsorted(self._knots, t, side="right") - 1, 0)
        tau = np.where(k == 0, 0.0, t - self._knots[k])[:, None]
        v, a = self._v[k], self._a[k]
        return self._p[k] + v * tau + 0.5 * a * tau * tau, v + a * tau, a

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pos[6], vel[6], acc[6]) at one time (the loop's own is the compiled
        ``control.reference.reference`` over ``knots`` and ``table``)."""
        p, v, a = self.sample(np.array([float(t)]))
        return p[0], v[0], a[0]

    def extrema(self, t_end: float, t_start: float = 0.0) -> Extrema:
        """Exact bounds of position, |velocity| and |acceleration| over [t_start, t_end].

        Position is quadratic within a segment, so its extremes lie at segment ends or at the
        vertex where the velocity crosses zero; velocity is linear, so at segment ends.
        """
        knots = self._knots
        lo = np.maximum(knots, t_start)
        hi = np.minimum(np.append(knots[1:], math.inf), t_end)
        keep = lo <= hi
        lo, hi = lo[keep], hi[keep]
        p, v, a = self._p[keep], self._v[keep], self._a[keep]
        base = np.where(np.isfinite(knots[keep]), knots[keep], lo)[:, None]
        tau0 = np.broadcast_to(lo[:, None] - base, p.shape)
        tau1 = np.broadcast_to(hi[:, None] - base, p.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            tau_v = np.where(a != 0, -v / a, tau0)
        tau_v = np.clip(tau_v, tau0, tau1)
        taus = np.stack([tau0, tau1, tau_v])
        pos = p + v * taus + 0.5 * a * taus * taus
        vel = v + a * np.stack([tau0, tau1])
        return Extrema(
            pos_min=pos.min(axis=(0, 1)),
            pos_max=pos.max(axis=(0, 1)),
            speed_max=np.abs(vel).max(axis=(0, 1)),
            accel_max=np.abs(a).max(axis=0),
        )
