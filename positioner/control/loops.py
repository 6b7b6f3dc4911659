"""Loop analysis: the sampled plant of each axis with the command delay, crossover, margins.

The plant of each axis is m q'' = u - k q - c q' (eqs. 10-12), sampled at T with the command
reaching it d after the sample (DESIGN.md section 4): x_k+1 = Phi(T) x_k + Phi(T-d) Gam(d)
u_k-1 + Gam(T-d) u_k. Its transfer function in z times the controller is the loop gain.

Numpy only: the plant is discretised once per call with the simulator's zero-order hold
(``stage.zoh``, uncompiled here), the frequency response of the 2-state model is the
closed-form inverse of a 2 x 2 matrix over the whole grid at once, and the crossover is
refined by bisection, so ``positioner analyze`` imports neither numba nor scipy.linalg nor
scipy.optimize: those imports cost more than the whole analysis of a short recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from positioner.stage.zoh import zoh_terms

if TYPE_CHECKING:
    from collections.abc import Callable

    from .designs import LeadLagDesign


@dataclass(frozen=True)
class AxisPlant:
    inertia: float
    stiffness: float = 0.0
    damping: float = 0.0
    gain: float = 1.0  # actuator gain (1 when the allocation inverts the motor exactly)


def _discrete(p: AxisPlant, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Phi(t) (2 x 2) and Gam(t) (2,) of the zero-order hold over t (``stage.zoh``; the
    actuator gain scales the input)."""
    p00, p01, p10, p11, g0, g1 = zoh_terms(p.inertia, p.stiffness, p.damping, t)
    return np.array([[p00, p01], [p10, p11]]), p.gain * np.array([g0, g1])


@dataclass(frozen=True)
class _Sampled:
    """The sampled plant x_k+1 = phi x_k + b1 u_k-1 + b0 u_k; its position's response."""

    phi: np.ndarray
    b0: np.ndarray
    b1: np.ndarray

    @classmethod
    def of(cls, p: AxisPlant, period: float, delay: float) -> _Sampled:
        phi, _ = _discrete(p, period)
        _, ga = _discrete(p, delay)
        pb, gb = _discrete(p, period - delay)
        return cls(phi, gb, pb @ ga)

    def response(self, z: np.ndarray) -> np.ndarray:
        """First component of (z I - phi)^-1 (b0 + b1 / z), for every z at once."""
        (p00, p01), (p10, p11) = self.phi
        r0 = self.b0[0] + self.b1[0] / z
        r1 = self.b0[1] + self.b1[1] / z
        det = (z - p00) * (z - p11) - p01 * p10
        out: np.ndarray = ((z - p11) * r0 + p01 * r1) / det
        return out


def plant_response(p: AxisPlant, f_hz: np.ndarray, period: float, delay: float) -> np.ndarray:
    z = np.exp(2j * np.pi * np.atleast_1d(np.asarray(f_hz, dtype=float)) * period)
    return np.asarray(_Sampled.of(p, period, delay).response(z), dtype=complex)


@dataclass(frozen=True)
class Margins:
    crossover_hz: float
    phase_margin_deg: float


def margins(design: LeadLagDesign, plant: AxisPlant, period: float = 1e-3,
            delay: float = 0.2e-3, f_lo: float = 1.0, f_hi: float = 450.0) -> Margins:
    """Gain crossover (the last |L| = 1 crossing below Nyquist) and phase margin."""
    sampled = _Sampled.of(plant, period, delay)

    def loop(f: np.ndarray) -> np.ndarray:
        z = np.exp(2j * np.pi * f * period)
        return np.asarray(design.response(z) * sampled.response(z))

    grid = np.geomspace(f_lo, f_hi, 400)
    mags = np.abs(loop(grid))
    idx = np.where(np.diff(np.sign(mags - 1.0)) != 0)[0]
    if len(idx) == 0:
        raise ValueError("loop gain never crosses 1 in the searched band")
    i = idx[-1]
    fc = _bisect(lambda f: float(abs(loop(np.array([f]))[0])) - 1.0,
                 float(grid[i]), float(grid[i + 1]))
    return Margins(fc, 180.0 + float(np.degrees(np.angle(loop(np.array([fc]))[0]))))


def _bisect(f: Callable[[float], float], lo: float, hi: float) -> float:
    """The root of f in [lo, hi], where f changes sign, by bisection to 1e-12 relative (the
    grid's bracket is 1.6 % wide: about 40 halvings)."""
    f_lo = f(lo)
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        f_mid = f(mid)
        if f_mid == 0.0:
            return mid
        if (f_mid > 0.0) == (f_lo > 0.0):
            lo, f_lo = mid, f_mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
