"""The six lead-lag designs of eqs. 13-16 (Section IV), as data.

Each controller is gain * (z - a)/(z - b) * (z - c)/(z - 1); ``leadlag`` steps them (compiled),
``loops`` analyses them. This module imports numpy alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from positioner.stage.params import PSI_GAIN_N_PER_RAD, PSI_LEVER_M


@dataclass(frozen=True)
class LeadLagDesign:
    """gain * (z - lead_zero)/(z - lead_pole) * (z - lag_zero)/(z - 1); output per unit error."""

    gain: float
    lead_zero: float
    lead_pole: float
    lag_zero: float
    source: str = ""

    def response(self, z: np.ndarray | complex) -> np.ndarray | complex:
        return (self.gain * (z - self.lead_zero) / (z - self.lead_pole)
                * (z - self.lag_zero) / (z - 1.0))


# eq. 13: x and y, output in N per m of error
XY = LeadLagDesign(1.51e5, 0.9673, 0.3433, 0.9901, "eq. 13")
# eqs. 14-16: z (N/m), theta and phi (N m/rad)
Z = LeadLagDesign(298600.0, 0.879, 0.379, 0.988, "eq. 14")
THETA = LeadLagDesign(854.0, 0.905, 0.470, 0.988, "eq. 15")
PHI = LeadLagDesign(1020.0, 0.905, 0.470, 0.988, "eq. 16")
# Section IV gain 1.87e3 with eq. 13's dynamics, times the x-armature lever (see params):
# output in N m per rad of error.
PSI = LeadLagDesign(PSI_GAIN_N_PER_RAD * PSI_LEVER_M, 0.9673, 0.3433, 0.9901,
                    "Section IV gain 1.87e3 N/rad x lever 116.9 mm, eq. 13 dynamics")
PAPER_DESIGNS: tuple[LeadLagDesign, ...] = (XY, XY, Z, THETA, PHI, PSI)  # x y z theta phi psi


def bank_coefficients(designs: tuple[LeadLagDesign, ...]) -> np.ndarray:
    """(6, 4): gain, lead zero, lead pole, lag zero per axis."""
    return np.array([(d.gain, d.lead_zero, d.lead_pole, d.lag_zero) for d in designs],
                    dtype=float)


__all__ = [
    "PAPER_DESIGNS",
    "PHI",
    "PSI",
    "THETA",
    "XY",
    "LeadLagDesign",
    "Z",
    "bank_coefficients",
]
