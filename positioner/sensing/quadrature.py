"""A better decoder: quadrature over all six channels with harmonic compensation.

Where the paper's decoder reads one sensor per axis and ignores the field's harmonics, this
one fits the platen's (x, y, psi) to all six normalised channels at once, through the same
field model the simulator uses (fundamental plus the 5th and 9th harmonics, each channel's
phase error) with the ratios from the calibration record. It is an atan2 decoder in spirit:
acquisition takes the angle of each quadrature pair by atan2, tracking unwraps it by
starting each Gauss-Newton solve from the last pose, and the harmonic terms remove the
cyclic error. Using every channel averages the electronics noise of three sensors per axis.
"""

from __future__ import annotations

import math

import numpy as np

from .common import DecodedPose, Normaliser, check_readings
from .params import DecoderParams


class QuadratureDecoder:
    name = "quadrature"

    def __init__(self, params: DecoderParams, start_pose: np.ndarray | None = None,
                 iterations: int = 2) -> None:
        self.p = params
        self.norm = Normaliser(params)
        self.g = params.gamma1
        self.iterations = iterations
        self.n = np.array([1.0, *params.harmonics])
        self.ratio = np.array([1.0, *params.harmonic_ratio])
        self.phase = np.asarray(params.phase_rad)
        self.origin = np.asarray(params.field_origin_m)
        self.reset(np.zeros(6) if start_pose is None else start_pose)

    def reset(self, pose: np.ndarray) -> None:
        self.pose = np.array(pose, dtype=float)

    def model(self, u: np.ndarray, gaps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted normalised channels (6,) and their Jacobian (6, 3) w.r.t. (x, y, psi)."""
        x, y, psi = u
        c, s = math.cos(psi), math.sin(psi)
        pts = self.norm.points
        rx = c * pts[:, 0] - s * pts[:, 1]
        ry = s * pts[:, 0] + c * pts[:, 1]
        wx, wy = x + rx - self.origin[0], y + ry - self.origin[1]
        # per sensor and harmonic: (bn/b1) e^(-(n-1) gamma1 gap), relative to the fundamental
        # that the normalisation scaled to 1 at this gap
        decay = self.ratio[None, :] * np.exp(-(self.n[None, :] - 1.0) * self.g * gaps[:, None])
        ax = self.n[None, :] * (self.g * wx[:, None] + self.phase[0::2, None])
        ay = self.n[None, :] * (self.g * wy[:, None] + self.phase[1::2, None])
        fx = (decay * np.sin(ax)).sum(1)
        fy = (decay * np.sin(ay)).sum(1)
        dfx = (decay * self.n * self.g * np.cos(ax)).sum(1)  # d fx / d world x
        dfy = (decay * self.n * self.g * np.cos(ay)).sum(1)
        u_ = c * fx + s * fy  # sensor's own axes
        v_ = -s * fx + c * fy
        pred = np.empty(6)
        pred[0::2], pred[1::2] = u_, v_
        jac = np.empty((6, 3))
        # d world x / d psi = -ry, d world y / d psi = rx; the axes turn too
        jac[0::2, 0], jac[0::2, 1] = c * dfx, s * dfy
        jac[0::2, 2] = c * dfx * (-ry) + s * dfy * rx + v_
        jac[1::2, 0], jac[1::2, 1] = -s * dfx, c * dfy
        jac[1::2, 2] = -s * dfx * (-ry) + c * dfy * rx - u_
        return pred, jac

    def decode(self, hall_v: np.ndarray, laser_m: np.ndarray) -> DecodedPose:
        check_readings(hall_v, laser_m)
        zthph = self.norm.vertical(laser_m, float(self.pose[5]))
        n, gaps = self.norm.normalise(hall_v, zthph, float(self.pose[5]))
        u = np.array([self.pose[0], self.pose[1], self.pose[5]])
        for _ in range(self.iterations):
            pred, jac = self.model(u, gaps)
            r = n - pred
            u = u + np.linalg.solve(jac.T @ jac, jac.T @ r)
        pred, _ = self.model(u, gaps)
        resid = float(np.sqrt(np.mean((n - pred) ** 2)))
        self.pose = np.array([u[0], u[1], zthph[0], zthph[1], zthph[2], u[2]])
        ox, oy = self.origin
        two_pi = 2.0 * math.pi
        ang_x, ang_y = self.g * (u[0] - ox), self.g * (u[1] - oy)
        return DecodedPose(self.pose.copy(), int((ang_x % two_pi) // (math.pi / 4)),
                           int((ang_y % two_pi) // (math.pi / 4)), int(ang_x // two_pi),
                           int(ang_y // two_pi), resid)

    @staticmethod
    def acquire_angle(s: float, c: float) -> float:
        """Angle of a quadrature pair (acquisition, before any tracking)."""
        return math.atan2(s, c)
