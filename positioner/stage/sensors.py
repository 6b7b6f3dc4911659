"""Two-axis Hall sensors, the A/D path, and the laser distance sensors.

Pose convention everywhere: (x, y, z, theta, phi, psi) with x, y the platen centre over the
matrix (m), z the deviation of the air gap from its nominal z0 (m), theta/phi the small tilts
about x/y and psi the rotation about z (rad). Channel order of the six Hall voltages is
A_x, A_y, B_x, B_y, C_x, C_y (DESIGN.md section 3).
"""

from __future__ import annotations

import math

import numpy as np

from .field import harmonic_amplitudes
from .noise import NoiseSource, quantize
from .params import RigParams

HALL_CHANNELS = ("A_x", "A_y", "B_x", "B_y", "C_x", "C_y")


def body_points_world(pose: np.ndarray, points: np.ndarray, z_nominal: float) -> tuple[
        np.ndarray, np.ndarray, np.ndarray]:
    """World (x, y) and gap z of platen-frame points (N, 2) for a pose (small tilts)."""
    x, y, z, theta, phi, psi = pose[0], pose[1], pose[2], pose[3], pose[4], pose[5]
    c, s = math.cos(psi), math.sin(psi)
    rx = c * points[:, 0] - s * points[:, 1]
    ry = s * points[:, 0] + c * points[:, 1]
    gap = (z_nominal + z) + ry * theta - rx * phi
    return x + rx, y + ry, gap


class HallModel:
    """Noise-free forward map pose -> field in each sensor's axes -> output voltage."""

    def __init__(self, rig: RigParams) -> None:
        self.rig = rig
        self.points = np.asarray(rig.sensor_points_m, dtype=float)
        self.harmonics = np.asarray(rig.harmonics, dtype=float)
        self.bn = harmonic_amplitudes(rig.mu0_ms_t, rig.harmonics)
        self.z_sensor = rig.z0_m + rig.hall.height_offset_m
        h = rig.hall
        self.scale = h.sensitivity_v_per_t * np.asarray(h.gains)
        self.offsets = np.asarray(h.offsets_v)
        self._pts = [(float(px), float(py)) for px, py in self.points]
        self._terms = [(float(n), float(b)) for n, b in zip(self.harmonics, self.bn)]

    def field(self, pose: np.ndarray) -> np.ndarray:
        """Flux density (T) along each sensor's own axes, order A_x, A_y, B_x, B_y, C_x, C_y.

        The model of ``field.in_plane_field`` at three points, in scalar code (it runs every
        sample; on arrays this small plain floats are several times faster than numpy)."""
        x, y, z, theta, phi, psi = pose.tolist()[:6] if isinstance(pose, np.ndarray) \
            else [float(v) for v in pose[:6]]
        c, s = math.cos(psi), math.sin(psi)
        g = self.rig.gamma1
        ox, oy = self.rig.field_origin_m
        out = np.empty(6)
        for k, (px, py) in enumerate(self._pts):
            rx, ry = c * px - s * py, s * px + c * py
            gap = self.z_sensor + z + ry * theta - rx * phi
            ax, ay = g * (x + rx - ox), g * (y + ry - oy)
            bx = by = 0.0
            for n, b in self._terms:
                amp = b * math.exp(-n * g * gap)
                bx += amp * math.sin(n * ax)
                by += amp * math.sin(n * ay)
            out[2 * k] = c * bx + s * by  # sensor x axis is rotated with the platen
            out[2 * k + 1] = -s * bx + c * by
        return out

    def volts(self, pose: np.ndarray) -> np.ndarray:
        return self.scale * self.field(pose) + self.offsets


class HallSensors:
    """What the A/D card reads: field + resolution noise, electronics noise, offset, 16 bit."""

    def __init__(self, rig: RigParams, noise: NoiseSource) -> None:
        self.model = HallModel(rig)
        self.noise = noise
        self.h = rig.hall

    def read(self, pose: np.ndarray) -> np.ndarray:
        b = self.model.field(pose) + self.noise.normal("hall.field", 6, self.h.resolution_t)
        v = self.model.scale * b + self.model.offsets
        v = v + self.noise.normal("hall.electronics", 6, self.h.electronics_noise_v)
        return quantize(v, self.h.adc_range_v, self.h.adc_bits)


class LaserModel:
    """Three vertical laser distance sensors: each reads the local gap (m)."""

    def __init__(self, rig: RigParams) -> None:
        self.rig = rig
        self.points = np.asarray(rig.laser.points_m, dtype=float)

    def distances(self, pose: np.ndarray) -> np.ndarray:
        return body_points_world(pose, self.points, self.rig.z0_m)[2]


class LaserSensors:
    def __init__(self, rig: RigParams, noise: NoiseSource) -> None:
        self.model = LaserModel(rig)
        self.noise = noise
        self.p = rig.laser

    def read(self, pose: np.ndarray) -> np.ndarray:
        d = self.model.distances(pose) + self.noise.normal("laser", 3, self.p.noise_m)
        return np.round(d / self.p.resolution_m) * self.p.resolution_m
