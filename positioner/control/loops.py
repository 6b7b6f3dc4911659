"""Loop analysis: the sampled plant of each axis with the command delay, crossover, margins.

The plant of each axis is m q'' = u - k q - c q' (eqs. 10-12), sampled at T with the command
reaching it d after the sample (DESIGN.md section 4): x_k+1 = Phi(T) x_k + Phi(T-d) Gam(d)
u_k-1 + Gam(T-d) u_k. Its transfer function in z times the controller is the loop gain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.optimize import brentq

from .leadlag import LeadLagDesign


@dataclass(frozen=True)
class AxisPlant:
    inertia: float
    stiffness: float = 0.0
    damping: float = 0.0
    gain: float = 1.0  # actuator gain (1 when the allocation inverts the motor exactly)


def _discrete(p: AxisPlant, t: float) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([[0.0, 1.0, 0.0], [-p.stiffness / p.inertia, -p.damping / p.inertia,
                                    p.gain / p.inertia], [0.0, 0.0, 0.0]])
    e = expm(a * t)
    return e[:2, :2], e[:2, 2]


def plant_response(p: AxisPlant, f_hz: np.ndarray, period: float, delay: float) -> np.ndarray:
    phi, _ = _discrete(p, period)
    _, ga = _discrete(p, delay)
    pb, gb = _discrete(p, period - delay)
    b0, b1 = gb, pb @ ga
    out = np.empty(len(np.atleast_1d(f_hz)), dtype=complex)
    for i, f in enumerate(np.atleast_1d(f_hz)):
        z = np.exp(2j * np.pi * f * period)
        out[i] = np.linalg.solve(z * np.eye(2) - phi, b0 + b1 / z)[0]
    return out


@dataclass(frozen=True)
class Margins:
    crossover_hz: float
    phase_margin_deg: float


def margins(design: LeadLagDesign, plant: AxisPlant, period: float = 1e-3,
            delay: float = 0.2e-3, f_lo: float = 1.0, f_hi: float = 450.0) -> Margins:
    """Gain crossover (the last |L| = 1 crossing below Nyquist) and phase margin."""
    def loop(f: float) -> complex:
        z = np.exp(2j * np.pi * f * period)
        return complex(design.response(z) * plant_response(plant, np.array([f]), period,
                                                           delay)[0])
    grid = np.geomspace(f_lo, f_hi, 400)
    mags = np.array([abs(loop(f)) for f in grid])
    idx = np.where(np.diff(np.sign(mags - 1.0)) != 0)[0]
    if len(idx) == 0:
        raise ValueError("loop gain never crosses 1 in the searched band")
    i = idx[-1]
    fc = brentq(lambda f: abs(loop(f)) - 1.0, grid[i], grid[i + 1])
    return Margins(fc, 180.0 + float(np.degrees(np.angle(loop(fc)))))
