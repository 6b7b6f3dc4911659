"""Field of the superimposed Halbach magnet matrix (DESIGN.md section 5).

Standard Trumper-type model, z measured up from the magnet surface,
theta_x = gamma1 (x - x0), theta_y = gamma1 (y - y0)::

    Bx = sum_n bn e^(-n gamma1 z) sin(n theta_x)
    By = sum_n bn e^(-n gamma1 z) sin(n theta_y)
    Bz = sum_n bn e^(-n gamma1 z) [cos(n theta_x) + cos(n theta_y)]      n = 1, 5, 9
    bn = sn mu0Ms (2 sqrt2 / pi) (1/n) (1 - e^(-n pi/2)),  s1 = +1, s5 = -1, s9 = +1
"""

from __future__ import annotations

import math

import numpy as np


def harmonic_amplitudes(mu0_ms_t: float, harmonics: tuple[int, ...] = (1, 5, 9)) -> np.ndarray:
    """Surface amplitudes bn (T) of the listed odd harmonics n = 1, 5, 9, ... (n = 4k+1)."""
    out = []
    for n in harmonics:
        if n % 4 != 1:
            raise ValueError(f"harmonic {n}: the matrix field has only n = 1, 5, 9, ...")
        sign = 1.0 if (n // 4) % 2 == 0 else -1.0
        out.append(sign * mu0_ms_t * (2.0 * math.sqrt(2.0) / math.pi) / n
                   * (1.0 - math.exp(-n * math.pi / 2.0)))
    return np.array(out)


def in_plane_field(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, bn: np.ndarray, harmonics: np.ndarray,
    gamma1: float, origin: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """(Bx, By) in T at world points (x, y) and heights z above the magnet surface (m)."""
    n = harmonics[:, None]
    decay = bn[:, None] * np.exp(-n * gamma1 * np.asarray(z)[None, :])
    bx = (decay * np.sin(n * gamma1 * (np.asarray(x)[None, :] - origin[0]))).sum(axis=0)
    by = (decay * np.sin(n * gamma1 * (np.asarray(y)[None, :] - origin[1]))).sum(axis=0)
    return bx, by


def vertical_field(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, bn: np.ndarray, harmonics: np.ndarray,
    gamma1: float, origin: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Bz in T (not read by the two-axis sensors; kept for completeness and plots)."""
    n = harmonics[:, None]
    decay = bn[:, None] * np.exp(-n * gamma1 * np.asarray(z)[None, :])
    return (decay * (np.cos(n * gamma1 * (np.asarray(x)[None, :] - origin[0]))
                     + np.cos(n * gamma1 * (np.asarray(y)[None, :] - origin[1])))).sum(axis=0)
