"""What a realtime node asks of the operating system, and says it got.

The source and the controller of a realtime run share one CPU (a round trip between two
processes on one CPU costs a third of one across two: no cross-CPU wake-up), run under
SCHED_FIFO where that is permitted (a lab PC's other work cannot preempt them), lock their
memory (no page fault in the loop), and keep the garbage collector out of the loop: frozen
after the warm-up, collected between experiments. The router, the logger and the calibrator
take the other CPU. A lockstep run asked to (``[launch] pin = true``) pins the same way
(``pin``: the source and the controller take turns on one CPU, each hand-over a wake-up on
the CPU just given up rather than a cross-CPU one), and nothing more.
"""

from __future__ import annotations

import ctypes
import gc
import os
import time

LOOP_CPU = 0  # source and controller
OTHER_CPU = 1  # router, logger, calibrator
# the source above the controller: when the command it waits for arrives it takes the shared
# CPU at once (an equal priority would wait for the controller to finish its log puts)
SOURCE_PRIORITY, CONTROLLER_PRIORITY = 60, 50
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def pin(cpu: int) -> str:
    """This process (and the threads it starts from now on) on ``cpu`` alone, where the
    machine has more than one; one line of what it got."""
    if (os.cpu_count() or 1) < 2:
        return "not pinned (one CPU)"
    try:
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    except (OSError, AttributeError) as e:
        return f"not pinned ({getattr(e, 'strerror', e)})"


def unpin() -> None:
    """Every CPU again: a node starts (imports, loads its kernels) on whichever is free; the
    launcher's process, which it inherits, holds the other CPU alone for the router."""
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except (OSError, AttributeError, ValueError):
        pass


def setup(priority: int, cpu: int = LOOP_CPU, fifo: bool = True) -> str:
    """Pin this process (and the threads it starts from now on) to ``cpu``, ask for
    SCHED_FIFO at ``priority`` and mlockall; one line of what was granted."""
    got = [pin(cpu)]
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


# the machine's own wake-up latency, measured by the source before sample 0
WAKEUP_SLEEPS = 400
WAKEUP_SLEEP_NS = 500_000
# a p99 above this leaves the 1 kHz loop no room: a sample wakes at least four threads (the
# receive thread and the node's, on each side) and the aim is p99 < 0.5 ms in all
WAKEUP_WARN_NS = 250_000


def wakeup_overshoot(n: int = WAKEUP_SLEEPS, sleep_ns: int = WAKEUP_SLEEP_NS
                     ) -> dict[str, int]:
    """How late this thread wakes from ``n`` sleeps of ``sleep_ns`` (as it is scheduled now:
    call it after ``setup``): the overshoot's p50, p99 and max in ns. The floor under any
    realtime figure: on a VM whose host deschedules the virtual CPU it can pass 1 ms."""
    late = []
    for _ in range(n):
        t = time.monotonic_ns()
        time.sleep(sleep_ns * 1e-9)
        late.append(time.monotonic_ns() - t - sleep_ns)
    late.sort()
    return {"wakeup_p50_ns": max(0, late[len(late) // 2]),
            "wakeup_p99_ns": max(0, late[min(len(late) - 1, (99 * len(late)) // 100)]),
            "wakeup_max_ns": max(0, late[-1]), "wakeup_sleeps": n}


def wakeup_warning(detail: dict[str, object]) -> str | None:
    """One line when a node's ``realtime`` event says its CPU wakes too late for 1 kHz."""
    p99, mx = detail.get("wakeup_p99_ns"), detail.get("wakeup_max_ns")
    if not isinstance(p99, int) or not isinstance(mx, int) or p99 <= WAKEUP_WARN_NS:
        return None
    return (f"this machine wakes the loop's threads {p99 / 1e3:.0f} us late at p99 (max "
            f"{mx / 1e6:.1f} ms; {detail.get('wakeup_sleeps')} sleeps on the loop CPU before "
            f"sample 0): the 1 kHz loop will miss deadlines, and may fault; the realtime aims "
            f"need a host with a bounded timer latency")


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
