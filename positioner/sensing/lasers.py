"""z, theta and phi from the three laser distance sensors (small tilts).

Each laser at platen point p reads the local gap g = z0 + z + r_y theta - r_x phi with r the
point rotated by psi; three readings give the three unknowns by one 3x3 solve.

The array functions are the reference; the decoders call the scalar forms (``LaserGeometry``),
which compute the same on plain floats: on three points numpy's per-call overhead dominates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .linalg import cramer3, solve3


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


class LaserGeometry:
    """``decode_lasers`` and ``sensor_gaps`` for fixed point sets, on plain floats."""

    def __init__(self, laser_points: np.ndarray, z0: float) -> None:
        self.points = [(float(x), float(y)) for x, y in np.asarray(laser_points)]
        if len(self.points) != 3:
            raise ValueError("need 3 laser points")
        self.z0 = float(z0)

    def decode(self, gaps: Sequence[float], psi: float) -> tuple[float, float, float]:
        """(z, theta, phi) from three gaps (m)."""
        c, s = math.cos(psi), math.sin(psi)
        (x0, y0), (x1, y1), (x2, y2) = self.points
        z0 = self.z0
        return cramer3(1.0, s * x0 + c * y0, s * y0 - c * x0,
                       1.0, s * x1 + c * y1, s * y1 - c * x1,
                       1.0, s * x2 + c * y2, s * y2 - c * x2,
                       gaps[0] - z0, gaps[1] - z0, gaps[2] - z0)


def gaps_at(points: Sequence[tuple[float, float]], zthph: Sequence[float],
            rest: Sequence[float], psi: float) -> list[float]:
    """``sensor_gaps`` on plain floats: the gap at each platen point, whose gap at rest (the
    platen level and untilted) is ``rest``."""
    c, s = math.cos(psi), math.sin(psi)
    z, th, ph = zthph
    return [r + z + (s * x + c * y) * th + (s * y - c * x) * ph
            for r, (x, y) in zip(rest, points)]
