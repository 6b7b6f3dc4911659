"""A better decoder: quadrature over all six channels with harmonic compensation.

Where the paper's decoder reads one sensor per axis and ignores the field's harmonics, this
one fits the platen's (x, y, psi) to all six normalised channels at once, through the field
model the simulator uses (``stage.field.sensor_field``: fundamental plus the 5th and 9th
harmonics, each sensor's place, rotation and height) with the numbers of the calibration
record. It is an atan2 decoder in spirit (the least-squares angle of the quadrature pairs),
started from the homed pose (the pitch count is not observable), unwrapped by starting each
Gauss-Newton solve from the last pose moved on by the last velocity (one step per sample then
suffices, even at the 0.3 m/s of Section V); the harmonic terms remove the cyclic error, and
using every channel averages the electronics noise of three sensors per axis.

``gauss_newton`` is the solve itself; the calibration fits run it over whole recordings
(``gauss_newton_many``), ``decode_quadrature`` one sample of the decoder.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from positioner.stage.field import sensor_field

from .common import (
    OK,
    S_GAPS,
    S_JAC,
    S_LAST,
    S_N,
    S_ONES,
    S_POSE,
    S_PRED,
    S_VEL,
    SINGULAR,
    DecoderTerms,
    normalise,
    vertical,
)

TWO_PI = 2.0 * math.pi


@njit(cache=True, error_model="numpy")
def gauss_newton(n: np.ndarray, weights: np.ndarray, x: float, y: float, psi: float,
                 gaps: np.ndarray, points: np.ndarray, rotations: np.ndarray,
                 ratios: np.ndarray, orders: np.ndarray, gamma1: float, origin_x: float,
                 origin_y: float, iterations: int, pred: np.ndarray, jac: np.ndarray
                 ) -> tuple[float, float, float, float]:
    """Weighted Gauss-Newton steps fitting (x, y, psi) to six normalised channels ``n``
    from a starting pose; returns the pose and the weighted rms residual before the last
    step (a tracking diagnostic). The normal equations are solved by Cramer's rule; a
    singular system (no sensor sensitive) returns NaN."""
    resid = 0.0
    for _ in range(iterations):
        sensor_field(x, y, psi, gaps, points, rotations, ratios, orders, gamma1, origin_x,
                     origin_y, pred, jac)
        h00 = h01 = h02 = h11 = h12 = h22 = b0 = b1 = b2 = rr = 0.0
        for j in range(6):
            w = weights[j]
            r = n[j] - pred[j]
            j0, j1, j2 = jac[3 * j], jac[3 * j + 1], jac[3 * j + 2]
            rr += w * r * r
            h00 += w * j0 * j0
            h01 += w * j0 * j1
            h02 += w * j0 * j2
            h11 += w * j1 * j1
            h12 += w * j1 * j2
            h22 += w * j2 * j2
            b0 += w * j0 * r
            b1 += w * j1 * r
            b2 += w * j2 * r
        resid = math.sqrt(rr / 6.0)
        c00 = h11 * h22 - h12 * h12
        c01 = h12 * h02 - h01 * h22
        c02 = h01 * h12 - h11 * h02
        det = h00 * c00 + h01 * c01 + h02 * c02
        if det == 0.0 or not math.isfinite(det):
            return math.nan, math.nan, math.nan, math.nan
        # the symmetric inverse's cofactors: (H^-1 b) by Cramer's rule
        c11 = h00 * h22 - h02 * h02
        c12 = h02 * h01 - h00 * h12
        c22 = h00 * h11 - h01 * h01
        x += (c00 * b0 + c01 * b1 + c02 * b2) / det
        y += (c01 * b0 + c11 * b1 + c12 * b2) / det
        psi += (c02 * b0 + c12 * b1 + c22 * b2) / det
    return x, y, psi, resid


@njit(cache=True, error_model="numpy")
def gauss_newton_many(n: np.ndarray, weights: np.ndarray, start: np.ndarray, gaps: np.ndarray,
                      points: np.ndarray, rotations: np.ndarray, ratios: np.ndarray,
                      orders: np.ndarray, gamma1: float, origin_x: float, origin_y: float,
                      iterations: int) -> np.ndarray:
    """``gauss_newton`` for N samples at once, each from its own starting pose: n, weights
    (N, 6), start (N, 3) of x, y, psi, gaps (N, 3); returns the poses (N, 3)."""
    out = np.empty_like(start)
    pred = np.empty(6)
    jac = np.empty(18)
    for i in range(n.shape[0]):
        x, y, psi, _ = gauss_newton(n[i], weights[i], start[i, 0], start[i, 1], start[i, 2],
                                    gaps[i], points, rotations, ratios, orders, gamma1,
                                    origin_x, origin_y, iterations, pred, jac)
        out[i, 0], out[i, 1], out[i, 2] = x, y, psi
    return out


@njit(cache=True, error_model="numpy")
def decode_quadrature(t: DecoderTerms, st: np.ndarray, hall: np.ndarray, laser: np.ndarray,
                      out: np.ndarray) -> int:
    """One sample: (z, theta, phi) from the lasers, the channels normalised, then the
    Gauss-Newton solve from where the platen will be if it keeps its velocity (one step from
    there is as good as two from the last pose, even at 0.3 m/s)."""
    psi0 = st[S_POSE + 5]
    z, th, ph, ok = vertical(t.laser_points, t.z0, laser, psi0)
    if not ok:
        return SINGULAR
    n, gaps = st[S_N:S_N + 6], st[S_GAPS:S_GAPS + 3]
    normalise(t, hall, z, th, ph, psi0, n, gaps)
    lx, ly, lp = st[S_LAST], st[S_LAST + 1], st[S_LAST + 2]
    vx, vy, vp = st[S_VEL], st[S_VEL + 1], st[S_VEL + 2]
    weights = st[S_ONES:S_ONES + 6]
    weights[:] = 1.0
    x, y, psi, resid = gauss_newton(n, weights, lx + vx, ly + vy, lp + vp, gaps, t.points,
                                    t.rotations, t.ratios, t.orders, t.gamma1, t.origin_x,
                                    t.origin_y, t.iterations, st[S_PRED:S_PRED + 6],
                                    st[S_JAC:S_JAC + 18])
    if not math.isfinite(x):
        return SINGULAR
    st[S_POSE], st[S_POSE + 1], st[S_POSE + 2] = x, y, z
    st[S_POSE + 3], st[S_POSE + 4], st[S_POSE + 5] = th, ph, psi
    st[S_VEL], st[S_VEL + 1], st[S_VEL + 2] = x - lx, y - ly, psi - lp
    st[S_LAST], st[S_LAST + 1], st[S_LAST + 2] = x, y, psi
    ang_x, ang_y = t.gamma1 * (x - t.origin_x), t.gamma1 * (y - t.origin_y)
    out[0:6] = st[S_POSE:S_POSE + 6]
    out[6] = (ang_x % TWO_PI) // (math.pi / 4)
    out[7] = (ang_y % TWO_PI) // (math.pi / 4)
    out[8], out[9], out[10] = ang_x // TWO_PI, ang_y // TWO_PI, resid
    return OK


@njit(cache=True, error_model="numpy")
def reset_quadrature(st: np.ndarray, pose: np.ndarray) -> None:
    """Start tracking from a known pose (homing): the pitch count is not observable."""
    st[S_POSE:S_POSE + 6] = pose
    st[S_LAST], st[S_LAST + 1], st[S_LAST + 2] = pose[0], pose[1], pose[5]
    st[S_VEL:S_VEL + 3] = 0.0

