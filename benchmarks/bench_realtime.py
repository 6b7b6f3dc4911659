"""Closed loop over Zenoh in realtime: sample-to-command latency and deadline misses
(DESIGN.md section 7: aim p99 < 0.5 ms and misses < 0.1 % over 60 s at 1 kHz).

Launches a ``hold`` in ``--mode realtime`` (source paced by the wall clock, every node its own
process, source/controller/router pinned to CPU 0 and the logger to CPU 1 as the launcher
does) and prints the source's loop summary (``run_end``) plus the spread of the 10 Hz
``status/loop`` windows and the safe-state/fault events of the run.

    .venv/bin/python benchmarks/bench_realtime.py [--seconds 60] [--no-pin]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
from _wakeup import line as wakeup_line

from positioner.bus.zenoh_config import free_port
from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.launch.launcher import launch
from positioner.run.config import LaunchSettings, NetworkSettings, RunConfig, RunSpec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="duration of the run")
    ap.add_argument("--experiment", default="hold")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the processes to CPUs")
    args = ap.parse_args()
    floor = wakeup_line()  # before the run, on a quiet machine
    with tempfile.TemporaryDirectory() as tmp:
        spec = RunSpec(args.experiment, duration_s=args.seconds, out=Path(tmp) / "rt.mcap",
                       mode="realtime")
        ep = f"tcp/127.0.0.1:{free_port()}"
        res = launch(RunConfig(spec, network=NetworkSettings(listen=ep),
                               launch=LaunchSettings(pin=not args.no_pin)))
        windows, kinds = None, Counter()
        if res.path.exists():
            with Recording(res.path) as r:
                windows = r.read(ch.key(spec.rig, ch.LOOP))
                kinds = Counter(e["type"] for e in r.json(ch.key(spec.rig, ch.EVENTS)))
    print(f"bench_realtime  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}  pinned={not args.no_pin}")
    print(floor)
    if res.problems:
        print(f"launch problems: {res.problems}")
    lp = res.loop
    if not lp:
        print("no run_end loop summary")
        return
    n, miss = lp.get("samples", 0), lp.get("misses", 0)
    us = {k: lp.get(k, 0) / 1e3 for k in ("latency_p50_ns", "latency_p99_ns",
                                           "latency_p999_ns", "latency_max_ns")}
    print(f"{args.experiment} {args.seconds:g} s realtime: {n} samples, {miss} deadline misses "
          f"({100 * miss / max(n, 1):.3f} %; aim < 0.1 %)")
    print(f"sample-to-command latency (answered samples): p50 {us['latency_p50_ns']:.0f} us, "
          f"p99 {us['latency_p99_ns']:.0f} us (aim < 500), p99.9 {us['latency_p999_ns']:.0f} us, "
          f"max {us['latency_max_ns']:.0f} us")
    if windows is not None and len(windows["seq"]):
        p99 = windows["latency_p99_ns"].astype(np.int64) / 1e3
        d_miss = np.diff(np.concatenate([[0], windows["misses"].astype(np.int64)]))
        print(f"status/loop windows ({len(p99)} x 100 ms): window p99 median {np.median(p99):.0f}"
              f" us, worst {p99.max():.0f} us; windows with misses: {(d_miss > 0).sum()}")
    print(f"events: {dict(kinds)}")


if __name__ == "__main__":
    main()
