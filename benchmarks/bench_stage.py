"""Per-sample cost of the simulated stage alone, compiled and (for comparison) interpreted.

One simulated sample as a Python source would run it through ``StageSimulator``: take the
readings (``sample``), schedule the command at t_k + d (``command``), integrate to t_k+1
(``step``), with the commanded currents varying every sample as a closed loop's would. The
same loop is then run with numba's JIT disabled (the same code, interpreted), so the ratio is
what compiling the stage's kernels buys; and once more through the ``sim`` rig driver
(``nodes.sim_rig.SimRig``: ``read``, ``write``, ``advance``), the path the Zenoh source takes.
The in-process runner does not pay the wrapper's per-call dispatch: its whole loop is one
compiled call (``bench_inprocess.py``).

    .venv/bin/python benchmarks/bench_stage.py [--samples 20000] [--repeats 5] [--no-compare]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import time

import numpy as np
from _interpreted import interpreted

from positioner.nodes.rig import RigSetup
from positioner.nodes.sim_rig import SimRig
from positioner.stage.params import NOMINAL
from positioner.stage.simulator import StageSimulator

PERIOD_NS = round(NOMINAL.sample_period_s * 1e9)  # Section IV: 1 kHz
DELAY_NS = round(NOMINAL.command_delay_s * 1e9)  # DESIGN.md 4: arrival at t_k + d


def commands(n: int) -> np.ndarray:
    """Pre-computed 9-phase commands (0.4 A sinusoids), so only the stage is timed."""
    k = np.arange(n)[:, None]
    j = np.arange(9)[None, :]
    return np.ascontiguousarray(0.4 * np.sin(0.013 * k * (j + 1) + 0.7 * j))


START = (0.01, -0.02, 0.0, 0.0, 0.0, 0.05)


def run(n: int) -> float:
    """Seconds of wall time for n samples of sample + command + step."""
    sim = StageSimulator(NOMINAL, seed=0, start_pose=np.array(START))
    cmds = commands(n)
    t0 = time.perf_counter()
    for cur in cmds:
        sim.sample()
        sim.command(cur, sim.t_ns + DELAY_NS)
        sim.step(sim.t_ns + PERIOD_NS)
    return time.perf_counter() - t0


def run_rig(n: int) -> float:
    """The same n samples through the sim rig driver (read, write, advance)."""
    rig = SimRig(RigSetup(start_pose=START), NOMINAL)
    cmds = commands(n)
    t = 0
    t0 = time.perf_counter()
    for k, cur in enumerate(cmds):
        rig.read(k, t)
        rig.write(cur, t + DELAY_NS)
        t += PERIOD_NS
        rig.advance(t)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-compare", action="store_true", help="skip the interpreted run")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    run(min(args.samples, 200))  # compile or load the kernels, allocate
    us = sorted(run(args.samples) / args.samples * 1e6 for _ in range(args.repeats))
    rig_us = sorted(run_rig(args.samples) / args.samples * 1e6 for _ in range(args.repeats))
    if args.json:
        print("JSON " + json.dumps({"us": us[0]}))
        return
    print(f"bench_stage  {dt.datetime.now().isoformat(timespec='seconds')}  cpus={os.cpu_count()}")
    print(f"compiled:    {us[0]:8.1f} us/sample best of {args.repeats} "
          f"(median {us[len(us) // 2]:.1f}, {args.samples} samples each) "
          f"= {1e3 / us[0]:.1f} simulated s per wall s for the stage alone")
    print(f"sim driver:  {rig_us[0]:8.1f} us/sample best of {args.repeats} "
          f"(median {rig_us[len(rig_us) // 2]:.1f}): the same through RigIO")
    if not args.no_compare:
        slow = interpreted(__file__, "--samples", "300", "--repeats", "1")["us"]
        print(f"interpreted: {slow:8.1f} us/sample (NUMBA_DISABLE_JIT=1, 300 samples)  "
              f"ratio {slow / us[0]:.0f}x")


if __name__ == "__main__":
    main()
