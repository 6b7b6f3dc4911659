"""Parameters and state of the compiled code, packed into two flat arrays.

A compiled function is cheap to call with a few arrays and slow with a tuple of many (numba
checks the type of every member on every call: ~75 us for the simulator's parameters against
~1 us for two arrays). So what the per-sample entry points take is packed: every member, a
scalar or an array, is laid flat into one float64 buffer, and an int64 index holds each one's
offset and length. Inside the compiled code ``member`` hands back a view, and the kernels
rebuild their named tuples from views at no cost (views of ``borrowed`` arrays: no
reference counting either).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import cast

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.core import config as numba_config
from numba.extending import intrinsic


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


@intrinsic
def _borrowed(typingctx, arr):  # type: ignore[no-untyped-def]
    """The same view of ``arr`` without its reference to the owner (a null meminfo).

    numba counts references to every array it passes to a compiled function: each call of a
    kernel that takes named tuples of arrays increments and decrements every member, two
    atomic operations apiece, and on the closed loop's ~100 calls a sample that was a quarter
    of its time (measured with perf, 2026-12-16). Views of a borrowed array are borrowed too,
    and counting a null meminfo is a test and a return. Only for arrays whose owner outlives
    the call: an entry point's arguments, inside the entry point."""
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        src = context.make_array(sig.args[0])(context, builder, args[0])
        out = context.make_array(sig.return_type)(context, builder)
        out.meminfo = cgutils.get_null_value(out.meminfo.type)
        out.parent = cgutils.get_null_value(out.parent.type)
        out.nitems, out.itemsize, out.data = src.nitems, src.itemsize, src.data
        out.shape, out.strides = src.shape, src.strides
        return out._getvalue()

    return arr(arr), codegen


def _same(arr: np.ndarray) -> np.ndarray:
    return arr


# as the kernels call it; with numba's JIT off (NUMBA_DISABLE_JIT=1: the kernels run as plain
# Python, benchmarks/_interpreted.py) an intrinsic cannot run, and there is no reference
# counting to save either
borrowed = cast("Callable[[np.ndarray], np.ndarray]",
                _same if numba_config.DISABLE_JIT else _borrowed)  # type: ignore[attr-defined]


@njit(cache=True, error_model="numpy")
def member(buf: np.ndarray, index: np.ndarray, k: int) -> np.ndarray:
    """The k-th member of a packed buffer, as a 1-D view."""
    return buf[index[2 * k]:index[2 * k] + index[2 * k + 1]]


@njit(cache=True, error_model="numpy")
def scalar(buf: np.ndarray, index: np.ndarray, k: int) -> float:
    return buf[index[2 * k]]
