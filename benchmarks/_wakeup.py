"""How late this machine wakes a sleeping thread: the floor under any realtime figure.

A child process pinned to the loop CPU under SCHED_FIFO, as the realtime source runs
(``nodes.realtime.setup``), sleeps 500 us ``n`` times (``realtime.wakeup_overshoot``, the
measurement the source makes before sample 0); the overshoot past each 500 us is the wake-up
latency the 1 kHz loop pays on every hop. On a VM whose host deschedules the virtual CPU, its
p99 alone can exceed the loop's whole period.

    .venv/bin/python benchmarks/_wakeup.py
"""

from __future__ import annotations

import json
import subprocess
import sys

_CHILD = r"""
import json, sys
from positioner.nodes import realtime as rt
how = rt.setup(rt.SOURCE_PRIORITY, rt.LOOP_CPU)
print(json.dumps({**rt.wakeup_overshoot(int(sys.argv[1])), "how": how}))
"""


def wakeup_overshoot(n: int = 3000) -> dict[str, int | str]:
    """p50, p99 and max (ns) of a 500 us sleep's overshoot, and how the thread ran."""
    out = subprocess.run([sys.executable, "-c", _CHILD, str(n)], check=True,
                         capture_output=True, text=True, timeout=120)
    got: dict[str, int | str] = json.loads(out.stdout)
    return got


def line(n: int = 3000) -> str:
    w = wakeup_overshoot(n)
    us = {k: int(w[k]) / 1e3 for k in ("wakeup_p50_ns", "wakeup_p99_ns", "wakeup_max_ns")}
    return (f"this machine's wake-up ({w['how']}; {n} sleeps of 500 us): overshoot p50 "
            f"{us['wakeup_p50_ns']:.0f} us, p99 {us['wakeup_p99_ns']:.0f} us, max "
            f"{us['wakeup_max_ns']:.0f} us")


if __name__ == "__main__":
    print(line())
