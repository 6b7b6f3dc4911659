"""The trajectory's reference inside the 1 kHz loop: one segment lookup and one quadratic
per axis, compiled (the ``Trajectory`` object builds the table it reads, in plain numpy)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def reference(t: float, knots: np.ndarray, table: np.ndarray, pos: np.ndarray,
              vel: np.ndarray, acc: np.ndarray) -> None:
    """A trajectory's (pos, vel, acc) at time t: the segment that holds t (right-continuous
    at each start), then one quadratic per axis; before the first change, at rest."""
    k = np.searchsorted(knots, t, side="right") - 1
    if k <= 0:
        pos[:] = table[0, 0:6]
        vel[:] = 0.0
        acc[:] = 0.0
        return
    tau = t - knots[k]
    h = 0.5 * tau * tau
    for i in range(6):
        p, v, a = table[k, i], table[k, 6 + i], table[k, 12 + i]
        pos[i] = p + v * tau + h * a
        vel[i] = v + a * tau
        acc[i] = a
