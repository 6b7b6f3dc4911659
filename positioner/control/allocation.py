"""Wrench -> phase currents: the inverse of eq. 9 with the measured gap, and the limits.

The controller's wrench [Fx, Fy, Fz, Tx, Ty, Tz] (world frame, about the centre of mass) is
split into the horizontal and vertical force of each armature by inverting the 6x6 geometry
map, then each armature's [f_h, f_z] becomes three phase currents by the minimum-norm
inverse of eq. 9 (DESIGN.md section 5)::

    i = (2/3) T^T R(gamma1 s)^T [f_h, f_z] / (K e^(-gamma1 z_a))

using the measured armature gap z_a, not z0. The geometry comes from the controller's own
RigParams instance (its model of the rig), never from the simulator's.
"""

from __future__ import annotations

import math

import numpy as np

from positioner.sensing.linalg import solve3
from positioner.stage.motor import T_CLARKE, ArmatureGeometry
from positioner.stage.params import RigParams


_H_ROWS, _V_ROWS = [0, 1, 5], [2, 3, 4]  # Fx Fy Tz / Fz Tx Ty
_H_COLS, _V_COLS = [0, 2, 4], [1, 3, 5]  # horizontal / vertical armature forces


class Allocator:
    def __init__(self, model: RigParams) -> None:
        self.geometry = ArmatureGeometry(model)
        self.gamma1 = model.gamma1
        self.max_current = model.armature.max_current_a
        a = model.armature
        self.dac_max_current = a.dac_range_v * a.amp_a_per_v

    def armature_forces(self, pose: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """Invert the geometry map. It is block-triangular: the horizontal forces alone make
        Fx, Fy and Tz; the vertical forces then make Fz, Tx and Ty less what the horizontal
        forces' lever (cm_height) already contributes. Two 3x3 solves."""
        m = self.geometry.wrench_matrix(pose)
        fh = solve3(m[_H_ROWS][:, _H_COLS], wrench[_H_ROWS])
        rest = wrench[_V_ROWS] - m[_V_ROWS][:, _H_COLS] @ fh
        fz = solve3(m[_V_ROWS][:, _V_COLS], rest)
        out = np.empty(6)
        out[0::2], out[1::2] = fh, fz
        return out

    def currents(self, pose: np.ndarray, wrench: np.ndarray) -> tuple[np.ndarray, bool]:
        """Nine phase currents for a wrench at the measured pose, and whether any clipped."""
        f = self.armature_forces(pose, wrench)
        s, _, gain = self.geometry.state(pose)
        out = np.empty(9)
        for j in range(3):
            a = self.gamma1 * s[j]
            c, sn = math.cos(a), math.sin(a)
            fh, fz = f[2 * j], f[2 * j + 1]
            # R(a)^T [fh, fz] with R = [[c, s], [-s, c]]
            d = (c * fh - sn * fz, sn * fh + c * fz)
            out[3 * j:3 * j + 3] = (1.5 * (T_CLARKE.T @ np.array(d))) / gain[j]
        clipped = bool(np.any(np.abs(out) > self.max_current))
        return np.clip(out, -self.max_current, self.max_current), clipped
