"""What a realtime node asks of the operating system, and says it got.

The source and the controller of a realtime run share one CPU (a round trip between two
processes on one CPU costs a third of one across two: no cross-CPU wake-up), run under
SCHED_FIFO where that is permitted (a lab PC's other work cannot preempt them), lock their
memory (no page fault in the loop), and keep the garbage collector out of the loop: frozen
after the warm-up, collected between experiments. The router, the logger and the calibrator
take the other CPU.
"""

from __future__ import annotations

import ctypes
import gc
import os

LOOP_CPU = 0  # source and controller
OTHER_CPU = 1  # router, logger, calibrator
# the source above the controller: when the command it waits for arrives it takes the shared
# CPU at once (an equal priority would wait for the controller to finish its log puts)
SOURCE_PRIORITY, CONTROLLER_PRIORITY = 60, 50
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def setup(priority: int, cpu: int = LOOP_CPU, fifo: bool = True) -> str:
    """Pin this process (and the threads it starts from now on) to ``cpu``, ask for
    SCHED_FIFO at ``priority`` and mlockall; one line of what was granted."""
    got = []
    try:
        os.sched_setaffinity(0, {cpu})
        got.append(f"pinned to CPU {cpu}")
    except (OSError, AttributeError) as e:
        got.append(f"not pinned ({getattr(e, 'strerror', e)})")
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            got.append(f"SCHED_FIFO priority {priority}")
        except (OSError, AttributeError) as e:
            got.append(f"no SCHED_FIFO ({getattr(e, 'strerror', e)})")
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            got.append("memory locked")
        else:
            got.append(f"memory not locked ({os.strerror(ctypes.get_errno())})")
    except (OSError, AttributeError):
        got.append("memory not locked (no mlockall)")
    return ", ".join(got)


def fifo() -> bool:
    """Whether this process runs under SCHED_FIFO (a spinning wait would starve its CPU)."""
    try:
        return os.sched_getscheduler(0) == os.SCHED_FIFO
    except (OSError, AttributeError):
        return False


def freeze_gc() -> None:
    """After the warm-up: what exists now is never collected, and nothing is collected
    during the loop (``collect`` between experiments)."""
    gc.collect()
    gc.freeze()
    gc.disable()


def collect() -> None:
    """Between experiments: the garbage of the last one, outside the loop."""
    gc.collect()
