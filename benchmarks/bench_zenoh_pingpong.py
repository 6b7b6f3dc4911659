"""Zenoh round-trip latency through the project's bus (DESIGN.md section 9).

A router runs in the ping process; a pong process (fresh interpreter) connects as a client and
answers every ``sensors/hall`` sample with a ``command/currents`` sample carrying the same
bytes. Ping sends N samples paced at 1 kHz and prints median / p99 / p99.9 of the round trip,
for each receive style (blocking ``recv()`` and the ``recv(timeout)`` poll nodes use) with the
two processes unpinned and both pinned to one CPU, through the router and (for comparison)
peer to peer on one direct link. Every configuration runs in its own
process so pinning applies to zenoh's threads too (they inherit the affinity at creation).

    .venv/bin/python benchmarks/bench_zenoh_pingpong.py [--n 5000] [--rate 1000]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

PONG = r"""
import os, sys
cpu, endpoint, style, topo = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
if cpu >= 0:
    os.sched_setaffinity(0, {cpu})
from positioner.bus.zenoh_config import tune_process
tune_process()
from positioner.datasets import channels as ch
from positioner.bus.zenoh_session import ZenohBus
mode = "client" if topo == "router" else "peer"
with ZenohBus("bench", mode=mode, connect=[endpoint]) as bus:
    inbox = bus.subscribe(ch.HALL)
    out = bus.publisher(ch.CURRENTS)
    bus.token("pong")
    timeout = None if style == "block" else 0.5
    while True:
        m = inbox.recv(timeout=timeout)
        if m is not None:
            out.put(m.payload)
"""


def worker(n: int, rate: float, pinned: bool, style: str, topo: str) -> None:
    cpu = min(os.sched_getaffinity(0)) if pinned else -1
    if pinned:
        os.sched_setaffinity(0, {cpu})
    from positioner.bus.zenoh_config import tune_process

    tune_process()
    import numpy as np

    from positioner.bus.router import start_router
    from positioner.bus.zenoh_config import free_port
    from positioner.bus.zenoh_session import ZenohBus
    from positioner.datasets import channels as ch

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    if topo == "router":  # ping -> router -> pong -> router -> ping, router in this process
        router = start_router([endpoint])
        bus = ZenohBus("bench", connect=[endpoint])
    else:  # ping and pong as peers on one direct link, no router
        router = None
        bus = ZenohBus("bench", mode="peer", listen=[endpoint])
    with bus:
        pong = subprocess.Popen([sys.executable, "-c", PONG, str(cpu), endpoint, style, topo])
        try:
            replies = bus.subscribe(ch.CURRENTS)
            watch = bus.watch_nodes()
            deadline = time.monotonic() + 20
            while (m := watch.recv(timeout=0.5)) is None or not m.key.endswith("/pong"):
                if time.monotonic() > deadline:
                    raise SystemExit("pong did not start")
            ping = bus.publisher(ch.HALL)
            timeout = None if style == "block" else 1.0
            period = 1.0 / rate
            rtt = np.empty(n)
            lost = 0
            for _ in range(200):  # warm-up: routes, caches, page faults
                ping.put(b"w" * 64)
                replies.recv(timeout=1.0)
            t_next = time.perf_counter()
            for i in range(n):
                t_next += period
                payload = i.to_bytes(8, "little") + b"\0" * 56
                t0 = time.perf_counter()
                ping.put(payload)
                m = replies.recv(timeout=timeout)
                rtt[i] = time.perf_counter() - t0
                if m is None or m.payload != payload:
                    lost += 1
                delay = t_next - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        finally:
            pong.kill()
            pong.wait(5)
    if router is not None:
        router.close()
    us = rtt * 1e6
    where = f"pinned cpu{cpu}" if pinned else "unpinned   "
    print(
        f"{topo:6s} {where}  recv={style:5s}  n={n}  median {np.median(us):7.1f} us  "
        f"p99 {np.percentile(us, 99):7.1f} us  p99.9 {np.percentile(us, 99.9):7.1f} us  "
        f"max {us.max():8.1f} us  lost {lost}",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--topology", choices=("router", "peer", "both"), default="both")
    ap.add_argument("--worker", nargs=3, metavar=("PINNED", "STYLE", "TOPOLOGY"))
    args = ap.parse_args()
    if args.worker:
        worker(args.n, args.rate, args.worker[0] == "1", args.worker[1], args.worker[2])
        return
    print(f"zenoh ping-pong round trip, 64 B, {args.rate:.0f} Hz, cpus {os.cpu_count()}")
    topologies = ("router", "peer") if args.topology == "both" else (args.topology,)
    for topo in topologies:
        for pinned in ("0", "1"):
            for style in ("block", "poll"):
                cmd = [sys.executable, __file__, "--n", str(args.n), "--rate", str(args.rate),
                       "--worker", pinned, style, topo]
                subprocess.run(cmd, check=True, timeout=120)


if __name__ == "__main__":
    main()
