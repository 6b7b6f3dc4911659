"""6-DOF rigid-body dynamics of the platen, eqs. 10-12, integrated exactly.

Each axis is a linear second-order system with the wrench held constant over a step::

    M x'' = f_x,  M y'' = f_y,  I_zz psi'' = M_oz                           (10)
    M z'' = f_z - K_z z                                                      (11)
    I_xx theta'' = M_ox - K_theta theta,  I_yy phi'' = M_oy - K_phi phi      (12)

plus (assumed) viscous damping of the air film. The zero-order-hold solution of a linear
system is exact, so the integration step is set by how fast the wrench changes (commutation,
the command arriving at t_k + d), not by stability.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.linalg import expm

from .params import RigParams


def axis_coefficients(rig: RigParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per axis (x, y, z, theta, phi, psi): inertia, stiffness and damping."""
    d = rig.disturbance
    m = rig.mass_kg
    ixx, iyy, izz = rig.inertia
    inertia = np.array([m, m, m, ixx, iyy, izz])
    stiffness = np.array([0.0, 0.0, rig.k_z, rig.k_theta, rig.k_phi, 0.0])
    zeta = d.vertical_damping_ratio
    damping = np.array([
        d.damping_n_s_per_m, d.damping_n_s_per_m, 2 * zeta * math.sqrt(rig.k_z * m),
        2 * zeta * math.sqrt(rig.k_theta * ixx), 2 * zeta * math.sqrt(rig.k_phi * iyy),
        d.damping_nm_s_per_rad,
    ])
    return inertia, stiffness, damping


@lru_cache(maxsize=64)
def _discretise(inertia: tuple[float, ...], stiffness: tuple[float, ...],
                damping: tuple[float, ...], dt_ns: int) -> tuple[np.ndarray, np.ndarray]:
    dt = dt_ns * 1e-9
    phi = np.empty((6, 2, 2))
    gam = np.empty((6, 2))
    for i, (m, k, c) in enumerate(zip(inertia, stiffness, damping)):
        a = np.array([[0.0, 1.0, 0.0], [-k / m, -c / m, 1.0 / m], [0.0, 0.0, 0.0]])
        e = expm(a * dt)
        phi[i] = e[:2, :2]
        gam[i] = e[:2, 2]
    return phi, gam


class RigidBody:
    """Exact ZOH stepping of the six decoupled axes. State: q (6) and dq (6)."""

    def __init__(self, rig: RigParams) -> None:
        inertia, stiffness, damping = axis_coefficients(rig)
        self._key = (tuple(inertia), tuple(stiffness), tuple(damping))
        # per step length (ns), per axis: the ZOH coefficients (phi00, phi01, gam0, phi10,
        # phi11, gam1) as floats, for step_values
        self._lists: dict[int, list[tuple[float, ...]]] = {}

    def step(self, q: np.ndarray, dq: np.ndarray, wrench: np.ndarray, dt: float) -> tuple[
            np.ndarray, np.ndarray]:
        if dt <= 0.0:
            return q, dq
        phi, gam = _discretise(*self._key, int(round(dt * 1e9)))  # cached per step length
        q_new = phi[:, 0, 0] * q + phi[:, 0, 1] * dq + gam[:, 0] * wrench
        dq_new = phi[:, 1, 0] * q + phi[:, 1, 1] * dq + gam[:, 1] * wrench
        return q_new, dq_new

    def step_values(self, q: list[float], dq: list[float], wrench: list[float],
                    dt: float) -> tuple[list[float], list[float]]:
        """``step`` on lists of six floats (the simulator's per-sample path): the same
        arithmetic, term by term, without numpy calls on six-element arrays."""
        if dt <= 0.0:
            return q, dq
        dt_ns = int(round(dt * 1e9))  # noqa: RUF046 (an int even for numpy scalars on numpy 1.x)
        axes = self._lists.get(dt_ns)
        if axes is None:
            phi, gam = _discretise(*self._key, dt_ns)
            axes = self._lists[dt_ns] = list(zip(
                phi[:, 0, 0].tolist(), phi[:, 0, 1].tolist(), gam[:, 0].tolist(),
                phi[:, 1, 0].tolist(), phi[:, 1, 1].tolist(), gam[:, 1].tolist()))
        q_new, dq_new = [], []
        for (p00, p01, g0, p10, p11, g1), x, v, f in zip(axes, q, dq, wrench):
            q_new.append(p00 * x + p01 * v + g0 * f)
            dq_new.append(p10 * x + p11 * v + g1 * f)
        return q_new, dq_new

    def derivative(self, q: np.ndarray, dq: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """Acceleration (the plant's right-hand side), for tests of the closed forms."""
        (inertia, stiffness, damping) = (np.array(k) for k in self._key)
        return (wrench - stiffness * q - damping * dq) / inertia
