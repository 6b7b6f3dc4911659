"""Small dense solves for the 1 kHz path."""

from __future__ import annotations

import math

import numpy as np


def cramer3(a00: float, a01: float, a02: float, a10: float, a11: float, a12: float,
            a20: float, a21: float, a22: float, b0: float, b1: float, b2: float
            ) -> tuple[float, float, float]:
    """Solve a 3x3 system given as plain floats (row by row) by Cramer's rule."""
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det == 0.0 or not math.isfinite(det):
        raise np.linalg.LinAlgError("singular 3x3 system")
    x0 = (b0 * c00 + b1 * (a02 * a21 - a01 * a22) + b2 * (a01 * a12 - a02 * a11)) / det
    x1 = (b0 * c01 + b1 * (a00 * a22 - a02 * a20) + b2 * (a02 * a10 - a00 * a12)) / det
    x2 = (b0 * c02 + b1 * (a01 * a20 - a00 * a21) + b2 * (a00 * a11 - a01 * a10)) / det
    return x0, x1, x2


def solve3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve a 3x3 system by Cramer's rule (no LAPACK call overhead on the 1 kHz path)."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = np.asarray(a, dtype=float).tolist()
    b0, b1, b2 = np.asarray(b, dtype=float).tolist()
    return np.array(cramer3(a00, a01, a02, a10, a11, a12, a20, a21, a22, b0, b1, b2))
