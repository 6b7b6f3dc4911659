"""A better decoder: quadrature over all six channels with harmonic compensation.

Where the paper's decoder reads one sensor per axis and ignores the field's harmonics, this
one fits the platen's (x, y, psi) to all six normalised channels at once, through the same
field model the simulator uses (fundamental plus the 5th and 9th harmonics, each channel's
phase error) with the ratios from the calibration record. It is an atan2 decoder in spirit
(the least-squares angle of the quadrature pairs), started from the homed pose (the pitch
count is not observable), unwrapped by starting each Gauss-Newton solve from the last pose
moved on by the last velocity (one step per sample then suffices, even at the 0.3 m/s of
Section V); the harmonic terms remove the cyclic error, and using every channel averages the
electronics noise of three sensors per axis.
"""

from __future__ import annotations

import math

import numpy as np

from .common import DecodedPose, Normaliser, readings
from .linalg import cramer3
from .params import DecoderParams


class QuadratureDecoder:
    name = "quadrature"

    def __init__(self, params: DecoderParams, start_pose: np.ndarray | None = None,
                 iterations: int = 1) -> None:
        self.p = params
        self.norm = Normaliser(params)
        self.g = float(params.gamma1)
        self.iterations = iterations
        self.n = np.array([1.0, *params.harmonics])
        self.ratio = np.array([1.0, *params.harmonic_ratio])
        self.phase = np.asarray(params.phase_rad)
        self.origin = np.asarray(params.field_origin_m)
        self._ox, self._oy = (float(v) for v in params.field_origin_m)
        self._pts = [(float(a), float(b)) for a, b in params.sensor_points_m]
        self._phase = [float(v) for v in params.phase_rad]
        self._terms = [(float(n), float(r)) for n, r in zip(self.n, self.ratio)]
        self.reset(np.zeros(6) if start_pose is None else start_pose)

    def reset(self, pose: np.ndarray) -> None:
        self.pose = np.array(pose, dtype=float)
        self._last = (float(self.pose[0]), float(self.pose[1]), float(self.pose[5]))
        self._velocity = (0.0, 0.0, 0.0)  # per sample, for the next solve's starting point

    def model(self, u: np.ndarray, gaps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted normalised channels (6,) and their Jacobian (6, 3) w.r.t. (x, y, psi)."""
        pred, jac = self._model_f(float(u[0]), float(u[1]), float(u[2]),
                                  [float(v) for v in gaps])
        return np.array(pred), np.array(jac)

    def _model_f(self, x: float, y: float, psi: float, gaps: list[float]) -> tuple[
            list[float], list[tuple[float, float, float]]]:
        """``model`` on plain floats: scalar loops over three sensors and a few harmonics (on
        arrays this small, plain floats are several times faster than numpy, and this runs
        every sample)."""
        c, s = math.cos(psi), math.sin(psi)
        g, ox, oy = self.g, self._ox, self._oy
        pred: list[float] = []
        jac: list[tuple[float, float, float]] = []
        for k in range(3):
            px, py = self._pts[k]
            rx, ry = c * px - s * py, s * px + c * py
            wx, wy = x + rx - ox, y + ry - oy
            gap = gaps[k]
            fx = fy = dfx = dfy = 0.0
            for n, ratio in self._terms:
                decay = ratio if n == 1.0 else ratio * math.exp(-(n - 1.0) * g * gap)
                ax = n * (g * wx + self._phase[2 * k])
                ay = n * (g * wy + self._phase[2 * k + 1])
                fx += decay * math.sin(ax)
                fy += decay * math.sin(ay)
                dfx += decay * n * g * math.cos(ax)
                dfy += decay * n * g * math.cos(ay)
            uu, vv = c * fx + s * fy, -s * fx + c * fy  # sensor's own axes
            pred += (uu, vv)
            # d world x / d psi = -ry, d world y / d psi = rx; the axes turn too
            jac.append((c * dfx, s * dfy, -c * dfx * ry + s * dfy * rx + vv))
            jac.append((-s * dfx, c * dfy, s * dfx * ry + c * dfy * rx - uu))
        return pred, jac

    def decode(self, hall_v: np.ndarray, laser_m: np.ndarray) -> DecodedPose:
        hall, laser = readings(hall_v, laser_m)
        psi0 = float(self.pose[5])
        zthph = self.norm.vertical_f(laser, psi0)
        n, gaps = self.norm.normalise_f(hall, zthph, psi0)
        # start from where the platen will be if it keeps its velocity: one Gauss-Newton step
        # from there is as good as two from the last pose, even at 0.3 m/s
        (lx, ly, lp), (vx, vy, vp) = self._last, self._velocity
        x, y, psi = lx + vx, ly + vy, lp + vp
        resid = 0.0
        for _ in range(self.iterations):
            pred, jac = self._model_f(x, y, psi, gaps)
            # normal equations J^T J du = J^T r, accumulated channel by channel
            h00 = h01 = h02 = h11 = h12 = h22 = b0 = b1 = b2 = rr = 0.0
            for nj, pj, (j0, j1, j2) in zip(n, pred, jac):
                r = nj - pj
                rr += r * r
                h00 += j0 * j0
                h01 += j0 * j1
                h02 += j0 * j2
                h11 += j1 * j1
                h12 += j1 * j2
                h22 += j2 * j2
                b0 += j0 * r
                b1 += j1 * r
                b2 += j2 * r
            resid = math.sqrt(rr / 6.0)  # before this update: a tracking diagnostic
            dx, dy, dp = cramer3(h00, h01, h02, h01, h11, h12, h02, h12, h22, b0, b1, b2)
            x, y, psi = x + dx, y + dy, psi + dp
        self.pose = np.array([x, y, zthph[0], zthph[1], zthph[2], psi])
        self._velocity = (x - lx, y - ly, psi - lp)
        self._last = (x, y, psi)
        ox, oy = self._ox, self._oy
        two_pi = 2.0 * math.pi
        ang_x, ang_y = self.g * (x - ox), self.g * (y - oy)
        return DecodedPose(self.pose.copy(), int((ang_x % two_pi) // (math.pi / 4)),
                           int((ang_y % two_pi) // (math.pi / 4)), int(ang_x // two_pi),
                           int(ang_y // two_pi), resid)
