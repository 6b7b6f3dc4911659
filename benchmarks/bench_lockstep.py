"""Lockstep over Zenoh: simulated seconds per wall second (DESIGN.md section 7: loop >= 8, end to end >= 5).

Launches a ``hold`` (default 10 s) with every node its own process on a free loopback port,
exactly as ``positioner run hold --duration 10`` does, once per loop link (unix, zenoh) and
per publish batch (samples per put on the bus: 1, a put per sample; 20, the default). Two
figures each: the loop (``experiment_start`` to ``run_end`` as the launcher hears them, every
sample logged) and end to end (launch to the finalised MCAP, start-up included).

    .venv/bin/python benchmarks/bench_lockstep.py [--seconds 10] [--links unix,zenoh]
                                                  [--batches 1,20]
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
from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.launch.launcher import launch
from positioner.run.config import NetworkSettings, RunConfig, RunSpec


def one(experiment: str, seconds: float, link: str, batch: int) -> dict[str, float]:
    seen: dict[str, float] = {}

    def on_event(e: dict[str, Any]) -> None:
        seen.setdefault(str(e.get("type")), time.monotonic())

    with tempfile.TemporaryDirectory() as tmp:
        spec = RunSpec(experiment, duration_s=seconds, out=Path(tmp) / "ls.mcap",
                       mode="lockstep")
        net = NetworkSettings(listen=f"tcp/127.0.0.1:{free_port()}", loop_link=link,
                              publish_batch=batch)
        res = launch(RunConfig(spec, network=net), on_event=on_event)
        cost = {"source": res.loop.get("publish_us_per_sample", float("nan"))}
        logged = 0
        if res.path.exists():
            with Recording(res.path) as r:
                logged = r.counts().get(ch.key(spec.rig, ch.HALL), 0)
                for e in r.json(ch.key(spec.rig, ch.EVENTS)):
                    if e.get("type") == "node_counts" and e.get("node") == "controller":
                        cost["controller"] = e["detail"].get("publish_us_per_sample")
    if res.problems:
        print(f"{link}: launch problems: {res.problems}")
    loop = seen.get("run_end", 0.0) - seen.get("experiment_start", 0.0)
    return {"sim": res.sim_s, "wall": res.wall_s, "end_to_end": res.speed,
            "loop": res.sim_s / loop if loop > 0 else float("nan"),
            "misses": float(res.loop.get("misses", -1)), "logged": float(logged),
            "pub_src": float(cost.get("source") or float("nan")),
            "pub_ctl": float(cost.get("controller") or float("nan"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated duration")
    ap.add_argument("--experiment", default="hold")
    ap.add_argument("--links", default="unix,zenoh", help="comma-separated: unix, zenoh")
    ap.add_argument("--batches", default="1,20", help="comma-separated samples per put")
    args = ap.parse_args()
    print(f"bench_lockstep  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}  load={os.getloadavg()[0]:.2f}  {args.experiment} "
          f"{args.seconds:g} s, every sample logged")
    print(f"{'link':<7}{'batch':>6}{'loop (sim s / wall s)':>24}{'end to end':>12}"
          f"{'wall s':>9}{'misses':>8}{'hall logged':>12}"
          f"{'bus puts us/sample: source':>29}{'controller':>12}")
    rows = {(link, int(b)): one(args.experiment, args.seconds, link, int(b))
            for link in args.links.split(",") for b in args.batches.split(",")}
    for (link, b), r in rows.items():
        print(f"{link:<7}{b:>6}{r['loop']:>24.2f}{r['end_to_end']:>12.2f}{r['wall']:>9.2f}"
              f"{r['misses']:>8.0f}{r['logged']:>12.0f}{r['pub_src']:>29.1f}"
              f"{r['pub_ctl']:>12.1f}")
    batches = sorted({b for _, b in rows})
    for link in dict.fromkeys(link for link, _ in rows):
        if len(batches) > 1:
            lo, hi = rows[(link, batches[0])], rows[(link, batches[-1])]
            print(f"{link}: batch {batches[-1]} / batch {batches[0]}: loop "
                  f"{hi['loop'] / lo['loop']:.2f}x, end to end "
                  f"{hi['end_to_end'] / lo['end_to_end']:.2f}x")
    print("aims: loop >= 8, end to end >= 5 simulated s per wall s")


if __name__ == "__main__":
    main()
