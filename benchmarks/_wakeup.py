"""How late this machine wakes a sleeping thread: the floor under any realtime figure.

A thread pinned to the loop CPU under SCHED_FIFO (as the realtime nodes run) sleeps 500 us,
``n`` times, in a child process (so the caller keeps its own scheduling); the overshoot past
each 500 us is the wake-up latency the 1 kHz loop pays on every hop. On a VM whose host
deschedules the virtual CPU, its p99 alone can exceed the loop's whole period.

    .venv/bin/python benchmarks/_wakeup.py
"""

from __future__ import annotations

import json
import subprocess
import sys

_CHILD = r"""
import json, os, time
import numpy as np
n = int(os.environ["N"])
got = []
try:
    os.sched_setaffinity(0, {0})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
    got.append("pinned to CPU 0, SCHED_FIFO")
except (OSError, AttributeError):
    got.append("not pinned or no SCHED_FIFO")
lat = np.empty(n)
for i in range(n):
    t = time.monotonic_ns()
    time.sleep(500e-6)
    lat[i] = time.monotonic_ns() - t - 500_000
print(json.dumps({"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                  "max": float(lat.max()), "n": n, "how": ", ".join(got)}))
"""


def wakeup_overshoot(n: int = 3000) -> dict[str, float | str]:
    """p50, p99 and max (ns) of a 500 us sleep's overshoot, and how the thread ran."""
    out = subprocess.run([sys.executable, "-c", _CHILD], env={"N": str(n)}, check=True,
                         capture_output=True, text=True, timeout=120)
    got: dict[str, float | str] = json.loads(out.stdout)
    return got


def line(n: int = 3000) -> str:
    w = wakeup_overshoot(n)
    return (f"this machine's wake-up ({w['how']}, {n} sleeps of 500 us): overshoot p50 "
            f"{float(w['p50']) / 1e3:.0f} us, p99 {float(w['p99']) / 1e3:.0f} us, max "
            f"{float(w['max']) / 1e3:.0f} us")


if __name__ == "__main__":
    print(line())
