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
        self.x = np.zeros(3)
        self.u1 = 0.0
        self.primed = False

    def reset(self, q: float) -> None:
        self.x = np.array([q, 0.0, 0.0])
        self.u1 = 0.0
        self.primed = True

    def update(self, y: float) -> float:
        """Correct with the measurement of this sample; returns the filtered position."""
        if not self.primed:
            self.reset(y)
        self.x = self.x + self.gain * (y - self.x[0])
        return float(self.x[0])

    def predict(self, u: float) -> None:
        """Propagate to the next sample with the force commanded from this sample."""
        self.x = self.A @ self.x + self.g0 * u + self.g1 * self.u1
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
        out = np.array(pose, dtype=float)
        for ax, obs in zip(self.AXES, self.axes):
            out[ax] = obs.update(float(pose[ax]))
        return out

    def predict(self, wrench: np.ndarray) -> None:
        for obs, u in zip(self.axes, (wrench[0], wrench[1], wrench[5])):
            obs.predict(float(u))
