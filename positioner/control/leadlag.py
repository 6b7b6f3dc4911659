"""Discrete lead-lag controllers of eqs. 13-16 and the six-axis bank.

Each controller is gain * (z - a)/(z - b) * (z - c)/(z - 1): a lead section and a PI section
with its pure integrator at z = 1 ("Pure integrators located at z = 1 eliminate the
steady-state error", Section IV). The two sections are stepped in series so the integrator
can be frozen while the actuators saturate (conditional integration, an addition of ours:
the paper does not say what its integrators do in saturation).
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


class ControllerBank:
    """Six lead-lag loops stepped together on arrays (x, y, z, theta, phi, psi order)."""

    def __init__(self, designs: tuple[LeadLagDesign, ...] = PAPER_DESIGNS) -> None:
        self.k = np.array([d.gain for d in designs])
        self.a = np.array([d.lead_zero for d in designs])
        self.b = np.array([d.lead_pole for d in designs])
        self.c = np.array([d.lag_zero for d in designs])
        self.reset()

    def reset(self) -> None:
        self.e1 = np.zeros(6)  # previous error
        self.lead1 = np.zeros(6)  # previous lead-section output
        self.out1 = np.zeros(6)  # previous controller output

    def step(self, error: np.ndarray, saturated: np.ndarray | None = None) -> np.ndarray:
        """One sample: error (6,) -> output (6,). ``saturated`` marks axes whose actuators
        clipped the previous output in the direction of the new output; their integrator
        holds."""
        lead = self.k * (error - self.a * self.e1) + self.b * self.lead1
        out = self.out1 + lead - self.c * self.lead1  # PI: u_k = u_k-1 + l_k - c l_k-1
        if saturated is not None and np.any(saturated):
            grow = saturated & (np.sign(out - self.out1) == np.sign(self.out1))
            out = np.where(grow, self.out1, out)
        self.e1 = error
        self.lead1 = lead
        self.out1 = out
        return out
