"""Parameters and state of the compiled code, packed into two flat arrays.

A compiled function is cheap to call with a few arrays and slow with a tuple of many (numba
checks the type of every member on every call: ~75 us for the simulator's parameters against
~1 us for two arrays). So what the per-sample entry points take is packed: every member, a
scalar or an array, is laid flat into one float64 buffer, and an int64 index holds each one's
offset and length. Inside the compiled code ``member`` hands back a view, and the kernels
rebuild their named tuples from views at no cost.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit


def pack(members: Sequence[np.ndarray | float | int]) -> tuple[np.ndarray, np.ndarray]:
    """(buffer, index): the members flattened one after the other (ints stored as floats,
    exactly: they are small), and per member its offset and length."""
    flat = [np.asarray(m, dtype=float).ravel() for m in members]
    index = np.empty(2 * len(flat), dtype=np.int64)
    pos = 0
    for k, a in enumerate(flat):
        index[2 * k], index[2 * k + 1] = pos, a.size
        pos += a.size
    buf = np.concatenate(flat) if flat else np.empty(0)
    return np.ascontiguousarray(buf, dtype=float), index


@njit(cache=True, error_model="numpy")
def member(buf: np.ndarray, index: np.ndarray, k: int) -> np.ndarray:
    """The k-th member of a packed buffer, as a 1-D view."""
    return buf[index[2 * k]:index[2 * k] + index[2 * k + 1]]


@njit(cache=True, error_model="numpy")
def scalar(buf: np.ndarray, index: np.ndarray, k: int) -> float:
    return buf[index[2 * k]]
