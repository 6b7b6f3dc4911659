"""The zero-order-hold step of one axis of eqs. 10-12, the one home of that formula.

``stage.dynamics`` compiles it (``dynamics.zoh``) for the simulator and the observer; the loop
analysis (``control.loops``) calls it as it is, which needs numpy alone.
"""

from __future__ import annotations

import numpy as np


def zoh_terms(inertia: float, stiffness: float, damping: float, dt: float) -> tuple[
        float, float, float, float, float, float]:
    """The exact zero-order-hold step of one axis ``m q'' = u - k q - c q'`` over ``dt``:
    (phi00, phi01, phi10, phi11, gam0, gam1) with [q, q']_next = Phi [q, q'] + Gam u.

    It is e^(A dt) of A = [[0, 1, 0], [-k/m, -c/m, 1/m], [0, 0, 0]] (the input held over the
    step), by its Taylor series after scaling to a norm below 1/2 and squaring back (20 terms:
    exact to rounding). The one discretisation of eqs. 10-12: the simulator steps with it
    (compiled, ``dynamics.zoh``), the observer and the loop analysis model the plant with it.
    Plain numpy here, so that the loop analysis (``positioner analyze``) runs it without
    importing numba."""
    a = np.zeros((3, 3))
    a[0, 1] = dt
    a[1, 0] = -stiffness / inertia * dt
    a[1, 1] = -damping / inertia * dt
    a[1, 2] = dt / inertia
    norm = 0.0
    for i in range(3):
        row = 0.0
        for j in range(3):
            row += abs(a[i, j])
        norm = max(norm, row)
    squarings = 0
    while norm > 0.5:
        norm *= 0.5
        squarings += 1
    a *= 0.5 ** squarings
    e = np.eye(3)
    term = np.eye(3)
    for n in range(1, 21):
        term = term @ a / n
        e += term
    for _ in range(squarings):
        e = e @ e
    return e[0, 0], e[0, 1], e[1, 0], e[1, 1], e[0, 2], e[1, 2]


__all__ = ["zoh_terms"]
