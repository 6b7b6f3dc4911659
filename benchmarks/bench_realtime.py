"""Closed loop over processes in realtime: sample-to-command latency and deadline misses,
beside this machine's floor from the same run (DESIGN.md section 7: p99 <= the floor's + 0.1
ms, misses <= the floor's + 0.1 %, 60 s at 1 kHz), for each loop link.

Launches a ``hold`` in ``--mode realtime`` (source paced by the wall clock, every node its own
process, source/controller/router pinned to CPU 0 and the logger to CPU 1 as the launcher
does) and prints the source's loop summary (``run_end``) plus the spread of the 10 Hz
``status/loop`` windows and the safe-state/fault events of the run.

    .venv/bin/python benchmarks/bench_realtime.py [--seconds 60] [--floor-seconds 60]
        [--links unix,zenoh] [--no-pin] [--batches 1,20]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
from _floor import floor
from _floor import line as floor_line
from _wakeup import line as wakeup_line

from positioner.bus.zenoh_config import free_port
from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.launch.launcher import launch
from positioner.run.config import LaunchSettings, NetworkSettings, RunConfig, RunSpec


def one(experiment: str, seconds: float, pin: bool, link: str, batch: int | None) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        spec = RunSpec(experiment, duration_s=seconds, out=Path(tmp) / "rt.mcap",
                       mode="realtime")
        ep = f"tcp/127.0.0.1:{free_port()}"
        res = launch(RunConfig(spec, network=NetworkSettings(listen=ep, loop_link=link,
                                                             publish_batch=batch),
                               launch=LaunchSettings(pin=pin)))
        windows, kinds = None, Counter[str]()
        if res.path.exists():
            with Recording(res.path) as r:
                windows = r.read(ch.key(spec.rig, ch.LOOP))
                kinds = Counter(e["type"] for e in r.json(ch.key(spec.rig, ch.EVENTS)))
    if res.problems:
        print(f"{link}: launch problems: {res.problems}")
    lp = res.loop
    if not lp:
        print(f"{link}: no run_end loop summary")
        return
    n, miss = int(lp.get("samples", 0)), int(lp.get("misses", 0))
    us = {k: float(lp.get(k, 0)) / 1e3 for k in ("latency_p50_ns", "latency_p99_ns",
                                                  "latency_p999_ns", "latency_max_ns")}
    tag = f"{link}, batch {batch or 1}"
    print(f"{tag:<16} {experiment} {seconds:g} s realtime: {n} samples, {miss} deadline misses "
          f"({miss / max(n, 1):.3%}); sample-to-command latency p50 "
          f"{us['latency_p50_ns']:.0f} us, p99 {us['latency_p99_ns']:.0f} us, p99.9 "
          f"{us['latency_p999_ns']:.0f} us, max {us['latency_max_ns']:.0f} us")
    if windows is not None and len(windows["seq"]):
        p99 = windows["latency_p99_ns"].astype(np.int64) / 1e3
        d_miss = np.diff(np.concatenate([[0], windows["misses"].astype(np.int64)]))
        print(f"{'':17}status/loop windows ({len(p99)} x 100 ms): window p99 median "
              f"{np.median(p99):.0f} us, worst {p99.max():.0f} us; windows with misses: "
              f"{(d_miss > 0).sum()}; events: {dict(kinds)}")
    return


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="duration of each run")
    ap.add_argument("--floor-seconds", type=float, default=60.0)
    ap.add_argument("--experiment", default="hold")
    ap.add_argument("--links", default="unix,zenoh")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the processes to CPUs")
    ap.add_argument("--batches", default="1", help="comma-separated samples per put on the "
                    "bus (realtime's default: 1)")
    args = ap.parse_args()
    print(f"bench_realtime  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}  pinned={not args.no_pin}  load={os.getloadavg()[0]:.2f}")
    print(wakeup_line())
    f = floor(args.floor_seconds)  # before the runs, in the same benchmark run
    print(floor_line(f))
    print(f"aims: p99 <= floor p99 + 100 us = {(int(f['p99_ns']) + 100_000) / 1e3:.0f} us; "
          f"misses <= floor + 0.1 % = {float(f['late_half_period']) + 0.001:.2%}")
    for link in args.links.split(","):
        for b in args.batches.split(","):
            one(args.experiment, args.seconds, not args.no_pin, link, int(b))


if __name__ == "__main__":
    main()
