"""The heap of a process that runs a study's tasks (no imports beyond the standard library:
a worker calls this before its run)."""

from __future__ import annotations

# glibc's own ceiling for its sliding mmap threshold on 64 bits (DEFAULT_MMAP_THRESHOLD_MAX)
# and the trim threshold it then keeps (twice it): the steady state of a plain process
_MMAP_THRESHOLD = 32 * 1024 * 1024
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt's parameters (malloc.h)


def glibc_heap_as_usual() -> bool:
    """Undo, in this process, what a Dask nanny's ``MALLOC_TRIM_THRESHOLD_=65536`` does to a
    run: a fixed trim threshold turns off glibc's sliding mmap threshold, so every array over
    128 KiB is mapped and unmapped afresh, its pages faulted in again each time. Measured
    2026-12-20: ~300 k minor faults a run in a worker against ~35 k in a plain process, and
    the run's own CPU 1.25x; with this, 20-36 k and 1.03x. Where the task runs on some other
    cluster's workers, the same. False where there is no glibc (nothing to undo)."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)
                    and libc.mallopt(_M_TRIM_THRESHOLD, 2 * _MMAP_THRESHOLD))
    except (OSError, AttributeError):
        return False
