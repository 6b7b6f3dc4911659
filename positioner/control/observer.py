"""Estimation beyond the paper: a steady-state Kalman filter on x, y and psi.

Each horizontal axis is modelled as the controller knows it (eq. 10 with the command
reaching the armatures d after the sample) plus an unknown force w that wanders as a random
walk (air-bearing and cable forces, model error)::

    [q v w]_k+1 = Phi [q v w]_k + G0 u_k + G1 u_k-1,   y_k = q_k + noise

Because the filter predicts with the force actually commanded, its estimate responds to the
command exactly as the plant does and the measurement noise enters only through the filter:
the step response of the loop is the paper's while the noise fed back is smaller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm, solve_discrete_are


@dataclass(frozen=True)
class ObserverTuning:
    meas_sigma: float  # rms noise of the decoded position (m or rad)
    force_walk: float  # rms change of the unknown force per sample (N or N m)


def _ct(inertia: float, damping: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([[0.0, 1.0, 0.0], [0.0, -damping / inertia, 1.0 / inertia], [0.0, 0.0, 0.0]])
    e = expm(a * t)
    return e[:2, :2], e[:2, 2]


class AxisObserver:
    def __init__(self, inertia: float, damping: float, period: float, delay: float,
                 tuning: ObserverTuning) -> None:
        phi, gam_t = _ct(inertia, damping, period)
        phi_b, gam_b = _ct(inertia, damping, period - delay)
        _, gam_d = _ct(inertia, damping, delay)
        self.A = np.zeros((3, 3))
        self.A[:2, :2] = phi
        self.A[:2, 2] = gam_t
        self.A[2, 2] = 1.0
        self.g0 = np.array([*gam_b, 0.0])
        self.g1 = np.array([*(phi_b @ gam_d), 0.0])
        c = np.array([[1.0, 0.0, 0.0]])
        q = np.diag([0.0, 0.0, tuning.force_walk ** 2])
        r = np.array([[tuning.meas_sigma ** 2]])
        p = solve_discrete_are(self.A.T, c.T, q, r)
        self.gain = (p @ c.T / (c @ p @ c.T + r)).ravel()  # current-estimator (a posteriori)
        # the same matrices as plain floats for the per-sample update and prediction
        self._a = tuple(tuple(row) for row in self.A.tolist())
        self._g0 = tuple(self.g0.tolist())
        self._g1 = tuple(self.g1.tolist())
        self._k = tuple(self.gain.tolist())
        self._x = (0.0, 0.0, 0.0)  # [q, v, w]
        self.u1 = 0.0
        self.primed = False

    @property
    def x(self) -> np.ndarray:
        """The state [q, v, w] (a copy)."""
        return np.array(self._x)

    @x.setter
    def x(self, value: np.ndarray) -> None:
        q, v, w = (float(e) for e in value)
        self._x = (q, v, w)

    def reset(self, q: float) -> None:
        self._x = (float(q), 0.0, 0.0)
        self.u1 = 0.0
        self.primed = True

    def update(self, y: float) -> float:
        """Correct with the measurement of this sample; returns the filtered position."""
        if not self.primed:
            self.reset(y)
        q, v, w = self._x
        k0, k1, k2 = self._k
        r = float(y) - q
        q = q + k0 * r
        self._x = (q, v + k1 * r, w + k2 * r)
        return q

    def predict(self, u: float) -> None:
        """Propagate to the next sample with the force commanded from this sample:
        x = A x + g0 u + g1 u_k-1, written out on floats (3x3: numpy costs more than the
        arithmetic). numpy's matrix product may fuse multiply-adds, so this can differ from
        ``A @ x`` in the last bit."""
        q, v, w = self._x
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self._a
        (b0, b1, b2), (c0, c1, c2), u1 = self._g0, self._g1, self.u1
        self._x = (a00 * q + a01 * v + a02 * w + b0 * u + c0 * u1,
                   a10 * q + a11 * v + a12 * w + b1 * u + c1 * u1,
                   a20 * q + a21 * v + a22 * w + b2 * u + c2 * u1)
        self.u1 = u


class PlanarObserver:
    """x, y and psi observers; z, theta, phi come from the lasers, which need no filter."""

    AXES = (0, 1, 5)

    def __init__(self, inertias: tuple[float, float, float],
                 dampings: tuple[float, float, float], period: float, delay: float,
                 tunings: tuple[ObserverTuning, ObserverTuning, ObserverTuning]) -> None:
        self.axes = [AxisObserver(m, c, period, delay, t)
                     for m, c, t in zip(inertias, dampings, tunings)]

    def reset(self, pose: np.ndarray) -> None:
        for ax, obs in zip(self.AXES, self.axes):
            obs.reset(float(pose[ax]))

    def update(self, pose: np.ndarray) -> np.ndarray:
        return np.array(self.update_f(np.asarray(pose, dtype=float).tolist()))

    def update_f(self, pose: list[float]) -> list[float]:
        """``update`` on a list of six floats; returns a new list."""
        ox, oy, opsi = self.axes
        x, y, z, theta, phi, psi = pose
        return [ox.update(x), oy.update(y), z, theta, phi, opsi.update(psi)]

    def predict(self, wrench: np.ndarray) -> None:
        self.predict_f([float(u) for u in wrench[:6]])

    def predict_f(self, wrench: list[float]) -> None:
        """``predict`` with the wrench as a list of six floats."""
        ox, oy, opsi = self.axes
        ox.predict(wrench[0])
        oy.predict(wrench[1])
        opsi.predict(wrench[5])
