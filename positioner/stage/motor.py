"""Planar-motor armatures: the force law of eq. 9 and the wrench they put on the platen.

Eq. 9 per armature, with s its position along its drive axis and z_a its own air gap::

    [f_h, f_z] = K e^(-gamma1 z_a) R(gamma1 s) T [i_A, i_B, i_C]
    R(a) = [[cos a, sin a], [-sin a, cos a]],  T = [[2/3, -1/3, -1/3], [0, 1/sqrt3, -1/sqrt3]]

K = 1/2 mu0 M0 eta0 Nm G (Table I, Section IV). The paper writes e^(-gamma1 z0); the simulator
uses the actual gap, which is what makes the measured-z inversion of the allocation matter.
assumed: a platen rotated by psi keeps pushing along the world axis of its magnet array, with
the coil's effective length (and so K) reduced by cos(psi).

``armature`` (where an armature is and its gain) and ``wrench`` (eq. 9 and r x f about the
centre of mass) are compiled; the simulator drives the platen with them and the controller's
allocation inverts them (``control.allocation``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from .geometry import lever, lift
from .packing import member, scalar
from .params import RigParams

R3 = 1.0 / math.sqrt(3.0)


class ArmatureTerms(NamedTuple):
    """The armatures as the compiled code needs them (a rig's ``ArmatureParams``)."""

    points: np.ndarray  # (3, 2) platen-frame places, m
    axes: np.ndarray  # (3,) 0.0 drives along world x, 1.0 along world y
    cm_height: float  # the armature plane lies this far below the centre of mass, m
    k: float  # eq. 9's K, N/A
    gamma1: float
    z0: float


def armature_terms(rig: RigParams) -> ArmatureTerms:
    a = rig.armature
    return ArmatureTerms(np.ascontiguousarray(a.points_m, dtype=float),
                         np.asarray(a.drive_axes, dtype=float), float(a.cm_height_m),
                         float(a.k_n_per_a), float(rig.gamma1), float(rig.z0_m))


ARMATURE_MEMBERS = len(ArmatureTerms._fields)


@njit(cache=True, error_model="numpy")
def unpack_armatures(buf: np.ndarray, index: np.ndarray, k: int) -> ArmatureTerms:
    """``ArmatureTerms`` from members k, k+1, ... of a packed buffer (``packing.pack``)."""
    return ArmatureTerms(member(buf, index, k).reshape((3, 2)), member(buf, index, k + 1),
                         scalar(buf, index, k + 2), scalar(buf, index, k + 3),
                         scalar(buf, index, k + 4), scalar(buf, index, k + 5))


@njit(cache=True, error_model="numpy")
def armature(pose: np.ndarray, t: ArmatureTerms, j: int) -> tuple[
        float, float, float, float, float]:
    """Armature j at a pose: its lever (rx, ry) from the centre of mass in world axes (m),
    its drive-axis coordinate s (m), its gap z_a (m) and eq. 9's gain K cos(psi) e^(-gamma1
    z_a) (N/A)."""
    return armature_cs(pose, math.cos(pose[5]), math.sin(pose[5]), t, j)


@njit(cache=True, error_model="numpy")
def armature_cs(pose: np.ndarray, c: float, s: float, t: ArmatureTerms, j: int) -> tuple[
        float, float, float, float, float]:
    """``armature`` with the pose's cos psi and sin psi given."""
    rx, ry = lever(c, s, t.points[j, 0], t.points[j, 1])
    gap = t.z0 + lift(pose[2], pose[3], pose[4], rx, ry)
    drive = pose[0] + rx if t.axes[j] == 0.0 else pose[1] + ry
    return rx, ry, drive, gap, t.k * c * math.exp(-t.gamma1 * gap)


@njit(cache=True, error_model="numpy")
def armature_force(pose: np.ndarray, c: float, s: float, currents: np.ndarray,
                   t: ArmatureTerms, j: int) -> tuple[float, float, float, float]:
    """Eq. 9 for armature j (c, s: cos and sin of the pose's psi): its lever (rx, ry) and its
    forces f_h, f_z (N)."""
    rx, ry, drive, _, gain = armature_cs(pose, c, s, t, j)
    ia, ib, ic = currents[3 * j], currents[3 * j + 1], currents[3 * j + 2]
    d = (2.0 * ia - ib - ic) / 3.0  # T [ia ib ic]
    q = (ib - ic) * R3
    a = t.gamma1 * drive
    ca, sa = math.cos(a), math.sin(a)
    return rx, ry, gain * (ca * d + sa * q), gain * (-sa * d + ca * q)  # R(a) [d q]


@njit(cache=True, error_model="numpy")
def forces_from_currents(pose: np.ndarray, currents: np.ndarray, t: ArmatureTerms,
                    out: np.ndarray) -> None:
    """Eq. 9 for each armature: out = [f_h1, f_z1, f_h2, f_z2, f_h3, f_z3] (N)."""
    c, s = math.cos(pose[5]), math.sin(pose[5])
    for j in range(3):
        _, _, out[2 * j], out[2 * j + 1] = armature_force(pose, c, s, currents, t, j)


@njit(cache=True, error_model="numpy")
def wrench(pose: np.ndarray, currents: np.ndarray, t: ArmatureTerms, out: np.ndarray) -> None:
    """The armatures' world-frame wrench about the centre of mass (torque = r x f, the
    armature plane ``cm_height`` below it): out = [Fx, Fy, Fz, Tx, Ty, Tz]."""
    h = t.cm_height
    c, s = math.cos(pose[5]), math.sin(pose[5])
    fx = fy = fz = tx = ty = tz = 0.0
    for j in range(3):
        rx, ry, fh, fv = armature_force(pose, c, s, currents, t, j)
        if t.axes[j] == 0.0:  # r x (fh, 0, 0) = (0, r_z fh, -r_y fh), r_z = -h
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
    out[0], out[1], out[2], out[3], out[4], out[5] = fx, fy, fz, tx, ty, tz


class ArmatureGeometry:
    """The armature model of a rig, for callers that hold arrays (tests, tools)."""

    def __init__(self, rig: RigParams) -> None:
        self.rig = rig
        self.terms = armature_terms(rig)

    def armatures(self, pose: np.ndarray) -> list[tuple[float, float, float, float, float]]:
        """Per armature: lever (rx, ry), drive coordinate s, gap z_a, gain (see ``armature``)."""
        p = np.asarray(pose, dtype=float)
        return [armature(p, self.terms, j) for j in range(3)]

    def forces_from_currents(self, pose: np.ndarray, currents: np.ndarray) -> np.ndarray:
        out = np.empty(6)
        forces_from_currents(np.asarray(pose, dtype=float), np.asarray(currents, dtype=float),
                        self.terms, out)
        return out

    def wrench(self, pose: np.ndarray, currents: np.ndarray) -> np.ndarray:
        out = np.empty(6)
        wrench(np.asarray(pose, dtype=float), np.asarray(currents, dtype=float), self.terms,
               out)
        return out
