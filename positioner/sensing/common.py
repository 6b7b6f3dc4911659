"""What both Hall decoders share (compiled): the laser geometry, the normalisation of eqs.
2-5, the decoder's parameters as packed terms, and the decoded output.

``DecoderTerms`` is a calibration record's numbers as the compiled decoders need them;
``decoder_terms`` builds them from ``DecoderParams`` and packs them (``stage.packing``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from positioner.stage.geometry import lever, point_gaps
from positioner.stage.packing import member, pack, scalar

from .params import DecoderParams

QUADRATURE, PAPER = 0, 1
KINDS = {"quadrature": QUADRATURE, "paper": PAPER}
# the decoder's state: pose 6; quadrature: last x, y, psi and their change per sample;
# paper: tracked angles (x of A, y of A, y of B, x of C), primary sensor and carried offset
# of each pair
STATE_SIZE = 60
S_POSE, S_LAST, S_VEL, S_ANGLES, S_PRIMARY, S_OFFSETS = 0, 6, 9, 12, 16, 18
# then working space of the per-sample functions (no allocation): n 6, gaps 3, prediction 6,
# Jacobian 18, weights 6 (ones)
S_N, S_GAPS, S_PRED, S_JAC, S_ONES = 20, 26, 29, 35, 53
# the decoded output: pose 6, section x, section y, pitch x, pitch y, residual
OUT_SIZE = 11
# decode's status
OK, BAD_READING, SINGULAR = 0, 1, 2


class DecodedPose(NamedTuple):
    """One decoded sample."""

    pose: np.ndarray  # (6,) x, y, z, theta, phi, psi
    section_x: int = -1
    section_y: int = -1
    pitch_x: int = 0
    pitch_y: int = 0
    residual: float = 0.0


class DecoderTerms(NamedTuple):
    kind: int  # QUADRATURE or PAPER
    gamma1: float
    origin_x: float
    origin_y: float
    points: np.ndarray  # (3, 2) the sensors' platen-frame places
    rotations: np.ndarray  # (3,)
    gap0: np.ndarray  # (3,) each sensor's gap at rest (z0 + its height)
    gap_ref: float  # the gap at which omega holds
    omega: np.ndarray  # (6,)
    offsets: np.ndarray  # (6,)
    laser_points: np.ndarray  # (3, 2)
    z0: float
    ratios: np.ndarray  # (H,) bn/b1 of the field model, n = 1 first
    orders: np.ndarray  # (H,)
    alpha: np.ndarray  # (8,) eqs. 6-7
    beta: np.ndarray  # (8,)
    iterations: int  # quadrature: Gauss-Newton steps per sample
    ab: float  # eq. 8's AB
    ac: float  # the lever of the triangle read along x (A to C)


def decoder_terms(p: DecoderParams, kind: str, iterations: int = 1) -> tuple[
        np.ndarray, np.ndarray]:
    """The packed terms of a decoder on a parameter set (checked first)."""
    p.check()
    pts = np.ascontiguousarray(p.sensor_points_m, dtype=float)
    ratios = np.array([1.0, *p.harmonic_ratio])
    return pack([KINDS[kind], p.gamma1, p.field_origin_m[0], p.field_origin_m[1], pts,
                 np.asarray(p.sensor_rotation_rad, dtype=float),
                 p.z0_m + np.asarray(p.sensor_height_offset_m, dtype=float), p.gap_ref_m,
                 np.asarray(p.omega, dtype=float), np.asarray(p.offset_v, dtype=float),
                 np.ascontiguousarray(p.laser_points_m, dtype=float), p.z0_m, ratios,
                 np.array([1.0, *p.harmonics], dtype=float), np.asarray(p.alpha, dtype=float),
                 np.asarray(p.beta, dtype=float), int(iterations),
                 math.hypot(*(pts[1] - pts[0])), math.hypot(*(pts[2] - pts[0]))])


@njit(cache=True, error_model="numpy")
def unpack_decoder(buf: np.ndarray, index: np.ndarray) -> DecoderTerms:
    return DecoderTerms(
        int(scalar(buf, index, 0)), scalar(buf, index, 1), scalar(buf, index, 2),
        scalar(buf, index, 3), member(buf, index, 4).reshape((3, 2)), member(buf, index, 5),
        member(buf, index, 6), scalar(buf, index, 7), member(buf, index, 8),
        member(buf, index, 9), member(buf, index, 10).reshape((3, 2)), scalar(buf, index, 11),
        member(buf, index, 12), member(buf, index, 13), member(buf, index, 14),
        member(buf, index, 15), int(scalar(buf, index, 16)), scalar(buf, index, 17),
        scalar(buf, index, 18))


_PI, _TWO_PI = math.pi, 2.0 * math.pi


@njit(cache=True, error_model="numpy")
def wrap(a: float) -> float:
    """The angle in [-pi, pi)."""
    return (a + _PI) % _TWO_PI - _PI


@njit(cache=True, error_model="numpy")
def solve3(a00: float, a01: float, a02: float, a10: float, a11: float, a12: float,
           a20: float, a21: float, a22: float, b0: float, b1: float, b2: float
           ) -> tuple[float, float, float, bool]:
    """A 3x3 system by Cramer's rule; the last value is False where it is singular."""
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det == 0.0 or not math.isfinite(det):
        return 0.0, 0.0, 0.0, False
    x0 = (b0 * c00 + b1 * (a02 * a21 - a01 * a22) + b2 * (a01 * a12 - a02 * a11)) / det
    x1 = (b0 * c01 + b1 * (a00 * a22 - a02 * a20) + b2 * (a02 * a10 - a00 * a12)) / det
    x2 = (b0 * c02 + b1 * (a01 * a20 - a00 * a21) + b2 * (a00 * a11 - a01 * a10)) / det
    return x0, x1, x2, True


