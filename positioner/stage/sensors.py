"""Two-axis Hall sensors, the A/D path, and the laser distance sensors.

Pose convention everywhere: (x, y, z, theta, phi, psi) with x, y the platen centre over the
matrix (m), z the deviation of the air gap from its nominal z0 (m), theta/phi the small tilts
about x/y and psi the rotation about z (rad). Channel order of the six Hall voltages is
A_x, A_y, B_x, B_y, C_x, C_y (DESIGN.md section 3).
"""

from __future__ import annotations

import math

import numpy as np

from .field import harmonic_amplitudes, harmonic_ratios, sensor_field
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
    """Noise-free forward map pose -> field in each sensor's axes -> output voltage, for the
    rig as built (its placement, rotation and height per sensor, gain and offset per
    channel). The field is ``field.sensor_field``."""

    def __init__(self, rig: RigParams) -> None:
        self.rig = rig
        h = rig.hall
        self.points = np.ascontiguousarray(rig.sensor_points_m, dtype=float)
        self.rotations = np.asarray(h.rotations_rad, dtype=float)
        self.heights = np.asarray(h.height_offsets_m, dtype=float)
        self.orders = np.asarray(rig.harmonics, dtype=float)
        self.ratios = harmonic_ratios(rig.harmonics)
        self.b1 = float(harmonic_amplitudes(rig.mu0_ms_t, rig.harmonics)[0])
        self.scale = h.sensitivity_v_per_t * np.asarray(h.gains)
        self.offsets = np.asarray(h.offsets_v)
        self._pts = [(float(px), float(py)) for px, py in self.points]
        self._gap0 = [rig.z0_m + float(v) for v in self.heights]
        self._scale = self.scale.tolist()
        self._offsets = self.offsets.tolist()
        self._gaps = np.empty(3)
        self._out = np.empty(6)
        self._jac = np.empty((6, 3))

    def field_values(self, pose: list[float]) -> list[float]:
        """``field`` on a pose of six floats, as six floats."""
        x, y, z, theta, phi, psi = pose
        c, s = math.cos(psi), math.sin(psi)
        g = self.rig.gamma1
        gaps, fund = self._gaps, []
        for k, ((px, py), gap0) in enumerate(zip(self._pts, self._gap0)):
            rx, ry = c * px - s * py, s * px + c * py
            gap = gap0 + z + ry * theta - rx * phi
            gaps[k] = gap
            fund.append(self.b1 * math.exp(-g * gap))
        ox, oy = self.rig.field_origin_m
        sensor_field(x, y, psi, gaps, self.points, self.rotations, self.ratios, self.orders,
                     g, ox, oy, self._out, self._jac)
        rel = self._out.tolist()
        return [rel[j] * fund[j >> 1] for j in range(6)]

    def field(self, pose: np.ndarray) -> np.ndarray:
        """Flux density (T) along each sensor's own axes, order A_x, A_y, B_x, B_y, C_x, C_y."""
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
