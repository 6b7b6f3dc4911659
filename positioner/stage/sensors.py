"""Two-axis Hall sensors, the A/D path, and the laser distance sensors (compiled).

Channel order of the six Hall voltages is A_x, A_y, B_x, B_y, C_x, C_y (DESIGN.md section 3);
the pose convention is ``geometry``'s. The field is ``field.sensor_field`` at each sensor's
place, rotation and height; what the A/D card reads adds Table II's 2 uT resolution (as white
field noise), the electronics noise, the channel's gain and offset, and the 16-bit converter.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numba import njit

from .field import sensor_field
from .geometry import point_gaps
from .harmonics import fundamental_t, harmonic_amplitudes, harmonic_ratios
from .noise import NoiseSource, convert, to_grid
from .packing import member, scalar
from .params import RigParams

HALL_CHANNELS = ("A_x", "A_y", "B_x", "B_y", "C_x", "C_y")


class HallTerms(NamedTuple):
    """The Hall sensors of a rig as built, as the compiled code needs them."""

    points: np.ndarray  # (3, 2) platen-frame places, m
    rotations: np.ndarray  # (3,) rad
    gap0: np.ndarray  # (3,) each sensor's gap at rest: z0 + its height, m
    scale: np.ndarray  # (6,) sensitivity x gain, V/T
    offsets: np.ndarray  # (6,) V
    ratios: np.ndarray  # (H,) bn/b1 of the field's harmonics, n = 1 first
    orders: np.ndarray  # (H,) n
    b1: float  # fundamental at the magnet surface, T
    gamma1: float
    origin_x: float
    origin_y: float
    resolution_t: float
    noise_v: float
    adc_range_v: float
    adc_bits: int


class LaserTerms(NamedTuple):
    points: np.ndarray  # (3, 2)
    z0: float
    noise_m: float
    resolution_m: float


def hall_terms(rig: RigParams) -> HallTerms:
    h = rig.hall
    return HallTerms(
        np.ascontiguousarray(rig.sensor_points_m, dtype=float),
        np.asarray(h.rotations_rad, dtype=float),
        rig.z0_m + np.asarray(h.height_offsets_m, dtype=float),
        h.sensitivity_v_per_t * np.asarray(h.gains, dtype=float),
        np.asarray(h.offsets_v, dtype=float), harmonic_ratios(rig.harmonics),
        np.asarray(rig.harmonics, dtype=float),
        float(harmonic_amplitudes(rig.mu0_ms_t, rig.harmonics)[0]), float(rig.gamma1),
        float(rig.field_origin_m[0]), float(rig.field_origin_m[1]), float(h.resolution_t),
        float(h.electronics_noise_v), float(h.adc_range_v), int(h.adc_bits))


def laser_terms(rig: RigParams) -> LaserTerms:
    return LaserTerms(np.ascontiguousarray(rig.laser.points_m, dtype=float), float(rig.z0_m),
                      float(rig.laser.noise_m), float(rig.laser.resolution_m))


HALL_MEMBERS, LASER_MEMBERS = len(HallTerms._fields), len(LaserTerms._fields)
# compiled for the simulator (on a float gap); the formula is in stage/harmonics.py
_scalar_fundamental: Callable[[float, float, float], float] = fundamental_t
fundamental = njit(cache=True, error_model="numpy")(_scalar_fundamental)


@njit(cache=True, error_model="numpy")
def unpack_hall(buf: np.ndarray, index: np.ndarray, k: int) -> HallTerms:
    """``HallTerms`` from members k, k+1, ... of a packed buffer (``packing.pack``)."""
    return HallTerms(member(buf, index, k).reshape((3, 2)), member(buf, index, k + 1),
                     member(buf, index, k + 2), member(buf, index, k + 3),
                     member(buf, index, k + 4), member(buf, index, k + 5),
                     member(buf, index, k + 6), scalar(buf, index, k + 7),
                     scalar(buf, index, k + 8), scalar(buf, index, k + 9),
                     scalar(buf, index, k + 10), scalar(buf, index, k + 11),
                     scalar(buf, index, k + 12), scalar(buf, index, k + 13),
                     int(scalar(buf, index, k + 14)))


@njit(cache=True, error_model="numpy")
def unpack_lasers(buf: np.ndarray, index: np.ndarray, k: int) -> LaserTerms:
    return LaserTerms(member(buf, index, k).reshape((3, 2)), scalar(buf, index, k + 1),
                      scalar(buf, index, k + 2), scalar(buf, index, k + 3))


@njit(cache=True, error_model="numpy")
def hall_field(pose: np.ndarray, t: HallTerms, out: np.ndarray, scratch: np.ndarray) -> None:
    """Flux density (T) along each sensor's own axes at a pose, noise-free (``scratch``: 21
    floats of working space)."""
    g = t.gamma1
    gaps = scratch[0:3]
    gaps[:] = t.gap0
    point_gaps(pose[2], pose[3], pose[4], pose[5], t.points, gaps)
    sensor_field(pose[0], pose[1], pose[5], gaps, t.points, t.rotations, t.ratios, t.orders,
                 g, t.origin_x, t.origin_y, out, scratch[3:21])
    for k in range(3):
        b = fundamental(t.b1, g, gaps[k])
        out[2 * k] *= b
        out[2 * k + 1] *= b


@njit(cache=True, error_model="numpy")
def hall_read(pose: np.ndarray, field_noise: np.ndarray, electronics_noise: np.ndarray,
              t: HallTerms, out: np.ndarray, scratch: np.ndarray) -> None:
    """What the A/D card reads (V): the field plus its resolution noise, times each
    channel's sensitivity, plus its offset and electronics noise, converted (16 bit)."""
    hall_field(pose, t, out, scratch)
    scale, offsets = t.scale, t.offsets
    res, noise, full, bits = t.resolution_t, t.noise_v, t.adc_range_v, t.adc_bits
    for j in range(6):
        v = scale[j] * (out[j] + field_noise[j] * res) + offsets[j] + electronics_noise[j] * noise
        out[j] = convert(v, full, bits)


