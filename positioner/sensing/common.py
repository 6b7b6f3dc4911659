"""What both Hall decoders share: laser geometry, normalisation (eqs. 2-5), the output.

The per-sample work runs on plain floats (``readings``, ``Normaliser.vertical_f`` and
``normalise_f``): on six channels numpy's per-call overhead costs more than the arithmetic.
The array methods are the same computation for callers that hold arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .lasers import LaserGeometry, gaps_at
from .params import DecoderParams


class DecodedPose(NamedTuple):
    """One decoded sample (a named tuple: built every sample, so it is kept cheap)."""

    pose: np.ndarray  # (6,) x, y, z, theta, phi, psi
    section_x: int = -1
    section_y: int = -1
    pitch_x: int = 0
    pitch_y: int = 0
    residual: float = 0.0


class Normaliser:
    """Sensor voltages -> normalised field ~ sin(angle), in each sensor's own axes."""

    def __init__(self, p: DecoderParams) -> None:
        p.check()
        self.p = p
        self.omega = np.asarray(p.omega)
        self.offset = np.asarray(p.offset_v)
        self.points = np.asarray(p.sensor_points_m)
        self.lasers = np.asarray(p.laser_points_m)
        # each Hall sensor's gap at rest: the nominal air gap plus its own height
        self.sensor_gap0 = [p.z0_m + float(h) for h in p.sensor_height_offset_m]
        self._lasers = LaserGeometry(self.lasers, p.z0_m)
        self._pts = [(float(x), float(y)) for x, y in self.points]
        self._omega = [float(w) for w in p.omega]
        self._offset = [float(o) for o in p.offset_v]
        self._g = float(p.gamma1)
        self._gap_ref = float(p.gap_ref_m)

    def vertical_f(self, laser_m: Sequence[float], psi: float) -> tuple[float, float, float]:
        """(z, theta, phi) from the three laser distances."""
        return self._lasers.decode(laser_m, psi)

    def normalise_f(self, hall_v: Sequence[float], zthph: Sequence[float], psi: float
                    ) -> tuple[list[float], list[float]]:
        """Normalised channels (6) and the gap at each Hall sensor (3), as floats."""
        gaps = gaps_at(self._pts, zthph, self.sensor_gap0, psi)
        g, ref, w, o = self._g, self._gap_ref, self._omega, self._offset
        n = []
        for k, gap in enumerate(gaps):
            amp = math.exp(g * (gap - ref))
            n.append(w[2 * k] * (hall_v[2 * k] - o[2 * k]) * amp)
            n.append(w[2 * k + 1] * (hall_v[2 * k + 1] - o[2 * k + 1]) * amp)
        return n, gaps

    def vertical(self, laser_m: np.ndarray, psi: float) -> np.ndarray:
        return np.array(self.vertical_f(np.asarray(laser_m, dtype=float).tolist(), psi))

    def normalise(self, hall_v: np.ndarray, zthph: np.ndarray, psi: float) -> tuple[
            np.ndarray, np.ndarray]:
        """Normalised channels (6,) and the gap at each Hall sensor (3,)."""
        n, gaps = self.normalise_f(np.asarray(hall_v, dtype=float).tolist(),
                                   np.asarray(zthph, dtype=float).tolist(), psi)
        return np.array(n), np.array(gaps)


def readings(hall_v: np.ndarray, laser_m: np.ndarray) -> tuple[list[float], list[float]]:
    """The sample as plain floats, refused unless it is 6 finite Hall voltages and 3 finite
    laser distances."""
    hall = hall_v.tolist() if isinstance(hall_v, np.ndarray) else [float(v) for v in hall_v]
    laser = laser_m.tolist() if isinstance(laser_m, np.ndarray) else [float(v) for v in laser_m]
    if len(hall) != 6 or len(laser) != 3:
        raise ValueError("decoder: expected 6 Hall voltages and 3 laser distances")
    if not math.isfinite(sum(hall) + sum(laser)):
        raise ValueError("decoder: NaN or infinite sensor reading")
    return hall, laser


def check_readings(hall_v: np.ndarray, laser_m: np.ndarray) -> None:
    readings(hall_v, laser_m)


_PI, _TWO_PI = math.pi, 2.0 * math.pi


def wrap(a: float) -> float:
    """The angle in [-pi, pi)."""
    return (a + _PI) % _TWO_PI - _PI
