"""Per-sample cost of the simulated stage alone (DESIGN.md section 7: the 1 kHz loop runs in
Python, so every microsecond of the stage's sample path counts).

One simulated sample as the source node runs it (``positioner.pipelines.source``): take the
readings (``sample``), schedule the command at t_k + d (``command``), integrate to t_k+1
(``step``). The commanded currents vary every sample, as a closed loop's would.

    .venv/bin/python benchmarks/bench_stage.py [--samples 20000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import time

import numpy as np

from positioner.stage.params import NOMINAL
from positioner.stage.simulator import StageSimulator

PERIOD_NS = round(NOMINAL.sample_period_s * 1e9)  # Section IV: 1 kHz
DELAY_NS = round(NOMINAL.command_delay_s * 1e9)  # DESIGN.md 4: arrival at t_k + d


def commands(n: int) -> list[np.ndarray]:
    """Pre-computed 9-phase commands (0.4 A sinusoids), so only the stage is timed."""
    k = np.arange(n)[:, None]
    j = np.arange(9)[None, :]
    return list(0.4 * np.sin(0.013 * k * (j + 1) + 0.7 * j))


def run(n: int) -> float:
    """Seconds of wall time for n samples of sample + command + step."""
    sim = StageSimulator(NOMINAL, seed=0, start_pose=np.array([0.01, -0.02, 0, 0, 0, 0.05]))
    cmds = commands(n)
    t0 = time.perf_counter()
    for cur in cmds:
        sim.sample()
        sim.command(cur, sim.t_ns + DELAY_NS)
        sim.step(sim.t_ns + PERIOD_NS)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    run(min(args.samples, 1000))  # warm up (cached discretisations, imports)
    us = [run(args.samples) / args.samples * 1e6 for _ in range(args.repeats)]
    print(f"bench_stage  {dt.datetime.now().isoformat(timespec='seconds')}  cpus={os.cpu_count()}")
    print(f"stage sample+command+step: {min(us):.1f} us/sample best of {args.repeats} "
          f"(median {sorted(us)[len(us) // 2]:.1f}, {args.samples} samples each)")
    print(f"= {1e3 / min(us):.1f} simulated s per wall s for the stage alone")


if __name__ == "__main__":
    main()
