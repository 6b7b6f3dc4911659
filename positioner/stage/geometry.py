"""Where a point of the platen is: the one platen-point transform (compiled).

Pose convention everywhere: (x, y, z, theta, phi, psi) with x, y the platen centre over the
matrix (m), z the deviation of the air gap from its nominal z0 (m), theta/phi the small tilts
about x/y and psi the rotation about z (rad). A platen-frame point (px, py) sits at
(x, y) + R(psi) (px, py) in the world, and its gap above the armature plane's nominal level
moves by z + r_y theta - r_x phi (small tilts), with (r_x, r_y) = R(psi) (px, py).
``point_gaps`` is that for the three sensors (Hall or laser) of the platen: the simulator's
sensors, the decoders' normalisation and (``point_gaps_many``) the calibration fits use it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def lever(c: float, s: float, px: float, py: float) -> tuple[float, float]:
    """A platen-frame point (px, py) turned by the platen's rotation (c = cos psi,
    s = sin psi): its offset from the platen centre in world axes."""
    return c * px - s * py, s * px + c * py


@njit(cache=True, error_model="numpy")
def lift(z: float, theta: float, phi: float, rx: float, ry: float) -> float:
    """How far a point at world offset (rx, ry) from the centre rises for a platen at height
    z and tilts theta (about x), phi (about y)."""
    return z + ry * theta - rx * phi


@njit(cache=True, error_model="numpy")
def point_gaps(z: float, theta: float, phi: float, psi: float, points: np.ndarray,
               gaps: np.ndarray) -> None:
    """The gaps of three platen points (points (3, 2), platen frame) for a platen at height z,
    tilts theta, phi and rotation psi: ``gaps`` (3) holds each point's gap at rest on entry
    and its gap at this pose on return (rest + ``lift``)."""
    c, s = math.cos(psi), math.sin(psi)
    for k in range(3):
        rx, ry = lever(c, s, points[k, 0], points[k, 1])
        gaps[k] += lift(z, theta, phi, rx, ry)


@njit(cache=True, error_model="numpy")
def point_gaps_many(rest: np.ndarray, vertical: np.ndarray, psi: np.ndarray,
                    points: np.ndarray) -> np.ndarray:
    """``point_gaps`` for N poses: rest (3) the points' gaps at rest, vertical (N, 3) of z,
    theta, phi and psi (N); returns the gaps (N, 3)."""
    out = np.empty((vertical.shape[0], 3))
    for i in range(vertical.shape[0]):
        out[i] = rest
        point_gaps(vertical[i, 0], vertical[i, 1], vertical[i, 2], psi[i], points, out[i])
    return out
