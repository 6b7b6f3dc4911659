"""Deterministic seeded noise: one independent stream per named source.

Streams are derived from (seed, name) so adding a new noise source does not change the
numbers any other source draws: runs stay reproducible across versions where possible.
"""

from __future__ import annotations

import hashlib

import numpy as np


class NoiseSource:
    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        self._streams: dict[str, np.random.Generator] = {}

    def stream(self, name: str) -> np.random.Generator:
        gen = self._streams.get(name)
        if gen is None:
            digest = hashlib.sha256(f"{self.seed}:{name}".encode()).digest()
            gen = np.random.Generator(np.random.PCG64(int.from_bytes(digest[:16], "little")))
            self._streams[name] = gen
        return gen

    def normal(self, name: str, size: int, sigma: float = 1.0) -> np.ndarray:
        return self.stream(name).standard_normal(size) * sigma


def quantize(v: np.ndarray, full_scale: float, bits: int) -> np.ndarray:
    """Ideal bipolar converter of +-full_scale with 2**bits codes: round to the LSB, clip."""
    lsb = 2.0 * full_scale / (1 << bits)
    codes = np.clip(np.round(np.asarray(v) / lsb), -(1 << (bits - 1)), (1 << (bits - 1)) - 1)
    return codes * lsb