@njit(cache=True, error_model="numpy")
def laser_gaps(pose: np.ndarray, t: LaserTerms, out: np.ndarray) -> None:
    """The gap each laser distance sensor sees (m), noise-free."""
    out[:] = t.z0
    point_gaps(pose[2], pose[3], pose[4], pose[5], t.points, out)


@njit(cache=True, error_model="numpy")
def laser_read(pose: np.ndarray, noise: np.ndarray, t: LaserTerms, out: np.ndarray) -> None:
    """The laser readings: the gap plus noise, to the sensor's resolution."""
    laser_gaps(pose, t, out)
    for k in range(3):
        out[k] = to_grid(out[k] + noise[k] * t.noise_m, t.resolution_m)


class HallModel:
    """Noise-free forward map pose -> field -> volts of a rig as built (for tests, tools)."""

    def __init__(self, rig: RigParams) -> None:
        self.rig = rig
        self.terms = hall_terms(rig)
        self.scale, self.offsets = self.terms.scale, self.terms.offsets

    def field(self, pose: np.ndarray) -> np.ndarray:
        """Flux density (T) along each sensor's own axes, order A_x, A_y, B_x, B_y, C_x, C_y."""
        out = np.empty(6)
        hall_field(np.asarray(pose, dtype=float), self.terms, out, np.empty(21))
        return out

    def volts(self, pose: np.ndarray) -> np.ndarray:
        return self.scale * self.field(pose) + self.offsets


class HallSensors:
    """The A/D readings with their noise, drawn from the noise source's streams."""

    def __init__(self, rig: RigParams, noise: NoiseSource) -> None:
        self.model = HallModel(rig)
        self.noise = noise

    def read(self, pose: np.ndarray) -> np.ndarray:
        out = np.empty(6)
        hall_read(np.asarray(pose, dtype=float), self.noise.normal("hall.field", 6),
                  self.noise.normal("hall.electronics", 6), self.model.terms, out, np.empty(21))
        return out


class LaserModel:
    def __init__(self, rig: RigParams) -> None:
        self.rig = rig
        self.terms = laser_terms(rig)

    def distances(self, pose: np.ndarray) -> np.ndarray:
        out = np.empty(3)
        laser_gaps(np.asarray(pose, dtype=float), self.terms, out)
        return out


class LaserSensors:
    def __init__(self, rig: RigParams, noise: NoiseSource) -> None:
        self.model = LaserModel(rig)
        self.noise = noise

    def read(self, pose: np.ndarray) -> np.ndarray:
        out = np.empty(3)
        laser_read(np.asarray(pose, dtype=float), self.noise.normal("laser", 3),
                   self.model.terms, out)
        return out
