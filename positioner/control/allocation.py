"""Wrench -> phase currents: the inverse of eq. 9 with the measured gap, and the limits.

The controller's wrench [Fx, Fy, Fz, Tx, Ty, Tz] (world frame, about the centre of mass) is
split into the horizontal and vertical force of each armature by inverting the geometry map
of ``stage.motor.ArmatureGeometry.wrench`` (torque = r x f about the centre of mass), then each armature's [f_h, f_z] becomes
three phase currents by the minimum-norm inverse of eq. 9::

    i = (3/2) T^T R(gamma1 s)^T [f_h, f_z] / (K e^(-gamma1 z_a))

(T T^T = (2/3) I, so the pseudo-inverse of T is (3/2) T^T), using the measured armature gap
z_a, not z0. The geometry comes from the controller's own RigParams instance (its model of
the rig), never from the simulator's.

The map is block-triangular: the horizontal forces alone make Fx, Fy and Tz; the vertical
forces then make Fz, Tx and Ty less what the horizontal forces' lever (the armature plane
lies cm_height below the centre of mass) already contributes. Two 3x3 solves, in scalar code
because this runs every sample.
"""

from __future__ import annotations

import math

import numpy as np

from positioner.sensing.linalg import solve3
from positioner.stage.motor import ArmatureGeometry
from positioner.stage.params import RigParams

_R3 = 1.0 / math.sqrt(3.0)


class Allocator:
    def __init__(self, model: RigParams) -> None:
        self.geometry = ArmatureGeometry(model)
        self.gamma1 = model.gamma1
        self.max_current = model.armature.max_current_a
        self._pts = [(float(px), float(py)) for px, py in model.armature.points_m]
        self._axes = tuple(model.armature.drive_axes)
        self._h = model.armature.cm_height_m

    def armature_forces(self, pose: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """[f_h1, f_z1, f_h2, f_z2, f_h3, f_z3] that make ``wrench`` at ``pose``."""
        c, s = math.cos(float(pose[5])), math.sin(float(pose[5]))
        r = [(c * px - s * py, s * px + c * py) for px, py in self._pts]
        h = self._h
        # horizontal block: rows Fx, Fy, Tz; columns f_h1..3 (see ArmatureGeometry.wrench)
        hb = np.zeros((3, 3))
        for j, ((rx, ry), axis) in enumerate(zip(r, self._axes)):
            if axis == 0:
                hb[0, j], hb[2, j] = 1.0, -ry
            else:
                hb[1, j], hb[2, j] = 1.0, rx
        w = [float(v) for v in wrench]
        fh = solve3(hb, np.array([w[0], w[1], w[5]]))
        # what the horizontal forces add to Tx, Ty through the lever h
        tx = sum(h * float(fh[j]) for j in range(3) if self._axes[j] == 1)
        ty = sum(-h * float(fh[j]) for j in range(3) if self._axes[j] == 0)
        vb = np.array([[1.0, 1.0, 1.0], [r[0][1], r[1][1], r[2][1]],
                       [-r[0][0], -r[1][0], -r[2][0]]])
        fz = solve3(vb, np.array([w[2], w[3] - tx, w[4] - ty]))
        out = np.empty(6)
        out[0::2], out[1::2] = fh, fz
        return out

    def currents(self, pose: np.ndarray, wrench: np.ndarray) -> tuple[np.ndarray, bool]:
        """Nine phase currents for a wrench at the measured pose, and whether any clipped."""
        f = self.armature_forces(pose, wrench)
        s, _, gain = self.geometry.state(pose)
        out = np.empty(9)
        lim = self.max_current
        clipped = False
        for j in range(3):
            a = self.gamma1 * s[j]
            c, sn = math.cos(a), math.sin(a)
            fh, fz = float(f[2 * j]), float(f[2 * j + 1])
            # R(a)^T [fh, fz] with R = [[c, s], [-s, c]], then (3/2) T^T, over the gain
            d = (c * fh - sn * fz) * 1.5 / gain[j]
            q = (sn * fh + c * fz) * 1.5 / gain[j]
            ia, ib, ic = 2.0 / 3.0 * d, -d / 3.0 + _R3 * q, -d / 3.0 - _R3 * q
            for k, i in enumerate((ia, ib, ic)):
                if i > lim or i < -lim:
                    clipped = True
                    i = lim if i > 0 else -lim
                out[3 * j + k] = i
        return out, clipped
