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
        self._pts = [(float(px), float(py)) for px, py in a.points_m]

    def state(self, pose: np.ndarray) -> tuple[list[float], list[float], list[float]]:
        """Per armature: drive-axis coordinate s (m), gap z_a (m), and gain factor (N/A).

        Scalar code: three armatures, evaluated twice per sample in the simulation loop."""
        x, y, z, theta, phi, psi = pose.tolist()[:6] if isinstance(pose, np.ndarray) \
            else [float(v) for v in pose[:6]]
        c, sn = math.cos(psi), math.sin(psi)
        k = self.rig.armature.k_n_per_a * c
        g1, z0 = self.rig.gamma1, self.rig.z0_m
        coords, gaps, gains = [], [], []
        for (px, py), axis in zip(self._pts, self.axes):
            rx, ry = c * px - sn * py, sn * px + c * py
            gap = z0 + z + ry * theta - rx * phi
            coords.append(x + rx if axis == 0 else y + ry)
            gaps.append(gap)
            gains.append(k * math.exp(-g1 * gap))
        return coords, gaps, gains

    def armature_forces(self, pose: np.ndarray, currents: np.ndarray) -> np.ndarray:
        """Eq. 9 for each armature: [f_h1, f_z1, ..., f_z3] (N) from 9 phase currents (A)."""
        s, _, gain = self.state(pose)
        out = np.empty(6)
        r3 = 1.0 / math.sqrt(3.0)
        cur = [float(v) for v in currents]
        for j in range(3):
            ia, ib, ic = cur[3 * j], cur[3 * j + 1], cur[3 * j + 2]
            d = (2.0 * ia - ib - ic) / 3.0  # T [ia ib ic] (eq. 9)
            q = (ib - ic) * r3
            a = self.rig.gamma1 * s[j]
            ca, sa = math.cos(a), math.sin(a)
            out[2 * j] = gain[j] * (ca * d + sa * q)  # R(a) [d q]
            out[2 * j + 1] = gain[j] * (-sa * d + ca * q)
        return out

    def wrench(self, pose: np.ndarray, currents: np.ndarray) -> np.ndarray:
        """World-frame wrench about the centre of mass (torque = r x f)."""
        f = self.armature_forces(pose, currents)
        c, sn = math.cos(float(pose[5])), math.sin(float(pose[5]))
        h = self.h
        fx = fy = fz = tx = ty = tz = 0.0
        for j, ((px, py), axis) in enumerate(zip(self._pts, self.axes)):
            rx, ry = c * px - sn * py, sn * px + c * py
            fh, fv = float(f[2 * j]), float(f[2 * j + 1])
            if axis == 0:  # r x (fh, 0, 0) = (0, r_z fh, -r_y fh), r_z = -h
                fx += fh
                ty -= h * fh
                tz -= ry * fh
            else:  # r x (0, fh, 0) = (-r_z fh, 0, r_x fh)
                fy += fh
                tx += h * fh
                tz += rx * fh
            fz += fv  # r x (0, 0, fv) = (r_y fv, -r_x fv, 0)
            tx += ry * fv
            ty -= rx * fv
        return np.array([fx, fy, fz, tx, ty, tz])
