"""Deterministic seeded noise: one independent stream per named source.

Streams are derived from (seed, name) so adding a new noise source does not change the
numbers any other source draws: runs stay reproducible across versions where possible.

The simulator draws a handful of normals per source per sample. A numpy call that small costs
several microseconds, so each stream is drawn ahead in blocks and handed out as floats. A
Generator's standard normals do not depend on how the draws are split into calls (numpy's
ziggurat fills an array one value at a time, keeping no state between calls beyond the bit
generator's), so the blocks give exactly the numbers, in the order, that per-call draws would
(tests/unit/stage/test_stage.py checks this).
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
from numba import njit

# Normals drawn ahead per stream: big enough to amortise the numpy call (~0.03 us per value),
# small enough that a short-lived simulator does not pay for draws it never uses.
BLOCK = 1024


class NoiseSource:
    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        self._streams: dict[str, np.random.Generator] = {}
        # per stream: [standard normals already drawn from its generator, how many of them
        # were handed out] (Any: an array and a count, one mutable pair per stream)
        self._ahead: dict[str, list[Any]] = {}

    def stream(self, name: str) -> np.random.Generator:
        """The raw generator of a stream. ``normal``/``normals`` draw from it ahead in blocks:
        draw a stream's numbers through those two only, or the order is no longer the
        per-call one."""
        gen = self._streams.get(name)
        if gen is None:
            digest = hashlib.sha256(f"{self.seed}:{name}".encode()).digest()
            gen = np.random.Generator(np.random.PCG64(int.from_bytes(digest[:16], "little")))
            self._streams[name] = gen
        return gen

    def normal(self, name: str, size: int, sigma: float = 1.0) -> np.ndarray:
        """The next ``size`` standard normals of stream ``name`` (times ``sigma``): the same
        numbers as ``stream(name).standard_normal(size) * sigma``, drawn ahead in blocks."""
        slot = self._ahead.get(name)
        if slot is None:
            slot = self._ahead[name] = [np.empty(0), 0]
        ahead, used = slot
        end = used + size
        if end > ahead.size:  # draw the next block, keeping what is left of this one
            rest = ahead[used:]
            fresh = self.stream(name).standard_normal(max(BLOCK, size - rest.size))
            ahead = slot[0] = np.concatenate([rest, fresh])
            used, end = 0, size
        slot[1] = end
        out = ahead[used:end]  # a view of numbers never written again
        return out * sigma if sigma != 1.0 else out

    def normals(self, name: str, size: int) -> list[float]:
        """``normal`` as Python floats."""
        return self.normal(name, size).tolist()


def quantize(v: np.ndarray, full_scale: float, bits: int) -> np.ndarray:
    """``convert`` on an array (for callers that hold arrays)."""
    out = np.asarray(v, dtype=float).copy()
    flat = out.reshape(-1)
    for i in range(flat.size):
        flat[i] = convert(float(flat[i]), full_scale, bits)
    return out


# x + R - R rounds a float x with |x| < 2**51 to an integer, ties to even (IEEE
# round-to-nearest: x + R lands where the spacing of doubles is exactly 1)
_ROUNDER = 1.5 * 2.0 ** 52


@njit(cache=True, error_model="numpy")
def convert(v: float, full_scale: float, bits: int) -> float:
    """An ideal bipolar converter (A/D or D/A) of +-full_scale with 2**bits codes: clip to the
    code range, round to the nearest code (ties to even), back to volts. Clipping first
    gives the codes rounding first would (the limits are integers, rounding is monotonic);
    NaN passes through; a zero code keeps the sign of v."""
    lsb = 2.0 * full_scale / (1 << bits)
    lo, hi = float(-(1 << (bits - 1))), float((1 << (bits - 1)) - 1)
    c = v / lsb
    if c < lo:
        c = lo
    elif c > hi:
        c = hi
    else:
        r = (c + _ROUNDER) - _ROUNDER
        c = r if r != 0.0 else 0.0 * c
    return c * lsb


@njit(cache=True, error_model="numpy")
def to_grid(v: float, step: float) -> float:
    """v rounded to the nearest multiple of ``step`` (ties to even): a digital sensor's
    reading of resolution ``step`` (|v / step| < 2**51)."""
    c = v / step
    r = (c + _ROUNDER) - _ROUNDER
    return (r if r != 0.0 else 0.0 * c) * step
