"""This machine's own floor for a 1 kHz loop (issue 16): a bare loop under the realtime
source's scheduling (pinned to the loop CPU, SCHED_FIFO where permitted:
``nodes.realtime.setup``) that only sleeps to each 1 ms deadline and notes how late it woke.
No bus, no Python work between deadlines: whatever lateness it sees is the machine's (the
host's descheduling, timer slack), and a realtime run cannot do better.
"""

from __future__ import annotations

import json
import subprocess
import sys

_CHILD = r"""
import json, sys, time
import numpy as np
from positioner.nodes import realtime as rt
how = rt.setup(rt.SOURCE_PRIORITY, rt.LOOP_CPU)
n, period = int(float(sys.argv[1]) * 1000), 1_000_000
late = np.empty(n, dtype=np.int64)
t = time.monotonic_ns() + period
for i in range(n):
    left = t - time.monotonic_ns()
    if left > 0:
        time.sleep(left * 1e-9)
    late[i] = time.monotonic_ns() - t
    t += period
    if late[i] > period:  # a stall: the next deadlines are the clock's, as the source's are
        t = time.monotonic_ns() + period
print(json.dumps({"how": how, "n": n,
                  "p50_ns": int(np.percentile(late, 50)), "p99_ns": int(np.percentile(late, 99)),
                  "p999_ns": int(np.percentile(late, 99.9)), "max_ns": int(late.max()),
                  "late_half_period": float((late > period // 2).mean())}))
"""


def floor(seconds: float = 60.0) -> dict[str, float | int | str]:
    """Lateness of a bare 1 kHz loop's wake-ups over ``seconds``: p50/p99/p99.9/max (ns) and
    the share of deadlines missed by more than half a period."""
    out = subprocess.run([sys.executable, "-c", _CHILD, str(seconds)], check=True,
                         capture_output=True, text=True, timeout=seconds + 60)
    got: dict[str, float | int | str] = json.loads(out.stdout)
    return got


def line(f: dict[str, float | int | str]) -> str:
    us = {k: int(f[k]) / 1e3 for k in ("p50_ns", "p99_ns", "p999_ns", "max_ns")}
    return (f"floor ({f['how']}; bare 1 kHz loop, {f['n']} deadlines): lateness p50 "
            f"{us['p50_ns']:.0f} us, p99 {us['p99_ns']:.0f} us, p99.9 {us['p999_ns']:.0f} us, "
            f"max {us['max_ns']:.0f} us; late by > 0.5 ms {float(f['late_half_period']):.2%}")
