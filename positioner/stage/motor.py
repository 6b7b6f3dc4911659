"""Planar-motor armatures: the force law of eq. 9 and the wrench they put on the platen.

Eq. 9 per armature, with s its position along its drive axis and z_a its own air gap::

    [f_h, f_z] = K e^(-gamma1 z_a) R(gamma1 s) T [i_A, i_B, i_C]
    R(a) = [[cos a, sin a], [-sin a, cos a]],  T = [[2/3, -1/3, -1/3], [0, 1/sqrt3, -1/sqrt3]]

K = 1/2 mu0 M0 eta0 Nm G (Table I, Section IV). The paper writes e^(-gamma1 z0); the simulator
uses the actual gap, which is what makes the measured-z inversion of the allocation matter.
assumed: a platen rotated by psi keeps pushing along the world axis of its magnet array, with
the coil's effective length (and so K) reduced by cos(psi).
"""

from __future__ import annotations

import math

import numpy as np

from .params import RigParams
from .sensors import body_points_world

T_CLARKE = np.array([[2.0 / 3.0, -1.0 / 3.0, -1.0 / 3.0],
                     [0.0, 1.0 / math.sqrt(3.0), -1.0 / math.sqrt(3.0)]])


def rotation(a: float) -> np.ndarray:
    return np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])


class ArmatureGeometry:
    """Where the armatures are and how their forces map to a wrench about the centre of mass."""

    def __init__(self, rig: RigParams) -> None:
        self.rig = rig
        a = rig.armature
        self.points = np.asarray(a.points_m, dtype=float)
        self.axes = tuple(a.drive_axes)
        self.h = a.cm_height_m

    def state(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per armature: drive-axis coordinate s (m), gap z_a (m), and gain factor."""
        xw, yw, gap = body_points_world(pose, self.points, self.rig.z0_m)
        s = np.where(np.asarray(self.axes) == 0, xw, yw)
        gain = self.rig.armature.k_n_per_a * np.exp(-self.rig.gamma1 * gap) * math.cos(pose[5])
        return s, gap, gain

    def wrench_matrix(self, pose: np.ndarray) -> np.ndarray:
        """6x6 map from [f_h1, f_z1, f_h2, f_z2, f_h3, f_z3] to the world-frame wrench
        [Fx, Fy, Fz, Tx, Ty, Tz] about the centre of mass (torque = r x f, r from the
        centre of mass to the armature, which lies cm_height below it)."""
        psi = float(pose[5])
        c, s = math.cos(psi), math.sin(psi)
        h = self.h
        m = np.zeros((6, 6))
        for j in range(3):
            px, py = self.points[j]
            rx, ry = c * px - s * py, s * px + c * py
            col = 2 * j
            if self.axes[j] == 0:  # f along x: r x ex = (0, r_z, -r_y)
                m[0, col] = 1.0
                m[4, col] = -h
                m[5, col] = -ry
            else:  # f along y: r x ey = (-r_z, 0, r_x)
                m[1, col] = 1.0
                m[3, col] = h
                m[5, col] = rx
            m[2, col + 1] = 1.0  # f along z: r x ez = (r_y, -r_x, 0)
            m[3, col + 1] = ry
            m[4, col + 1] = -rx
        return m

    def armature_forces(self, pose: np.ndarray, currents: np.ndarray) -> np.ndarray:
        """Eq. 9 for each armature: [f_h1, f_z1, ..., f_z3] (N) from 9 phase currents (A)."""
        s, _, gain = self.state(pose)
        out = np.empty(6)
        for j in range(3):
            out[2 * j:2 * j + 2] = gain[j] * (rotation(self.rig.gamma1 * s[j])
                                              @ (T_CLARKE @ currents[3 * j:3 * j + 3]))
        return out

    def wrench(self, pose: np.ndarray, currents: np.ndarray) -> np.ndarray:
        return self.wrench_matrix(pose) @ self.armature_forces(pose, currents)
