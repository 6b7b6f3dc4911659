"""Wrench -> phase currents: the inverse of eq. 9 with the measured gap, and the limits.

The controller's wrench [Fx, Fy, Fz, Tx, Ty, Tz] (world frame, about the centre of mass) is
split into the horizontal and vertical force of each armature by inverting the geometry map
of ``stage.motor.ArmatureGeometry.wrench`` (torque = r x f about the centre of mass), then
each armature's [f_h, f_z] becomes three phase currents by the minimum-norm inverse of
eq. 9::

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

from positioner.sensing.linalg import cramer3
from positioner.stage.motor import ArmatureGeometry, floats
from positioner.stage.params import RigParams

_R3 = 1.0 / math.sqrt(3.0)


class Allocator:
    def __init__(self, model: RigParams) -> None:
        self.geometry = ArmatureGeometry(model)
        self.gamma1 = model.gamma1
        self.max_current = model.armature.max_current_a
        self._axes = tuple(model.armature.drive_axes)
        self._h = model.armature.cm_height_m

    def armature_forces(self, pose: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """[f_h1, f_z1, f_h2, f_z2, f_h3, f_z3] that make ``wrench`` at ``pose``."""
        r = [(a[0], a[1]) for a in self.geometry.armatures(floats(pose, 6))]
        fh, fz = self._forces(r, floats(wrench))
        return np.array([fh[0], fz[0], fh[1], fz[1], fh[2], fz[2]])

    def _forces(self, r: list[tuple[float, float]], w: list[float]) -> tuple[
            tuple[float, float, float], tuple[float, float, float]]:
        """Horizontal and vertical force of each armature, with r the armatures' levers
        (world frame) from the centre of mass."""
        h, axes = self._h, self._axes
        # horizontal block: rows Fx, Fy, Tz; columns f_h1..3 (see ArmatureGeometry.wrench)
        cols = [(1.0, 0.0, -ry) if axis == 0 else (0.0, 1.0, rx)
                for (rx, ry), axis in zip(r, axes)]
        (a00, a10, a20), (a01, a11, a21), (a02, a12, a22) = cols
        fh = cramer3(a00, a01, a02, a10, a11, a12, a20, a21, a22, w[0], w[1], w[5])
        # what the horizontal forces add to Tx, Ty through the lever h (summed from the int 0
        # as sum() did: 0 + -0.0 is +0.0, so a zero force keeps the sign it always had)
        tx = ty = 0
        for f, axis in zip(fh, axes):
            if axis == 1:
                tx = tx + h * f
            else:
                ty = ty + -h * f
        (rx0, ry0), (rx1, ry1), (rx2, ry2) = r
        fz = cramer3(1.0, 1.0, 1.0, ry0, ry1, ry2, -rx0, -rx1, -rx2,
                     w[2], w[3] - tx, w[4] - ty)
        return fh, fz

    def currents(self, pose: np.ndarray, wrench: np.ndarray) -> tuple[np.ndarray, bool]:
        """Nine phase currents for a wrench at the measured pose, and whether any clipped."""
        cur, clipped = self.currents_f([float(v) for v in pose[:6]], [float(v) for v in wrench])
        return np.array(cur), clipped

    def currents_f(self, pose: list[float], wrench: list[float]) -> tuple[list[float], bool]:
        """``currents`` on plain floats: a pose of six and a wrench of six floats in, nine
        currents (a new list) and the clip flag out. Scalar code: it runs every sample."""
        # per armature: lever, drive-axis coordinate, gap and gain of eq. 9 at the measured pose
        arms = self.geometry.armatures(pose)
        fh, fz = self._forces([(a[0], a[1]) for a in arms], wrench)
        g1 = self.gamma1
        out: list[float] = []
        for (_, _, s_a, _, gain, _, _), f_h, f_z in zip(arms, fh, fz):
            a = g1 * s_a
            ca, sa = math.cos(a), math.sin(a)
            # R(a)^T [fh, fz] with R = [[c, s], [-s, c]], then (3/2) T^T, over the gain
            d = (ca * f_h - sa * f_z) * 1.5 / gain
            q = (sa * f_h + ca * f_z) * 1.5 / gain
            out += (2.0 / 3.0 * d, -d / 3.0 + _R3 * q, -d / 3.0 - _R3 * q)
        lim = self.max_current
        for i in out:
            if i > lim or i < -lim:  # clip to +-lim (a NaN compares false: it passes)
                return [min(max(i, -lim), lim) for i in out], True
        return out, False
