"""The decoder's parameter object: what a calibration record holds, as numbers.

The normalisation of eqs. 2-5 is written here as n_j = omega_j (V_j - offset_j): omega_j is
the reciprocal of channel j's amplitude at the reference gap and offset_j its zero-field
voltage, so n_j ~ sin(electrical angle). (The paper's V_offset in eq. 2 is -omega * offset.)
The decoder also rescales by e^(gamma1 (gap - gap_ref)) with the gap the lasers measure, so
the normalisation holds when the platen moves vertically.

``calibration`` (a later layer) fits these numbers from recorded voltages and stores them as
a versioned record; until then ``nominal_from_simulator`` computes them from the simulator's
own parameters. That record is named as such everywhere it appears ("nominal-simulator"),
because a real rig never knows its parameters that well.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from positioner.stage.field import harmonic_amplitudes
from positioner.stage.params import RigParams

NOMINAL_SOURCE = "nominal-simulator"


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
    sensor_height_offset_m: float = 0.0
    # richer model: phase error of each channel (rad) and harmonic ratios bn/b1 (surface)
    phase_rad: tuple[float, ...] = (0.0,) * 6
    harmonics: tuple[int, ...] = (5, 9)
    harmonic_ratio: tuple[float, ...] = (0.0, 0.0)
    # eqs. 6-7: scaling factors alpha, beta of the eight sections of a pitch
    alpha: tuple[float, ...] = (1.0,) * 8
    beta: tuple[float, ...] = (0.0,) * 8
    source: str = NOMINAL_SOURCE
    meta: dict[str, str] = field(default_factory=dict, compare=False)

    def with_(self, **changes: object) -> "DecoderParams":
        return replace(self, **changes)  # type: ignore[arg-type]

    def check(self) -> None:
        """Refuse a record that cannot be decoded with, naming the bad field."""
        if len(self.omega) != 6 or len(self.offset_v) != 6 or len(self.phase_rad) != 6:
            raise ValueError("calibration: omega, offset_v and phase_rad need 6 values each")
        if not all(math.isfinite(w) and w != 0.0 for w in self.omega):
            raise ValueError("calibration: omega must be finite and non-zero")
        if len(self.sensor_points_m) != 3 or len(self.laser_points_m) != 3:
            raise ValueError("calibration: need 3 Hall sensor points and 3 laser points")
        if len(self.alpha) != 8 or len(self.beta) != 8:
            raise ValueError("calibration: alpha and beta need 8 values (one per section)")
        if len(self.harmonics) != len(self.harmonic_ratio):
            raise ValueError("calibration: one harmonic_ratio per harmonic")
        if not 50.0 < self.gamma1 < 500.0:
            raise ValueError(f"calibration: gamma1 {self.gamma1} 1/m is outside 50..500")


def nominal_from_simulator(rig: RigParams, *, with_harmonics: bool = True) -> DecoderParams:
    """The record a perfect calibration of the simulated rig would give (no fit involved)."""
    bn = harmonic_amplitudes(rig.mu0_ms_t, rig.harmonics)
    gap_ref = rig.z0_m + rig.hall.height_offset_m
    amp_t = bn[0] * math.exp(-rig.gamma1 * gap_ref)
    scale = rig.hall.sensitivity_v_per_t * np.asarray(rig.hall.gains) * amp_t
    ratios = tuple(float(b / bn[0]) for b in bn[1:]) if with_harmonics else (0.0,) * (len(bn) - 1)
    return DecoderParams(
        gamma1=rig.gamma1,
        sensor_points_m=tuple(tuple(p) for p in rig.sensor_points_m),
        gap_ref_m=gap_ref,
        omega=tuple(float(1.0 / s) for s in scale),
        offset_v=tuple(rig.hall.offsets_v),
        field_origin_m=tuple(rig.field_origin_m),
        laser_points_m=tuple(tuple(p) for p in rig.laser.points_m),
        z0_m=rig.z0_m,
        sensor_height_offset_m=rig.hall.height_offset_m,
        harmonics=tuple(rig.harmonics[1:]),
        harmonic_ratio=ratios,
        source=NOMINAL_SOURCE,
    )
