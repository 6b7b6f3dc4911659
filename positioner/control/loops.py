"""Loop analysis: the sampled plant of each axis with the command delay, crossover, margins.

The plant of each axis is m q'' = u - k q - c q' (eqs. 10-12), sampled at T with the command
reaching it d after the sample (DESIGN.md section 4): x_k+1 = Phi(T) x_k + Phi(T-d) Gam(d)
u_k-1 + Gam(T-d) u_k. Its transfer function in z times the controller is the loop gain.

Numpy only: the zero-order-hold matrices are discretised once per call (not per frequency),
the frequency response of the 2-state model is the closed-form inverse of a 2 x 2 matrix over
the whole grid at once, and the crossover is refined by Brent's method (a transcription of
scipy.optimize.brentq, same tolerances), so ``positioner analyze`` needs neither scipy.linalg
nor scipy.optimize: those imports cost more than the whole analysis of a short recording.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Callable

    from .designs import LeadLagDesign


@dataclass(frozen=True)
class AxisPlant:
    inertia: float
    stiffness: float = 0.0
    damping: float = 0.0
    gain: float = 1.0  # actuator gain (1 when the allocation inverts the motor exactly)


def _expm(a: np.ndarray) -> np.ndarray:
    """exp(a) of a small matrix: scaling and squaring of a Taylor series summed to machine
    precision (the scaled matrix has 1-norm <= 1/2, where 30 terms are far more than enough:
    0.5**30 / 30! ~ 1e-42)."""
    norm = float(np.abs(a).sum(axis=0).max())
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    b = a / 2.0 ** s
    out = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, 30):
        term = term @ b / k
        out = out + term
        if not np.abs(term).max() > np.finfo(float).eps * np.abs(out).max():
            break
    for _ in range(s):
        out = out @ out
    return out


def _discrete(p: AxisPlant, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Phi(t) (2 x 2) and Gam(t) (2,) of the zero-order hold over t."""
    a = np.array([[0.0, 1.0, 0.0], [-p.stiffness / p.inertia, -p.damping / p.inertia,
                                    p.gain / p.inertia], [0.0, 0.0, 0.0]])
    e = _expm(a * t)
    return e[:2, :2], e[:2, 2]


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
    fc = _brentq(lambda f: float(abs(loop(np.array([f]))[0])) - 1.0,
                 float(grid[i]), float(grid[i + 1]))
    return Margins(fc, 180.0 + float(np.degrees(np.angle(loop(np.array([fc]))[0]))))


def _brentq(f: Callable[[float], float], xa: float, xb: float, xtol: float = 2e-12,
            rtol: float = 4 * np.finfo(float).eps, maxiter: int = 100) -> float:
    """A root of f in [xa, xb] (a sign change): scipy.optimize.brentq's algorithm, step for
    step (scipy/optimize/Zeros/brentq.c), with its default tolerances."""
    xpre, xcur = xa, xb
    xblk = fblk = spre = scur = 0.0
    fpre, fcur = f(xpre), f(xcur)
    if fpre == 0.0:
        return xpre
    if fcur == 0.0:
        return xcur
    if math.copysign(1.0, fpre) == math.copysign(1.0, fcur):
        raise ValueError("f(a) and f(b) must have different signs")
    for _ in range(maxiter):
        if fpre != 0.0 and fcur != 0.0 and \
                math.copysign(1.0, fpre) != math.copysign(1.0, fcur):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if abs(fblk) < abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (xtol + rtol * abs(xcur)) / 2.0
        sbis = (xblk - xcur) / 2.0
        if fcur == 0.0 or abs(sbis) < delta:
            return xcur
        if abs(spre) > delta and abs(fcur) < abs(fpre):
            if xpre == xblk:  # interpolate
                stry = -fcur * (xcur - xpre) / (fcur - fpre)
            else:  # extrapolate (inverse quadratic)
                dpre = (fpre - fcur) / (xpre - xcur)
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2.0 * abs(stry) < min(abs(spre), 3.0 * abs(sbis) - delta):
                spre, scur = scur, stry  # a good short step
            else:
                spre = scur = sbis  # bisect
        else:
            spre = scur = sbis  # bisect
        xpre, fpre = xcur, fcur
        xcur += scur if abs(scur) > delta else (delta if sbis > 0 else -delta)
        fcur = f(xcur)
    raise ValueError(f"crossover search did not converge in {maxiter} iterations")
