"""Travel limits of the platen over the magnet matrix (SI units: m, rad, m/s, m/s^2).

Sources: Section V (220 mm travel in x, 200 mm in y, 18.6 deg rotation about z, 0.3 m/s and
3.6 m/s^2 in y); Table I (magnet matrix 304.8 mm square). The platen (170.18 x 152.40 mm,
Section II) carries its sensors inside its outline, so a centred travel of +-110 mm in x and
+-100 mm in y keeps every Hall sensor above the matrix. Vertical and tilt ranges are assumed:
the nominal air gap is 2.3 mm (Table I), so the gap may move by +-0.5 mm at most.
"""

from __future__ import annotations

import math

MAGNET_MATRIX_SIZE_M = 0.3048  # Table I: 304.8 x 304.8 mm
TRAVEL_M: dict[str, tuple[float, float]] = {
    "x": (-0.110, 0.110),  # Section V: 220 mm travel in x
    "y": (-0.100, 0.100),  # Section V: 200 mm travel in y
    "z": (-0.5e-3, 0.5e-3),  # assumed: +-0.5 mm about the 2.3 mm nominal gap (Table I)
}
TRAVEL_RAD: dict[str, tuple[float, float]] = {
    "theta": (-2e-3, 2e-3),  # assumed: +-2 mrad tilt keeps the gap within +-0.2 mm at the edge
    "phi": (-2e-3, 2e-3),
    "psi": (-math.radians(9.3), math.radians(9.3)),  # Section V: 18.6 deg range, centred
}
MAX_SPEED_M_S = 0.3  # Section V: maximum velocity 0.3 m/s (y)
MAX_ACCEL_M_S2 = 3.6  # Section V: acceleration 3.6 m/s^2
AXES = ("x", "y", "z", "theta", "phi", "psi")
