"""The simulated rig as built: the design of ``params`` with its build tolerances drawn.

A real stage differs from its drawing: every Hall channel has its own offset and
sensitivity, and each sensor sits a little off its place, turned, and higher or lower on its
carrier board. The simulator draws these from a stage seed; they are the simulator's truth,
which nothing outside it reads (DESIGN.md section 5): the decoder starts from the datasheet
and a calibration has to find them from recorded voltages.

Stage seed 0 is the build every run used before the tolerances were drawn (fixed offsets and
gains, everything else as drawn), so its figures stay comparable; any other seed draws each
value uniformly within its range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .params import NOMINAL, RigParams


@dataclass(frozen=True)
class Tolerances:
    """Half-ranges of the build tolerances (uniform draws)."""

    offset_v: float = 3e-3  # Table II: offset voltage +-3 mV
    gain: float = 0.03  # assumed: +-3 % sensitivity spread between channels
    placement_m: float = 0.2e-3  # assumed: +-0.2 mm placement of each sensor in x and y
    rotation_rad: float = math.radians(1.0)  # assumed: +-1 deg about z
    height_m: float = 0.2e-3  # assumed: +-0.2 mm of sensor height (package, carrier board)


TOLERANCES = Tolerances()

# Stage seed 0: the channels' offsets and gains of every run before the tolerances were drawn
# (within Table II's +-3 mV and a few %), the placement, rotation and height as designed.
SEED0_OFFSETS_V = (2.1e-3, -1.4e-3, -2.6e-3, 0.8e-3, 1.7e-3, -2.9e-3)
SEED0_GAINS = (1.000, 0.985, 1.021, 1.012, 0.978, 1.008)


def built_rig(stage_seed: int, design: RigParams = NOMINAL,
              tolerances: Tolerances = TOLERANCES) -> RigParams:
    """The rig the simulator runs for a stage seed: ``design`` with its tolerances drawn."""
    if not isinstance(stage_seed, int) or isinstance(stage_seed, bool) or stage_seed < 0:
        raise ValueError(f"stage seed {stage_seed!r}: must be an integer >= 0")
    hall = design.hall
    if stage_seed == 0:
        return design.with_(hall=replace(hall, offsets_v=SEED0_OFFSETS_V, gains=SEED0_GAINS))
    rng = np.random.default_rng([stage_seed, 0x5EED])  # its own stream, apart from the noise

    def draw(n: int, half: float) -> np.ndarray:
        return rng.uniform(-half, half, n)

    t = tolerances
    offsets = np.asarray(hall.offsets_v) + draw(6, t.offset_v)
    gains = np.asarray(hall.gains) * (1.0 + draw(6, t.gain))
    points = np.asarray(design.sensor_points_m) + draw(6, t.placement_m).reshape(3, 2)
    rotations = np.asarray(hall.rotations_rad) + draw(3, t.rotation_rad)
    heights = np.asarray(hall.height_offsets_m) + draw(3, t.height_m)
    return design.with_(
        sensor_points_m=tuple(tuple(float(v) for v in p) for p in points),
        hall=replace(hall, offsets_v=_floats(offsets), gains=_floats(gains),
                     rotations_rad=_floats(rotations), height_offsets_m=_floats(heights)))


def _floats(a: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in a)
