"""Discrete lead-lag controllers of eqs. 13-16 and the six-axis bank.

Each controller is gain * (z - a)/(z - b) * (z - c)/(z - 1): a lead section and a PI section
with its pure integrator at z = 1 ("Pure integrators located at z = 1 eliminate the
steady-state error", Section IV). The two sections are stepped in series so the integrator
can be frozen while the actuators saturate (conditional integration, an addition of ours:
the paper does not say what its integrators do in saturation).
"""

from __future__ import annotations

import math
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
    """Six lead-lag loops stepped together (x, y, z, theta, phi, psi order).

    The state is kept in plain floats and ``step_f`` works on lists: on six values numpy's
    per-call overhead costs more than the arithmetic, and this runs every sample. ``step``
    is the same computation for callers that hold arrays."""

    def __init__(self, designs: tuple[LeadLagDesign, ...] = PAPER_DESIGNS) -> None:
        self.k = np.array([d.gain for d in designs])
        self.a = np.array([d.lead_zero for d in designs])
        self.b = np.array([d.lead_pole for d in designs])
        self.c = np.array([d.lag_zero for d in designs])
        self._coef = tuple((float(d.gain), float(d.lead_zero), float(d.lead_pole),
                            float(d.lag_zero)) for d in designs)
        self.reset()

    def reset(self) -> None:
        n = len(self._coef)
        self._e1 = [0.0] * n  # previous error
        self._lead1 = [0.0] * n  # previous lead-section output
        self._out1 = [0.0] * n  # previous controller output

    # the state as arrays (copies), for inspection
    @property
    def e1(self) -> np.ndarray:
        return np.array(self._e1)

    @property
    def lead1(self) -> np.ndarray:
        return np.array(self._lead1)

    @property
    def out1(self) -> np.ndarray:
        return np.array(self._out1)

    def step(self, error: np.ndarray, saturated: np.ndarray | None = None) -> np.ndarray:
        """One sample: error (6,) -> output (6,). ``saturated`` marks axes whose actuators
        clipped the previous output in the direction of the new output; their integrator
        holds."""
        sat = None if saturated is None else np.asarray(saturated, dtype=bool).tolist()
        return np.array(self.step_f(np.asarray(error, dtype=float).tolist(), sat))

    def step_f(self, error: list[float], saturated: list[bool] | None = None) -> list[float]:
        """``step`` on a list of floats (and of bools); returns a new list of floats."""
        # lead: l_k = K (e_k - a e_k-1) + b l_k-1; PI: u_k = u_k-1 + l_k - c l_k-1
        lead = [k * (e - a * e1) + b * l1 for (k, a, b, _), e, e1, l1
                in zip(self._coef, error, self._e1, self._lead1)]
        out = [u1 + ln - c * l1 for (_, _, _, c), u1, ln, l1
               in zip(self._coef, self._out1, lead, self._lead1)]
        if saturated is not None and any(saturated):
            # hold where the new output would grow the saturated output further
            # (sign(u_k - u_k-1) == sign(u_k-1), numpy's sign: NaN matches nothing)
            out = [u1 if s and _sign(u - u1) == _sign(u1) else u
                   for s, u, u1 in zip(saturated, out, self._out1)]
        self._e1 = list(error)
        self._lead1 = lead
        self._out1 = out
        return list(out)


def _sign(v: float) -> float:
    """numpy.sign of a float: -1, 0 or 1, NaN for NaN."""
    return math.nan if math.isnan(v) else float((v > 0.0) - (v < 0.0))
