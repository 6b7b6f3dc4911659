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
from .motor import floats
from .noise import NoiseSource, quantize_values, rint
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
        # per harmonic: n, bn and the decay exponent's factor -n gamma1
        g = rig.gamma1
        self._terms = [(float(n), float(b), -float(n) * g) for n, b in zip(self.harmonics, self.bn)]
        self._scale = self.scale.tolist()
        self._offsets = self.offsets.tolist()

    def field_values(self, pose: list[float]) -> list[float]:
        """``field`` on a pose of six floats, as six floats."""
        x, y, z, theta, phi, psi = pose
        c, s = math.cos(psi), math.sin(psi)
        g = self.rig.gamma1
        ox, oy = self.rig.field_origin_m
        out = []
        for px, py in self._pts:
            rx, ry = c * px - s * py, s * px + c * py
            gap = self.z_sensor + z + ry * theta - rx * phi
            ax, ay = g * (x + rx - ox), g * (y + ry - oy)
            bx = by = 0.0
            for n, b, decay in self._terms:
                amp = b * math.exp(decay * gap)
                bx += amp * math.sin(n * ax)
                by += amp * math.sin(n * ay)
            out.append(c * bx + s * by)  # sensor x axis is rotated with the platen
            out.append(-s * bx + c * by)
        return out

    def field(self, pose: np.ndarray) -> np.ndarray:
        """Flux density (T) along each sensor's own axes, order A_x, A_y, B_x, B_y, C_x, C_y.

        The model of ``field.in_plane_field`` at three points, in scalar code (it runs every
        sample; on arrays this small plain floats are several times faster than numpy)."""
        return np.array(self.field_values(floats(pose, 6)))

    def volts(self, pose: np.ndarray) -> np.ndarray:
        return self.scale * self.field(pose) + self.offsets


class HallSensors:
    """What the A/D card reads: field + resolution noise, electronics noise, offset, 16 bit."""

    def __init__(self, rig: RigParams, noise: NoiseSource) -> None:
        self.model = HallModel(rig)
        self.noise = noise
        self.h = rig.hall

    def read_values(self, pose: list[float]) -> list[float]:
        """``read`` on a pose of six floats, as six floats (same noise draws, same order)."""
        h = self.h
        m = self.model
        field_noise = self.noise.normals("hall.field", 6)
        elec_noise = self.noise.normals("hall.electronics", 6)
        rt, ev = h.resolution_t, h.electronics_noise_v
        v = [k * (b + nb * rt) + o + ne * ev for b, nb, k, o, ne in
             zip(m.field_values(pose), field_noise, m._scale, m._offsets, elec_noise)]
        return quantize_values(v, h.adc_range_v, h.adc_bits)

    def read(self, pose: np.ndarray) -> np.ndarray:
        return np.array(self.read_values(floats(pose, 6)))


class LaserModel:
    """Three vertical laser distance sensors: each reads the local gap (m)."""

    def __init__(self, rig: RigParams) -> None:
        self.rig = rig
        self.points = np.asarray(rig.laser.points_m, dtype=float)
        self._pts = [(float(px), float(py)) for px, py in self.points]

    def distance_values(self, pose: list[float]) -> list[float]:
        """``distances`` on a pose of six floats: ``body_points_world``'s gap, in scalar code."""
        _, _, z, theta, phi, psi = pose
        c, s = math.cos(psi), math.sin(psi)
        z_level = self.rig.z0_m + z
        return [z_level + (s * px + c * py) * theta - (c * px - s * py) * phi
                for px, py in self._pts]

    def distances(self, pose: np.ndarray) -> np.ndarray:
        return np.array(self.distance_values(floats(pose, 6)))


class LaserSensors:
    def __init__(self, rig: RigParams, noise: NoiseSource) -> None:
        self.model = LaserModel(rig)
        self.noise = noise
        self.p = rig.laser

    def read_values(self, pose: list[float]) -> list[float]:
        """``read`` on a pose of six floats, as three floats."""
        res, sigma = self.p.resolution_m, self.p.noise_m
        noise = self.noise.normals("laser", 3)
        return [rint((d + n * sigma) / res) * res
                for d, n in zip(self.model.distance_values(pose), noise)]

    def read(self, pose: np.ndarray) -> np.ndarray:
        return np.array(self.read_values(floats(pose, 6)))
