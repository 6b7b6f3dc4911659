"""Monitors cost the loop nothing (issue 9): a realtime ``hold`` alone, with a live monitor
attached, and with a monitor that is stopped (SIGSTOP) for 2 s mid-run, side by side in one
run of this script (the VM's speed varies from day to day, so only same-run figures compare).

Each case is its own realtime run over Zenoh (every node its own process, pinned as the
launcher does); the monitor is the real ``positioner monitor`` dashboard in another process,
its output thrown away. Prints the source's loop summary (``run_end``) per case, and the
ratios to the run without a monitor (aim: p99 within +10 %, no more misses).

    .venv/bin/python benchmarks/bench_monitor.py [--seconds 20] [--repeat 1]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

from positioner.bus.zenoh_config import free_port
from positioner.launch.launcher import LaunchResult, launch
from positioner.run.config import NetworkSettings, RunConfig, RunSpec

POSITIONER = str(Path(sys.executable).parent / "positioner")


def one(case: str, seconds: float, tmp: Path) -> dict[str, Any]:
    """One realtime run (the launcher in this thread: it takes the signals); the monitor is
    started, stopped and continued from a helper thread."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    spec = RunSpec("hold", duration_s=seconds, out=tmp / f"{case}.mcap", mode="realtime")
    procs: list[subprocess.Popen[bytes]] = []
    done = threading.Event()

    def watch() -> None:
        if done.wait(3.0):  # the router is up; the monitor joins while the nodes start
            return
        mon = subprocess.Popen([POSITIONER, "monitor", "--connect", ep, "--seconds",
                                str(seconds + 60)], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        procs.append(mon)
        if case == "stalled" and not done.wait(4.0 + seconds / 2):
            mon.send_signal(signal.SIGSTOP)
            done.wait(2.0)
            mon.send_signal(signal.SIGCONT)

    helper = threading.Thread(target=watch, daemon=True) if case != "alone" else None
    if helper is not None:
        helper.start()
    try:
        res: LaunchResult = launch(RunConfig(spec, network=NetworkSettings(listen=ep)))
    finally:
        done.set()
        if helper is not None:
            helper.join(10)
        for mon in procs:
            mon.send_signal(signal.SIGCONT)
            mon.terminate()
            mon.wait(10)
    lp = dict(res.loop)
    lp["problems"] = res.problems
    return lp


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="duration of each run")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of the three cases")
    args = ap.parse_args()
    cases = ("alone", "monitor", "stalled")
    got: dict[str, list[dict[str, Any]]] = {c: [] for c in cases}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            for c in cases:  # interleaved, so a drift of the VM touches every case alike
                got[c].append(one(c, args.seconds, Path(tmp)))
    print(f"bench_monitor  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}  {args.seconds:g} s realtime hold x {args.repeat}")
    base = got["alone"]
    print(f"{'case':<9} {'samples':>8} {'misses':>7} {'p50 us':>7} {'p99 us':>7} "
          f"{'p99.9 us':>8} {'p99 vs alone':>12} {'misses vs alone':>15}")
    for c in cases:
        for i, lp in enumerate(got[c]):
            if not lp.get("samples"):
                print(f"{c:<9} no loop summary: {lp.get('problems')}")
                continue
            p99 = lp["latency_p99_ns"] / 1e3
            b = base[i] if i < len(base) and base[i].get("samples") else None
            ratio = f"{p99 / (b['latency_p99_ns'] / 1e3):.2f}x" if b else "-"
            dm = f"{lp['misses'] - b['misses']:+d}" if b else "-"
            print(f"{c:<9} {lp['samples']:>8} {lp['misses']:>7} "
                  f"{lp['latency_p50_ns'] / 1e3:>7.0f} {p99:>7.0f} "
                  f"{lp['latency_p999_ns'] / 1e3:>8.0f} {ratio:>12} {dm:>15}")


if __name__ == "__main__":
    main()
