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

from .common import DecodedPose, Normaliser, check_readings
from .linalg import solve3
from .params import DecoderParams


class QuadratureDecoder:
    name = "quadrature"

    def __init__(self, params: DecoderParams, start_pose: np.ndarray | None = None,
                 iterations: int = 1) -> None:
        self.p = params
        self.norm = Normaliser(params)
        self.g = params.gamma1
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
        self._last = np.array([self.pose[0], self.pose[1], self.pose[5]])
        self._velocity = np.zeros(3)  # per sample, for the next solve's starting point

    def model(self, u: np.ndarray, gaps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted normalised channels (6,) and their Jacobian (6, 3) w.r.t. (x, y, psi).

        Scalar loops over three sensors and a few harmonics: on arrays this small, plain
        floats are several times faster than numpy, and this runs every sample."""
        x, y, psi = float(u[0]), float(u[1]), float(u[2])
        c, s = math.cos(psi), math.sin(psi)
        g, ox, oy = self.g, self._ox, self._oy
        pred = np.empty(6)
        jac = np.empty((6, 3))
        for k in range(3):
            px, py = self._pts[k]
            rx, ry = c * px - s * py, s * px + c * py
            wx, wy = x + rx - ox, y + ry - oy
            gap = float(gaps[k])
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
            pred[2 * k], pred[2 * k + 1] = uu, vv
            # d world x / d psi = -ry, d world y / d psi = rx; the axes turn too
            jac[2 * k, 0], jac[2 * k, 1] = c * dfx, s * dfy
            jac[2 * k, 2] = -c * dfx * ry + s * dfy * rx + vv
            jac[2 * k + 1, 0], jac[2 * k + 1, 1] = -s * dfx, c * dfy
            jac[2 * k + 1, 2] = s * dfx * ry + c * dfy * rx - uu
        return pred, jac

    def decode(self, hall_v: np.ndarray, laser_m: np.ndarray) -> DecodedPose:
        check_readings(hall_v, laser_m)
        zthph = self.norm.vertical(laser_m, float(self.pose[5]))
        n, gaps = self.norm.normalise(hall_v, zthph, float(self.pose[5]))
        # start from where the platen will be if it keeps its velocity: one Gauss-Newton step
        # from there is as good as two from the last pose, even at 0.3 m/s
        u = self._last + self._velocity
        resid = 0.0
        for _ in range(self.iterations):
            pred, jac = self.model(u, gaps)
            r = n - pred
            resid = float(np.sqrt(np.mean(r * r)))  # before this update: a tracking diagnostic
            u = u + solve3(jac.T @ jac, jac.T @ r)
        self.pose = np.array([u[0], u[1], zthph[0], zthph[1], zthph[2], u[2]])
        self._velocity = u - self._last
        self._last = u
        ox, oy = self.origin
        two_pi = 2.0 * math.pi
        ang_x, ang_y = self.g * (u[0] - ox), self.g * (u[1] - oy)
        return DecodedPose(self.pose.copy(), int((ang_x % two_pi) // (math.pi / 4)),
                           int((ang_y % two_pi) // (math.pi / 4)), int(ang_x // two_pi),
                           int(ang_y // two_pi), resid)
