"""Estimation beyond the paper: a steady-state Kalman filter on x, y and psi.

Each horizontal axis is modelled as the controller knows it (eq. 10 with the command
reaching the armatures d after the sample) plus an unknown force w that wanders as a random
walk (air-bearing and cable forces, model error)::

    [q v w]_k+1 = Phi [q v w]_k + G0 u_k + G1 u_k-1,   y_k = q_k + noise

Because the filter predicts with the force actually commanded, its estimate responds to the
command exactly as the plant does and the measurement noise enters only through the filter:
the step response of the loop is the paper's while the noise fed back is smaller.

The filter's matrices are set up here (the plant's ZOH is ``stage.dynamics.zoh``, the gain
from the discrete Riccati equation); ``observer_update`` and ``observer_predict`` run it, in
the controller's compiled loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from positioner.stage.dynamics import zoh

AXES = (0, 1, 5)  # x, y, psi; z, theta, phi come from the lasers, which need no filter
# per axis, the terms: A (3x3, row by row), g0 (3), g1 (3), the gain K (3)
TERMS = 18
# per axis, the state: [q, v, w], the previous command, primed (0/1)
STATE = 5


@dataclass(frozen=True)
class ObserverTuning:
    meas_sigma: float  # rms noise of the decoded position (m or rad)
    force_walk: float  # rms change of the unknown force per sample (N or N m)


def _phi_gam(inertia: float, damping: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    p00, p01, p10, p11, g0, g1 = zoh(inertia, 0.0, damping, t)
    return np.array([[p00, p01], [p10, p11]]), np.array([g0, g1])


def axis_terms(inertia: float, damping: float, period: float, delay: float,
               tuning: ObserverTuning) -> np.ndarray:
    """One axis's filter: (TERMS,) = A, g0, g1, K."""
    phi, gam_t = _phi_gam(inertia, damping, period)
    phi_b, gam_b = _phi_gam(inertia, damping, period - delay)
    _, gam_d = _phi_gam(inertia, damping, delay)
    a = np.zeros((3, 3))
    a[:2, :2] = phi
    a[:2, 2] = gam_t
    a[2, 2] = 1.0
    g0 = np.array([*gam_b, 0.0])
    g1 = np.array([*(phi_b @ gam_d), 0.0])
    c = np.array([[1.0, 0.0, 0.0]])
    q = np.diag([0.0, 0.0, tuning.force_walk ** 2])
    r = np.array([[tuning.meas_sigma ** 2]])
    from scipy.linalg import solve_discrete_are  # here: a source node imports this module,
    # never solves, and would pay scipy.linalg's import at its start-up

    p = solve_discrete_are(a.T, c.T, q, r)
    gain = (p @ c.T / (c @ p @ c.T + r)).ravel()  # current-estimator (a posteriori)
    return np.concatenate([a.ravel(), g0, g1, gain])


def planar_terms(inertias: tuple[float, float, float], dampings: tuple[float, float, float],
                 period: float, delay: float,
                 tunings: tuple[ObserverTuning, ObserverTuning, ObserverTuning]) -> np.ndarray:
    """(3, TERMS): the x, y and psi filters."""
    return np.array([axis_terms(m, c, period, delay, t)
                     for m, c, t in zip(inertias, dampings, tunings)])


@njit(cache=True, error_model="numpy")
def axis_update(terms: np.ndarray, state: np.ndarray, y: float) -> float:
    """Correct one axis with this sample's measurement; returns the filtered position."""
    if state[4] == 0.0:  # not primed: start at the measurement, at rest
        state[0], state[1], state[2], state[3], state[4] = y, 0.0, 0.0, 0.0, 1.0
    r = y - state[0]
    state[0] += terms[15] * r
    state[1] += terms[16] * r
    state[2] += terms[17] * r
    return state[0]


@njit(cache=True, error_model="numpy")
def axis_predict(terms: np.ndarray, state: np.ndarray, u: float) -> None:
    """Propagate one axis to the next sample with the force commanded from this one:
    x = A x + g0 u + g1 u_k-1."""
    q, v, w, u1 = state[0], state[1], state[2], state[3]
    state[0] = terms[0] * q + terms[1] * v + terms[2] * w + terms[9] * u + terms[12] * u1
    state[1] = terms[3] * q + terms[4] * v + terms[5] * w + terms[10] * u + terms[13] * u1
    state[2] = terms[6] * q + terms[7] * v + terms[8] * w + terms[11] * u + terms[14] * u1
    state[3] = u


@njit(cache=True, error_model="numpy")
def observer_update(terms: np.ndarray, state: np.ndarray, pose: np.ndarray,
                    out: np.ndarray) -> None:
    """The estimate (6) from a decoded pose: x, y, psi filtered, z, theta, phi as decoded."""
    out[:] = pose
    for k in range(3):
        out[AXES[k]] = axis_update(terms[k], state[k], pose[AXES[k]])


@njit(cache=True, error_model="numpy")
def observer_predict(terms: np.ndarray, state: np.ndarray, wrench: np.ndarray) -> None:
    for k in range(3):
        axis_predict(terms[k], state[k], wrench[AXES[k]])


class AxisObserver:
    """One axis's filter, for callers that hold arrays (the controller runs all three in its
    compiled loop)."""

    def __init__(self, inertia: float, damping: float, period: float, delay: float,
                 tuning: ObserverTuning) -> None:
        self.terms = axis_terms(inertia, damping, period, delay, tuning)
        self.state = np.zeros(STATE)

    @property
    def A(self) -> np.ndarray:
        return self.terms[0:9].reshape(3, 3).copy()

    @property
    def gain(self) -> np.ndarray:
        return self.terms[15:18].copy()

    @property
    def x(self) -> np.ndarray:
        """The state [q, v, w] (a copy)."""
        return self.state[0:3].copy()

    def reset(self, q: float) -> None:
        self.state[:] = (float(q), 0.0, 0.0, 0.0, 1.0)

    def update(self, y: float) -> float:
        return float(axis_update(self.terms, self.state, float(y)))

    def predict(self, u: float) -> None:
        axis_predict(self.terms, self.state, float(u))
