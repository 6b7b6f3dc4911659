"""Field of the superimposed Halbach magnet matrix (DESIGN.md section 5), read along the
axes of the two-axis Hall sensors on the platen.

Standard Trumper-type model, z measured up from the magnet surface,
theta_x = gamma1 (x - x0), theta_y = gamma1 (y - y0)::

    Bx = sum_n bn e^(-n gamma1 z) sin(n theta_x)
    By = sum_n bn e^(-n gamma1 z) sin(n theta_y)
    bn = sn mu0Ms (2 sqrt2 / pi) (1/n) (1 - e^(-n pi/2)),  s1 = +1, s5 = -1, s9 = +1

``sensor_field`` is the one implementation of this series: the simulator evaluates it with
the rig as built, the quadrature decoder and the calibration fits with their own parameters.
It is compiled (numba, no fastmath: the same bits in every process) and returns the field
relative to the fundamental at each sensor's own height, ``B / (b1 e^(-gamma1 z))``, which is
what a normalised Hall channel reads; the simulator scales it back to tesla.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .geometry import lever


@njit(cache=True, error_model="numpy")
def sensor_field(x: float, y: float, psi: float, gaps: np.ndarray, points: np.ndarray,
                 rotations: np.ndarray, ratios: np.ndarray, orders: np.ndarray, gamma1: float,
                 origin_x: float, origin_y: float, out: np.ndarray, jac: np.ndarray) -> None:
    """The in-plane field at three sensors, along each one's own axes, relative to the
    fundamental at its height; and its Jacobian with respect to (x, y, psi) at fixed gaps.

    x, y, psi: the platen pose; gaps (3): each sensor's height above the magnet surface (m);
    points (3, 2): the sensors' platen-frame places; rotations (3): each sensor's rotation
    about z on the platen; ratios, orders (H): bn/b1 and n of the harmonics (n = 1 first,
    ratio 1, orders increasing). Writes out[2k], out[2k + 1] (sensor k's x and y axis) and
    jac (18,): d out[j] / d (x, y, psi)[i] at jac[3 j + i].

    The harmonics' sin(n theta), cos(n theta) come from (cos theta + i sin theta)^n and
    their decay e^(-(n-1) gamma1 z) from powers of e^(-gamma1 z), multiplied up to the highest
    order: five transcendental calls per sensor instead of five per harmonic (to rounding, the
    same series)."""
    c, s = math.cos(psi), math.sin(psi)
    top = int(orders[orders.shape[0] - 1])
    for k in range(3):
        rx, ry = lever(c, s, points[k, 0], points[k, 1])
        tx = gamma1 * (x + rx - origin_x)
        ty = gamma1 * (y + ry - origin_y)
        cx1, sx1 = math.cos(tx), math.sin(tx)
        cy1, sy1 = math.cos(ty), math.sin(ty)
        e1 = math.exp(-gamma1 * gaps[k])
        fx = fy = dfx = dfy = 0.0
        cxn, sxn, cyn, syn, decay = cx1, sx1, cy1, sy1, 1.0  # order 1
        i = 0
        for n in range(1, top + 1):
            if n > 1:  # one order up: (c + i s)^n = (c + i s)^(n-1) (c1 + i s1)
                cxn, sxn = cxn * cx1 - sxn * sx1, sxn * cx1 + cxn * sx1
                cyn, syn = cyn * cy1 - syn * sy1, syn * cy1 + cyn * sy1
                decay *= e1
            if n == orders[i]:
                a = ratios[i] * decay
                fx += a * sxn
                fy += a * syn
                dfx += a * n * gamma1 * cxn
                dfy += a * n * gamma1 * cyn
                i += 1
        ca, sa = math.cos(psi + rotations[k]), math.sin(psi + rotations[k])
        u = ca * fx + sa * fy  # the sensor's axes turn with the platen
        v = -sa * fx + ca * fy
        out[2 * k] = u
        out[2 * k + 1] = v
        # d(world x)/d psi = -ry, d(world y)/d psi = rx; the axes turn as well
        r = 6 * k
        jac[r] = ca * dfx
        jac[r + 1] = sa * dfy
        jac[r + 2] = -ca * dfx * ry + sa * dfy * rx + v
        jac[r + 3] = -sa * dfx
        jac[r + 4] = ca * dfy
        jac[r + 5] = sa * dfx * ry + ca * dfy * rx - u


@njit(cache=True, error_model="numpy")
def sensor_field_many(xyp: np.ndarray, gaps: np.ndarray, points: np.ndarray,
                      rotations: np.ndarray, ratios: np.ndarray, orders: np.ndarray,
                      gamma1: float, origin_x: float, origin_y: float) -> tuple[
                          np.ndarray, np.ndarray]:
    """``sensor_field`` for N poses: xyp (N, 3) of x, y, psi and gaps (N, 3); returns the
    relative field (N, 6) and the Jacobian (N, 18), ``sensor_field``'s layout."""
    n = xyp.shape[0]
    out = np.empty((n, 6))
    jac = np.empty((n, 18))
    for i in range(n):
        sensor_field(xyp[i, 0], xyp[i, 1], xyp[i, 2], gaps[i], points, rotations, ratios,
                     orders, gamma1, origin_x, origin_y, out[i], jac[i])
    return out, jac

