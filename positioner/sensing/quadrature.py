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

``gauss_newton`` is the solve itself; the calibration fits run it over whole recordings.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from positioner.stage.field import sensor_field
from positioner.stage.field import warm_up as field_warm_up

from .common import DecodedPose, Normaliser, readings
from .params import DecoderParams


@njit(cache=True)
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
            j0, j1, j2 = jac[j, 0], jac[j, 1], jac[j, 2]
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


@njit(cache=True)
def gauss_newton_many(n: np.ndarray, weights: np.ndarray, start: np.ndarray, gaps: np.ndarray,
                      points: np.ndarray, rotations: np.ndarray, ratios: np.ndarray,
                      orders: np.ndarray, gamma1: float, origin_x: float, origin_y: float,
                      iterations: int) -> np.ndarray:
    """``gauss_newton`` for N samples at once, each from its own starting pose: n, weights
    (N, 6), start (N, 3) of x, y, psi, gaps (N, 3); returns the poses (N, 3)."""
    out = np.empty_like(start)
    pred = np.empty(6)
    jac = np.empty((6, 3))
    for i in range(n.shape[0]):
        x, y, psi, _ = gauss_newton(n[i], weights[i], start[i, 0], start[i, 1], start[i, 2],
                                    gaps[i], points, rotations, ratios, orders, gamma1,
                                    origin_x, origin_y, iterations, pred, jac)
        out[i, 0], out[i, 1], out[i, 2] = x, y, psi
    return out


class QuadratureDecoder:
    name = "quadrature"

    def __init__(self, params: DecoderParams, start_pose: np.ndarray | None = None,
                 iterations: int = 1) -> None:
        self.p = params
        self.norm = Normaliser(params)
        self.g = float(params.gamma1)
        self.iterations = iterations
        self.points = np.ascontiguousarray(params.sensor_points_m, dtype=float)
        self.rotations = np.asarray(params.sensor_rotation_rad, dtype=float)
        self.orders = np.array([1.0, *params.harmonics])
        self.ratios = np.array([1.0, *params.harmonic_ratio])
        self._ox, self._oy = (float(v) for v in params.field_origin_m)
        self._weights = np.ones(6)
        self._n = np.empty(6)
        self._gaps = np.empty(3)
        self._pred = np.empty(6)
        self._jac = np.empty((6, 3))
        self.reset(np.zeros(6) if start_pose is None else start_pose)

    def reset(self, pose: np.ndarray) -> None:
        self.pose = np.array(pose, dtype=float)
        self._last = (float(self.pose[0]), float(self.pose[1]), float(self.pose[5]))
        self._velocity = (0.0, 0.0, 0.0)  # per sample, for the next solve's starting point

    def model(self, u: np.ndarray, gaps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted normalised channels (6,) and their Jacobian (6, 3) w.r.t. (x, y, psi)."""
        pred, jac = np.empty(6), np.empty((6, 3))
        sensor_field(float(u[0]), float(u[1]), float(u[2]), np.asarray(gaps, dtype=float),
                     self.points, self.rotations, self.ratios, self.orders, self.g, self._ox,
                     self._oy, pred, jac)
        return pred, jac

    def decode(self, hall_v: np.ndarray, laser_m: np.ndarray) -> DecodedPose:
        hall, laser = readings(hall_v, laser_m)
        psi0 = float(self.pose[5])
        zthph = self.norm.vertical_f(laser, psi0)
        n, gaps = self.norm.normalise_f(hall, zthph, psi0)
        self._n[:] = n
        self._gaps[:] = gaps
        # start from where the platen will be if it keeps its velocity: one Gauss-Newton step
        # from there is as good as two from the last pose, even at 0.3 m/s
        (lx, ly, lp), (vx, vy, vp) = self._last, self._velocity
        x, y, psi, resid = gauss_newton(
            self._n, self._weights, lx + vx, ly + vy, lp + vp, self._gaps, self.points,
            self.rotations, self.ratios, self.orders, self.g, self._ox, self._oy,
            self.iterations, self._pred, self._jac)
        if not math.isfinite(x):
            raise np.linalg.LinAlgError("quadrature decoder: singular normal equations")
        self.pose = np.array([x, y, zthph[0], zthph[1], zthph[2], psi])
        self._velocity = (x - lx, y - ly, psi - lp)
        self._last = (x, y, psi)
        ox, oy = self._ox, self._oy
        two_pi = 2.0 * math.pi
        ang_x, ang_y = self.g * (x - ox), self.g * (y - oy)
        return DecodedPose(self.pose.copy(), int((ang_x % two_pi) // (math.pi / 4)),
                           int((ang_y % two_pi) // (math.pi / 4)), int(ang_x // two_pi),
                           int(ang_y // two_pi), resid)


def warm_up() -> None:
    """Load (or compile) the decoder's kernels now (see ``stage.field.warm_up``)."""
    field_warm_up()
    pts, rot, one = np.zeros((3, 2)), np.zeros(3), np.ones(1)
    gauss_newton_many(np.zeros((1, 6)), np.ones((1, 6)), np.zeros((1, 3)), np.full((1, 3), 4e-3),
                      pts, rot, one, one, 123.0, 0.0, 0.0, 1)
