"""Discrete lead-lag controllers of eqs. 13-16 and the six-axis bank.

Each controller is gain * (z - a)/(z - b) * (z - c)/(z - 1): a lead section and a PI section
with its pure integrator at z = 1 ("Pure integrators located at z = 1 eliminate the
steady-state error", Section IV). The two sections are stepped in series so the integrator
can be frozen while the actuators saturate (conditional integration, an addition of ours:
the paper does not say what its integrators do in saturation).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# the designs themselves live apart from the compiled bank, so that the loop analysis (and
# ``positioner analyze``) reads them without importing numba
from .designs import PAPER_DESIGNS, PHI, PSI, THETA, XY, LeadLagDesign, Z, bank_coefficients


@njit(cache=True, error_model="numpy")
def bank_step(coef: np.ndarray, state: np.ndarray, error: np.ndarray, saturated: np.ndarray,
              out: np.ndarray) -> None:
    """One sample of the six loops: error (6) -> out (6). ``state`` (18): the previous error,
    lead-section output and controller output of each axis. ``saturated`` (6, 0/1) marks
    axes whose actuators clipped the previous output; their integrator holds where the new
    output would grow the saturated output further (sign(u_k - u_k-1) == sign(u_k-1), numpy's
    sign: NaN matches nothing)."""
    n = coef.shape[0]
    for i in range(n):
        k, a, b, c = coef[i, 0], coef[i, 1], coef[i, 2], coef[i, 3]
        e1, l1, u1 = state[i], state[n + i], state[2 * n + i]
        lead = k * (error[i] - a * e1) + b * l1  # l_k = K (e_k - a e_k-1) + b l_k-1
        u = u1 + lead - c * l1  # u_k = u_k-1 + l_k - c l_k-1
        if saturated[i] != 0.0 and _sign(u - u1) == _sign(u1):
            u = u1
        state[i], state[n + i], state[2 * n + i] = error[i], lead, u
        out[i] = u


@njit(cache=True, error_model="numpy")
def _sign(v: float) -> float:
    """numpy.sign of a float: -1, 0 or 1, NaN for NaN."""
    if math.isnan(v):
        return math.nan
    return float((v > 0.0) - (v < 0.0))


class ControllerBank:
    """Six lead-lag loops stepped together (x, y, z, theta, phi, psi order), for callers that
    hold arrays; the controller steps the same ``bank_step`` in its compiled loop."""

    def __init__(self, designs: tuple[LeadLagDesign, ...] = PAPER_DESIGNS) -> None:
        self.coef = bank_coefficients(designs)
        self.state = np.zeros(3 * len(designs))

    def reset(self) -> None:
        self.state[:] = 0.0

    @property
    def out1(self) -> np.ndarray:
        """The previous controller outputs (a copy)."""
        n = self.coef.shape[0]
        return self.state[2 * n:3 * n].copy()

    def step(self, error: np.ndarray, saturated: np.ndarray | None = None) -> np.ndarray:
        """One sample: error (6,) -> output (6,); ``saturated`` marks clipped axes."""
        n = self.coef.shape[0]
        sat = np.zeros(n) if saturated is None else np.asarray(saturated, dtype=float)
        out = np.empty(n)
        bank_step(self.coef, self.state, np.asarray(error, dtype=float), sat, out)
        return out


__all__ = [
    "PAPER_DESIGNS",
    "PHI",
    "PSI",
    "THETA",
    "XY",
    "ControllerBank",
    "LeadLagDesign",
    "Z",
    "bank_coefficients",
    "bank_step",
]
