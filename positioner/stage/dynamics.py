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

import numpy as np
from numba import njit

from .params import RigParams
from .zoh import zoh_terms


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


# compiled for the simulator and the observer; the formula is in stage/zoh.py
zoh = njit(cache=True, error_model="numpy")(zoh_terms)


class RigidBody:
    """Exact ZOH stepping of the six decoupled axes, for callers that hold arrays (the
    simulator steps its own state with the same ``zoh``)."""

    def __init__(self, rig: RigParams) -> None:
        self.inertia, self.stiffness, self.damping = axis_coefficients(rig)

    def step(self, q: np.ndarray, dq: np.ndarray, wrench: np.ndarray, dt: float) -> tuple[
            np.ndarray, np.ndarray]:
        if dt <= 0.0:
            return q, dq
        q_new, dq_new = np.empty(6), np.empty(6)
        for i in range(6):
            p00, p01, p10, p11, g0, g1 = zoh(self.inertia[i], self.stiffness[i],
                                             self.damping[i], dt)
            q_new[i] = p00 * q[i] + p01 * dq[i] + g0 * wrench[i]
            dq_new[i] = p10 * q[i] + p11 * dq[i] + g1 * wrench[i]
        return q_new, dq_new

    def derivative(self, q: np.ndarray, dq: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """Acceleration (the plant's right-hand side), for tests of the closed forms."""
        return (wrench - self.stiffness * q - self.damping * dq) / self.inertia