@njit(cache=True, error_model="numpy")
def vertical(laser_points: np.ndarray, z0: float, gaps: np.ndarray, psi: float) -> tuple[
        float, float, float, bool]:
    """(z, theta, phi) from the three laser distances: each laser at platen point p reads the
    gap z0 + z + r_y theta - r_x phi (r = R(psi) p); three readings, one 3x3 solve."""
    c, s = math.cos(psi), math.sin(psi)
    rx0, ry0 = lever(c, s, laser_points[0, 0], laser_points[0, 1])
    rx1, ry1 = lever(c, s, laser_points[1, 0], laser_points[1, 1])
    rx2, ry2 = lever(c, s, laser_points[2, 0], laser_points[2, 1])
    return solve3(1.0, ry0, -rx0, 1.0, ry1, -rx1, 1.0, ry2, -rx2, gaps[0] - z0, gaps[1] - z0,
                  gaps[2] - z0)


@njit(cache=True, error_model="numpy")
def normalise(t: DecoderTerms, hall: np.ndarray, z: float, theta: float, phi: float,
              psi: float, n: np.ndarray, gaps: np.ndarray) -> None:
    """Eqs. 2-5: n_j = omega_j (V_j - offset_j), rescaled by e^(gamma1 (gap - gap_ref)) with
    the gap each sensor is at (from the lasers), so n_j ~ sin(electrical angle) at any
    height; and those gaps."""
    gaps[:] = t.gap0
    point_gaps(z, theta, phi, psi, t.points, gaps)
    for k in range(3):
        amp = math.exp(t.gamma1 * (gaps[k] - t.gap_ref))
        for j in (2 * k, 2 * k + 1):
            n[j] = t.omega[j] * (hall[j] - t.offsets[j]) * amp


@njit(cache=True, error_model="numpy")
def finite_reading(hall: np.ndarray, laser: np.ndarray) -> bool:
    total = 0.0
    for v in hall:
        total += v
    for v in laser:
        total += v
    return math.isfinite(total)


def readings(hall_v: np.ndarray, laser_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sample as float arrays, refused unless it is 6 finite Hall voltages and 3 finite
    laser distances."""
    hall, laser = np.asarray(hall_v, dtype=float), np.asarray(laser_m, dtype=float)
    if hall.shape != (6,) or laser.shape != (3,):
        raise ValueError("decoder: expected 6 Hall voltages and 3 laser distances")
    if not finite_reading(hall, laser):
        raise ValueError("decoder: NaN or infinite sensor reading")
    return hall, laser


class Normaliser:
    """The normalisation of one parameter set, for callers that hold arrays (the fits)."""

    def __init__(self, p: DecoderParams) -> None:
        self.p = p
        self.buf, self.index = decoder_terms(p, "quadrature")
        self._lasers = np.ascontiguousarray(p.laser_points_m, dtype=float)

    def vertical(self, laser_m: np.ndarray, psi: float) -> tuple[float, float, float]:
        z, th, ph, ok = vertical(self._lasers, self.p.z0_m,
                                 np.asarray(laser_m, dtype=float), float(psi))
        if not ok:
            raise np.linalg.LinAlgError("singular 3x3 system")
        return z, th, ph

    def normalise(self, hall_v: np.ndarray, zthph: tuple[float, float, float], psi: float
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Normalised channels (6,) and the gap at each Hall sensor (3,)."""
        n, gaps = np.empty(6), np.empty(3)
        _normalise_packed(self.buf, self.index, np.asarray(hall_v, dtype=float),
                          float(zthph[0]), float(zthph[1]), float(zthph[2]), float(psi), n,
                          gaps)
        return n, gaps


@njit(cache=True, error_model="numpy")
def _normalise_packed(buf: np.ndarray, index: np.ndarray, hall: np.ndarray, z: float,
                      theta: float, phi: float, psi: float, n: np.ndarray,
                      gaps: np.ndarray) -> None:
    normalise(unpack_decoder(buf, index), hall, z, theta, phi, psi, n, gaps)
