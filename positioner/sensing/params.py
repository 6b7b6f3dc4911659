"""The decoder's parameter object: what a calibration record holds, as numbers.

The normalisation of eqs. 2-5 is written here as n_j = omega_j (V_j - offset_j): omega_j is
the reciprocal of channel j's amplitude at the reference gap and offset_j its zero-field
voltage, so n_j ~ sin(electrical angle). (The paper's V_offset in eq. 2 is -omega * offset.)
The decoder also rescales by e^(gamma1 (gap - gap_ref)) with the gap the lasers measure at
each sensor (its own height above the armature plane included), so the normalisation holds
when the platen moves vertically.

Until a calibration has measured the rig, the decoder runs on the ``datasheet`` record: Table
II's sensitivity, zero offsets, the drawing's geometry and the design sensor height. That is
what a real rig knows before it is calibrated; ``calibration`` fits the rest from recorded
voltages and stores it as a versioned record.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from positioner.stage.harmonics import (
    FloatOrArray,
    fundamental_t,
    harmonic_amplitudes,
    harmonic_ratios,
)
from positioner.stage.params import RigParams

DATASHEET = "datasheet"


@dataclass(frozen=True)
class DecoderParams:
    gamma1: float
    sensor_points_m: tuple[tuple[float, float], ...]  # platen frame, A, B, C
    gap_ref_m: float  # sensor gap at which omega was determined
    omega: tuple[float, ...]  # 1/V, channels A_x A_y B_x B_y C_x C_y
    offset_v: tuple[float, ...]  # V
    field_origin_m: tuple[float, float] = (0.0, 0.0)
    laser_points_m: tuple[tuple[float, float], ...] = ()
    z0_m: float = 2.3e-3
    # each sensor's height above the armature plane (A, B, C), m
    sensor_height_offset_m: tuple[float, ...] = (0.0, 0.0, 0.0)
    # each sensor's rotation about z on the platen (A, B, C), rad
    sensor_rotation_rad: tuple[float, ...] = (0.0, 0.0, 0.0)
    # richer model: harmonic ratios bn/b1 at the magnet surface; a sensor's own harmonic
    # content follows from its height (e^(-(n-1) gamma1 gap))
    harmonics: tuple[int, ...] = (5, 9)
    harmonic_ratio: tuple[float, ...] = (0.0, 0.0)
    # eqs. 6-7: scaling factors alpha, beta of the eight sections of a pitch
    alpha: tuple[float, ...] = (1.0,) * 8
    beta: tuple[float, ...] = (0.0,) * 8
    source: str = DATASHEET
    meta: dict[str, str] = field(default_factory=dict, compare=False)

    def with_(self, **changes: object) -> DecoderParams:
        return replace(self, **changes)  # type: ignore[arg-type]

    def check(self) -> None:
        """Refuse a record that cannot be decoded with, naming the bad field."""
        if len(self.omega) != 6 or len(self.offset_v) != 6:
            raise ValueError("calibration: omega and offset_v need 6 values each")
        if not all(math.isfinite(w) and w != 0.0 for w in self.omega):
            raise ValueError("calibration: omega must be finite and non-zero")
        if not all(math.isfinite(o) and abs(o) < 1.0 for o in self.offset_v):
            raise ValueError("calibration: offset_v must be finite, within +-1 V")
        if len(self.sensor_points_m) != 3 or len(self.laser_points_m) != 3 or not all(
                len(p) == 2 for p in (*self.sensor_points_m, *self.laser_points_m)):
            raise ValueError("calibration: need 3 Hall sensor points and 3 laser points (x, y)")
        if len(self.sensor_height_offset_m) != 3 or len(self.sensor_rotation_rad) != 3:
            raise ValueError("calibration: sensor_height_offset_m and sensor_rotation_rad need "
                             "3 values (A, B, C)")
        if not all(0.0 <= h < 0.02 for h in self.sensor_height_offset_m):
            raise ValueError("calibration: sensor_height_offset_m must lie in 0..20 mm")
        if not all(abs(r) < 0.5 for r in self.sensor_rotation_rad):
            raise ValueError("calibration: sensor_rotation_rad must lie within +-0.5 rad")
        if len(self.alpha) != 8 or len(self.beta) != 8:
            raise ValueError("calibration: alpha and beta need 8 values (one per section)")
        if len(self.harmonics) != len(self.harmonic_ratio):
            raise ValueError("calibration: one harmonic_ratio per harmonic")
        if any(n % 4 != 1 or n < 5 for n in self.harmonics):
            raise ValueError("calibration: harmonics must be 5, 9, 13, ... (n = 4k+1)")
        if not 50.0 < self.gamma1 < 500.0:
            raise ValueError(f"calibration: gamma1 {self.gamma1} 1/m is outside 50..500")


def channel_amplitude_v(design: RigParams, gap_m: FloatOrArray,
                        gains: float | np.ndarray = 1.0) -> np.ndarray:
    """The Hall amplitude model: the amplitude (V) of a channel's fundamental at a sensor gap
    (m; or an array of gaps, each channel's), Table II's sensitivity times the channel's gain
    times the field's fundamental there (``stage.harmonics.fundamental_t``), as the simulator
    reads it (``stage.sensors.hall_read``). omega (eqs. 2-5) is its reciprocal at gap_ref."""
    b1 = float(harmonic_amplitudes(design.mu0_ms_t, design.harmonics)[0])
    return np.asarray(design.hall.sensitivity_v_per_t * np.asarray(gains)
                      * fundamental_t(b1, design.gamma1, gap_m))


def datasheet(design: RigParams) -> DecoderParams:
    """The record a rig starts from before any calibration: Table II's nominal sensitivity
    on every channel, zero offsets, the drawing's sensor places (Fig. 2) and the design
    sensor height, and the field model's harmonic ratios. Nothing here is measured."""
    heights = tuple(float(h) for h in design.hall.height_offsets_m)
    gap_ref = design.z0_m + sum(heights) / 3.0
    amp_v = float(channel_amplitude_v(design, gap_ref))
    ratios = harmonic_ratios(design.harmonics)
    return DecoderParams(
        gamma1=design.gamma1,
        sensor_points_m=tuple((float(x), float(y)) for x, y in design.sensor_points_m),
        gap_ref_m=gap_ref,
        omega=(1.0 / amp_v,) * 6,
        offset_v=(0.0,) * 6,
        field_origin_m=(float(design.field_origin_m[0]), float(design.field_origin_m[1])),
        laser_points_m=tuple((float(x), float(y)) for x, y in design.laser.points_m),
        z0_m=design.z0_m,
        sensor_height_offset_m=heights,
        sensor_rotation_rad=tuple(float(r) for r in design.hall.rotations_rad),
        harmonics=tuple(design.harmonics[1:]),
        harmonic_ratio=tuple(float(r) for r in ratios[1:]),
        source=DATASHEET,
    )
