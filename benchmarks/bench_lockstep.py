"""Lockstep over Zenoh: simulated seconds per wall second (DESIGN.md section 7: loop >= 8, end to end >= 5).

Launches a ``hold`` (default 10 s) with every node its own process on a free loopback port,
exactly as ``positioner run hold --duration 10`` does, once per loop link (unix, zenoh) and
per publish batch (samples per put on the bus: 1, a put per sample; 20, the default). Two
figures each: the loop (``experiment_start`` to ``run_end`` as the launcher hears them, every
sample logged) and end to end (launch to the finalised MCAP, start-up included), with the
start-up (the call to ``experiment_start``) and what follows ``run_end`` (the logger's last
samples, the file finalised, the nodes stopped) in seconds beside them. ``--pin on,off``
compares the loop's two processes on one CPU against wherever the OS puts them (the default).

    .venv/bin/python benchmarks/bench_lockstep.py [--seconds 10] [--links unix,zenoh]
                                                  [--batches 1,20] [--pin on,off] [--repeat N]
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
from positioner.run.config import LaunchSettings, NetworkSettings, RunConfig, RunSpec


def one(experiment: str, seconds: float, link: str, batch: int, pin: bool
        ) -> dict[str, float]:
    seen: dict[str, float] = {}

    def on_event(e: dict[str, Any]) -> None:
        seen.setdefault(str(e.get("type")), time.monotonic())

    with tempfile.TemporaryDirectory() as tmp:
        spec = RunSpec(experiment, duration_s=seconds, out=Path(tmp) / "ls.mcap",
                       mode="lockstep")
        net = NetworkSettings(listen=f"tcp/127.0.0.1:{free_port()}", loop_link=link,
                              publish_batch=batch)
        t_call = time.monotonic()
        res = launch(RunConfig(spec, network=net, launch=LaunchSettings(pin=pin or None)),
                     on_event=on_event)
        t_back = time.monotonic()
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
            "start_s": seen.get("experiment_start", t_back) - t_call,
            "after_s": t_back - seen.get("run_end", t_back),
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
    ap.add_argument("--pin", default="off", help="comma-separated on/off: the loop's two "
                    "processes on one CPU, the rest on the other (launch.pin; lockstep's "
                    "default: off)")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of every combination")
    args = ap.parse_args()
    print(f"bench_lockstep  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}  load={os.getloadavg()[0]:.2f}  {args.experiment} "
          f"{args.seconds:g} s, every sample logged")
    print(f"{'link':<7}{'batch':>6}{'pin':>5}{'loop (sim s / wall s)':>24}{'end to end':>12}"
          f"{'wall s':>9}{'start-up s':>12}{'after s':>9}{'misses':>8}{'hall logged':>12}"
          f"{'bus puts us/sample: source':>29}{'controller':>12}")
    rows: dict[tuple[str, int, str], list[dict[str, float]]] = {}
    for _ in range(args.repeat):  # rounds: the machine's load moves between them
        for link in args.links.split(","):
            for b in args.batches.split(","):
                for pin in args.pin.split(","):
                    r = one(args.experiment, args.seconds, link, int(b), pin == "on")
                    rows.setdefault((link, int(b), pin), []).append(r)
                    print(f"{link:<7}{b:>6}{pin:>5}{r['loop']:>24.2f}{r['end_to_end']:>12.2f}"
                          f"{r['wall']:>9.2f}{r['start_s']:>12.2f}{r['after_s']:>9.2f}"
                          f"{r['misses']:>8.0f}{r['logged']:>12.0f}{r['pub_src']:>29.1f}"
                          f"{r['pub_ctl']:>12.1f}", flush=True)

    def med(key: tuple[str, int, str], what: str) -> float:
        return float(sorted(r[what] for r in rows[key])[len(rows[key]) // 2])

    batches = sorted({b for _, b, _ in rows})
    for link in dict.fromkeys(k[0] for k in rows):
        for pin in dict.fromkeys(k[2] for k in rows):
            if len(batches) > 1:
                lo, hi = (link, batches[0], pin), (link, batches[-1], pin)
                print(f"{link}, pin {pin}: batch {batches[-1]} / batch {batches[0]}: loop "
                      f"{med(hi, 'loop') / med(lo, 'loop'):.2f}x, end to end "
                      f"{med(hi, 'end_to_end') / med(lo, 'end_to_end'):.2f}x (medians)")
        for b in batches:
            if (link, b, "on") in rows and (link, b, "off") in rows:
                on, off = (link, b, "on"), (link, b, "off")
                print(f"{link}, batch {b}: pinned / not: loop "
                      f"{med(on, 'loop') / med(off, 'loop'):.2f}x, end to end "
                      f"{med(on, 'end_to_end') / med(off, 'end_to_end'):.2f}x (medians)")
    print("aims: loop >= 8, end to end >= 5 simulated s per wall s")


if __name__ == "__main__":
    main()
