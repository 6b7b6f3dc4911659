"""z, theta and phi from the three laser distance sensors (small tilts).

Each laser at platen point p reads the local gap g = z0 + z + r_y theta - r_x phi with r the
point rotated by psi; three readings give the three unknowns by one 3x3 solve.
"""

from __future__ import annotations

import math

import numpy as np

from .linalg import solve3


def laser_matrix(points: np.ndarray, psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    m = np.empty((len(points), 3))
    m[:, 0] = 1.0
    m[:, 1] = s * points[:, 0] + c * points[:, 1]  # r_y
    m[:, 2] = s * points[:, 1] - c * points[:, 0]  # -r_x
    return m


def decode_lasers(gaps: np.ndarray, points: np.ndarray, z0: float, psi: float) -> np.ndarray:
    """(z, theta, phi) from three gaps (m)."""
    return solve3(laser_matrix(points, psi), np.asarray(gaps) - z0)


def sensor_gaps(zthph: np.ndarray, points: np.ndarray, z0: float, psi: float) -> np.ndarray:
    """Gap at each of several platen points for a given (z, theta, phi)."""
    return z0 + laser_matrix(points, psi) @ zthph
