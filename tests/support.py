"""What only tests may do: read the simulated rig's truth.

``exact_params`` is the decoder record a perfect calibration of a simulated rig would give,
computed from the simulator's own parameters (no fit involved). Production code never builds
it: the controller starts from the datasheet record and a calibration measures the rest
(DESIGN.md section 6). Tests use it to check a decoder on its own, apart from any fit.
"""

from __future__ import annotations

import math

from positioner.sensing.params import DecoderParams, datasheet
from positioner.stage.harmonics import harmonic_amplitudes
from positioner.stage.params import RigParams


def exact_params(rig: RigParams, *, with_harmonics: bool = True) -> DecoderParams:
    """The decoder's parameters equal to the simulated rig's truth."""
    base = datasheet(rig)
    bn = harmonic_amplitudes(rig.mu0_ms_t, rig.harmonics)
    amp_t = bn[0] * math.exp(-rig.gamma1 * base.gap_ref_m)
    omega = tuple(1.0 / (rig.hall.sensitivity_v_per_t * g * amp_t) for g in rig.hall.gains)
    ratios = base.harmonic_ratio if with_harmonics else (0.0,) * len(base.harmonic_ratio)
    return base.with_(omega=omega, offset_v=tuple(rig.hall.offsets_v), harmonic_ratio=ratios,
                      source="exact (test)")
