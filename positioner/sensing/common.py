"""What both Hall decoders share: laser geometry, normalisation (eqs. 2-5), the output."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .lasers import decode_lasers, sensor_gaps
from .params import DecoderParams


@dataclass(frozen=True)
class DecodedPose:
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
        self.sensor_gap0 = p.z0_m + p.sensor_height_offset_m

    def vertical(self, laser_m: np.ndarray, psi: float) -> np.ndarray:
        return decode_lasers(laser_m, self.lasers, self.p.z0_m, psi)

    def normalise(self, hall_v: np.ndarray, zthph: np.ndarray, psi: float) -> tuple[
            np.ndarray, np.ndarray]:
        """Normalised channels (6,) and the gap at each Hall sensor (3,)."""
        gaps = sensor_gaps(zthph, self.points, self.sensor_gap0, psi)
        amp = np.exp(self.p.gamma1 * (gaps - self.p.gap_ref_m))
        n = self.omega * (np.asarray(hall_v) - self.offset) * np.repeat(amp, 2)
        return n, gaps


def check_readings(hall_v: np.ndarray, laser_m: np.ndarray) -> None:
    if len(hall_v) != 6 or len(laser_m) != 3:
        raise ValueError("decoder: expected 6 Hall voltages and 3 laser distances")
    if not math.isfinite(float(np.sum(hall_v)) + float(np.sum(laser_m))):
        raise ValueError("decoder: NaN or infinite sensor reading")


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi

