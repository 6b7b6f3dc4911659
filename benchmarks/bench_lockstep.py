"""Lockstep over Zenoh: simulated seconds per wall second (DESIGN.md section 7, aim >= 5).

Launches a ``hold`` (default 10 s) with every node its own process on a free loopback port,
exactly as ``positioner run hold --duration 10`` does. Two figures: end to end (launch to the
finalised MCAP, start-up included) and the loop alone (``experiment_start`` to ``run_end`` as
seen by the launcher's event subscriber).

    .venv/bin/python benchmarks/bench_lockstep.py [--seconds 10] [--experiment hold]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from positioner.bus.zenoh_config import free_port
from positioner.launch.launcher import launch
from positioner.run.config import NetworkSettings, RunConfig, RunSpec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated duration")
    ap.add_argument("--experiment", default="hold")
    args = ap.parse_args()
    seen: dict[str, float] = {}

    def on_event(e: dict[str, Any]) -> None:
        seen.setdefault(str(e.get("type")), time.monotonic())

    with tempfile.TemporaryDirectory() as tmp:
        spec = RunSpec(args.experiment, duration_s=args.seconds, out=Path(tmp) / "ls.mcap",
                       mode="lockstep")
        res = launch(RunConfig(spec, network=NetworkSettings(listen=f"tcp/127.0.0.1:{free_port()}")),
                     on_event=on_event)
    print(f"bench_lockstep  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}")
    if res.problems:
        print(f"launch problems: {res.problems}")
    print(f"{args.experiment}: {res.sim_s:.1f} s simulated; end to end {res.wall_s:.2f} s wall "
          f"-> {res.speed:.2f} simulated s per wall s")
    if "experiment_start" in seen and "run_end" in seen:
        loop = seen["run_end"] - seen["experiment_start"]
        print(f"loop only (experiment_start -> run_end): {loop:.2f} s wall -> "
              f"{res.sim_s / loop:.2f} simulated s per wall s (aim >= 5)")
    if res.loop:
        print(f"samples {res.loop.get('samples')}, misses {res.loop.get('misses')}")


if __name__ == "__main__":
    main()
