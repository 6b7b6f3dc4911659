"""Wrench -> phase currents: the inverse of eq. 9 with the measured gap, and the limits.

The controller's wrench [Fx, Fy, Fz, Tx, Ty, Tz] (world frame, about the centre of mass) is
split into the horizontal and vertical force of each armature by inverting the geometry map
of ``stage.motor.wrench`` (torque = r x f about the centre of mass), then each armature's
[f_h, f_z] becomes three phase currents by the minimum-norm inverse of eq. 9::

    i = (3/2) T^T R(gamma1 s)^T [f_h, f_z] / (K e^(-gamma1 z_a))

(T T^T = (2/3) I, so the pseudo-inverse of T is (3/2) T^T), using the measured armature gap
z_a, not z0. The geometry comes from the controller's own RigParams instance (its model of
the rig), never from the simulator's; where each armature is, is ``stage.motor.armature``.

The map is block-triangular: the horizontal forces alone make Fx, Fy and Tz; the vertical
forces then make Fz, Tx and Ty less what the horizontal forces' lever (the armature plane
lies cm_height below the centre of mass) already contributes. Two 3x3 solves.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from positioner.sensing.common import solve3
from positioner.stage.geometry import lever
from positioner.stage.motor import R3, ArmatureTerms, armature_cs, armature_terms
from positioner.stage.params import RigParams


@njit(cache=True, error_model="numpy")
def _forces(pose: np.ndarray, wrench: np.ndarray, t: ArmatureTerms) -> tuple[
        float, float, float, float, float, float, bool]:
    """The horizontal and vertical force of each armature (f_h1, f_h2, f_h3, f_z1, f_z2,
    f_z3) that make ``wrench`` at ``pose``, and False where the geometry is singular."""
    c, s = math.cos(pose[5]), math.sin(pose[5])
    rx0, ry0 = lever(c, s, t.points[0, 0], t.points[0, 1])
    rx1, ry1 = lever(c, s, t.points[1, 0], t.points[1, 1])
    rx2, ry2 = lever(c, s, t.points[2, 0], t.points[2, 1])
    # horizontal block: rows Fx, Fy, Tz; a column per armature: (1, 0, -r_y) driving along
    # x, (0, 1, r_x) along y
    x0, y0, z0 = (1.0, 0.0, -ry0) if t.axes[0] == 0.0 else (0.0, 1.0, rx0)
    x1, y1, z1 = (1.0, 0.0, -ry1) if t.axes[1] == 0.0 else (0.0, 1.0, rx1)
    x2, y2, z2 = (1.0, 0.0, -ry2) if t.axes[2] == 0.0 else (0.0, 1.0, rx2)
    h0, h1, h2, ok = solve3(x0, x1, x2, y0, y1, y2, z0, z1, z2, wrench[0], wrench[1],
                            wrench[5])
    if not ok:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
    # what the horizontal forces add to Tx, Ty through the lever h
    h = t.cm_height
    tx = h * (h0 * t.axes[0] + h1 * t.axes[1] + h2 * t.axes[2])
    ty = -h * (h0 * (1.0 - t.axes[0]) + h1 * (1.0 - t.axes[1]) + h2 * (1.0 - t.axes[2]))
    v0, v1, v2, ok = solve3(1.0, 1.0, 1.0, ry0, ry1, ry2, -rx0, -rx1, -rx2,
                            wrench[2], wrench[3] - tx, wrench[4] - ty)
    return h0, h1, h2, v0, v1, v2, ok


@njit(cache=True, error_model="numpy")
def forces_for_wrench(pose: np.ndarray, wrench: np.ndarray, t: ArmatureTerms,
                    out: np.ndarray) -> bool:
    """[f_h1, f_z1, f_h2, f_z2, f_h3, f_z3] that make ``wrench`` at ``pose``; False where the
    armatures cannot (a singular geometry)."""
    h0, h1, h2, v0, v1, v2, ok = _forces(pose, wrench, t)
    out[0], out[1], out[2], out[3], out[4], out[5] = h0, v0, h1, v1, h2, v2
    return ok


@njit(cache=True, error_model="numpy")
def allocate(pose: np.ndarray, wrench: np.ndarray, t: ArmatureTerms, max_current: float,
             out: np.ndarray) -> int:
    """Nine phase currents for a wrench at the measured pose: 0 within the limits, 1 clipped
    to +-max_current (every current clipped on its own), -1 where the geometry is singular."""
    h0, h1, h2, v0, v1, v2, ok = _forces(pose, wrench, t)
    if not ok:
        return -1
    c, s = math.cos(pose[5]), math.sin(pose[5])
    for j in range(3):
        _, _, drive, _, gain = armature_cs(pose, c, s, t, j)
        a = t.gamma1 * drive
        ca, sa = math.cos(a), math.sin(a)
        f_h = h0 if j == 0 else (h1 if j == 1 else h2)
        f_z = v0 if j == 0 else (v1 if j == 1 else v2)
        # R(a)^T [fh, fz] with R = [[c, s], [-s, c]], then (3/2) T^T, over the gain
        d = (ca * f_h - sa * f_z) * 1.5 / gain
        q = (sa * f_h + ca * f_z) * 1.5 / gain
        out[3 * j] = 2.0 / 3.0 * d
        out[3 * j + 1] = -d / 3.0 + R3 * q
        out[3 * j + 2] = -d / 3.0 - R3 * q
    clipped = 0
    for i in range(9):
        if out[i] > max_current:  # (a NaN compares false: it passes)
            out[i], clipped = max_current, 1
        elif out[i] < -max_current:
            out[i], clipped = -max_current, 1
    return clipped


class Allocator:
    """The allocation of a rig model, for callers that hold arrays."""

    def __init__(self, model: RigParams) -> None:
        self.terms = armature_terms(model)
        self.max_current = float(model.armature.max_current_a)

    def forces_for_wrench(self, pose: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        out = np.empty(6)
        if not forces_for_wrench(np.asarray(pose, dtype=float), np.asarray(wrench, dtype=float),
                               self.terms, out):
            raise np.linalg.LinAlgError("allocation: singular armature geometry")
        return out

    def currents(self, pose: np.ndarray, wrench: np.ndarray) -> tuple[np.ndarray, bool]:
        """Nine phase currents for a wrench at the measured pose, and whether any clipped."""
        out = np.empty(9)
        status = allocate(np.asarray(pose, dtype=float), np.asarray(wrench, dtype=float),
                          self.terms, self.max_current, out)
        if status < 0:
            raise np.linalg.LinAlgError("allocation: singular armature geometry")
        return out, bool(status)
