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


_F64 = np.dtype(np.float64)


def floats(v: np.ndarray | list[float], n: int | None = None) -> list[float]:
    """The first ``n`` (default all) entries of a float array or sequence as Python floats."""
    if type(v) is np.ndarray and v.dtype is _F64:  # the common case, checked cheaply
        out = v.tolist()
    else:
        out = [float(x) for x in v]
    return out if n is None else out[:n]


class ArmatureGeometry:
    """Where the armatures are and how their forces map to a wrench about the centre of mass.

    Scalar code throughout: three armatures, evaluated twice per sample in the simulation loop
    and once more per sample by the controller's allocation, where numpy on arrays this small
    costs several times more than plain floats."""

    def __init__(self, rig: RigParams) -> None:
        self.rig = rig
        a = rig.armature
        self.points = np.asarray(a.points_m, dtype=float)
        self.axes = tuple(a.drive_axes)
        self.h = a.cm_height_m
        self._pts = [(float(px), float(py)) for px, py in a.points_m]
        # per armature: platen-frame point, drive axis, index of its first phase current
        self._arms = [(px, py, axis, 3 * j)
                      for j, ((px, py), axis) in enumerate(zip(self._pts, self.axes))]
        self._k = a.k_n_per_a
        self._g1, self._z0 = rig.gamma1, rig.z0_m

    def armatures(self, pose: list[float]) -> list[tuple[float, float, float, float, float,
                                                          int, int]]:
        """Per armature at a pose of six floats: lever (rx, ry) from the centre of mass in the
        world frame (m), drive-axis coordinate s (m), gap z_a (m), gain factor (N/A), drive
        axis, index of its first phase current."""
        x, y, z, theta, phi, psi = pose
        c, sn = math.cos(psi), math.sin(psi)
        k = self._k * c
        g1, z0 = self._g1, self._z0
        out = []
        for px, py, axis, j in self._arms:
            rx, ry = c * px - sn * py, sn * px + c * py
            gap = z0 + z + ry * theta - rx * phi
            out.append((rx, ry, x + rx if axis == 0 else y + ry, gap, k * math.exp(-g1 * gap),
                        axis, j))
        return out

    def state(self, pose: np.ndarray) -> tuple[list[float], list[float], list[float]]:
        """Per armature: drive-axis coordinate s (m), gap z_a (m), and gain factor (N/A)."""
        arms = self.armatures(floats(pose, 6))
        return [a[2] for a in arms], [a[3] for a in arms], [a[4] for a in arms]

    def _forces(self, pose: list[float], currents: list[float]) -> list[
            tuple[float, float, int, float, float]]:
        """Eq. 9 on floats. Per armature: lever (rx, ry) (m), drive axis, f_h and f_z (N)."""
        r3 = 1.0 / math.sqrt(3.0)
        g1 = self._g1
        out = []
        for rx, ry, s, _, gain, axis, j in self.armatures(pose):
            ia, ib, ic = currents[j], currents[j + 1], currents[j + 2]
            d = (2.0 * ia - ib - ic) / 3.0  # T [ia ib ic] (eq. 9)
            q = (ib - ic) * r3
            a = g1 * s
            ca, sa = math.cos(a), math.sin(a)
            # R(a) [d q]
            out.append((rx, ry, axis, gain * (ca * d + sa * q), gain * (-sa * d + ca * q)))
        return out

    def armature_forces(self, pose: np.ndarray, currents: np.ndarray) -> np.ndarray:
        """Eq. 9 for each armature: [f_h1, f_z1, ..., f_z3] (N) from 9 phase currents (A)."""
        f = self._forces(floats(pose, 6), floats(currents))
        return np.array([v for *_, fh, fz in f for v in (fh, fz)])

    def wrench_values(self, pose: list[float], currents: list[float]) -> list[float]:
        """``wrench`` on floats: a pose of six floats and nine currents in, six floats out."""
        h = self.h
        fx = fy = fz = tx = ty = tz = 0.0
        for rx, ry, axis, fh, fv in self._forces(pose, currents):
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
        return [fx, fy, fz, tx, ty, tz]

    def wrench(self, pose: np.ndarray, currents: np.ndarray) -> np.ndarray:
        """World-frame wrench about the centre of mass (torque = r x f)."""
        return np.array(self.wrench_values(floats(pose, 6), floats(currents)))
