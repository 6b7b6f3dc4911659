"""Replay timing and throughput (issue 9): how faithfully ``positioner replay --speed 1`` keeps
the recorded 1 kHz intervals as a subscriber in another process sees them (aim: p99 of
|arrival interval - recorded interval| < 1 ms), and how fast ``--max`` goes, losslessly.

A ``hold`` run of ``--seconds`` is recorded in-process first. ``positioner replay`` then runs
as its own process with its own router on a free loopback port and waits (``--wait-for``) for
this process, which subscribes to the rig, declares the token ``bench`` and timestamps every
``sensors/hall`` sample on arrival (blocking receive, tuned like a node). ``--max`` replays
every channel (commands included) to the same subscriber, which counts what it gets.

    .venv/bin/python benchmarks/bench_replay.py [--seconds 10] [--runs 1]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import selectors
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from positioner.bus.zenoh_config import free_port, tune_process
from positioner.bus.zenoh_session import ZenohBus
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import decode_json, stamp_seq

RIG = "sim0"
POSITIONER = str(Path(sys.executable).parent / "positioner")
# The machine's own floor, measured meanwhile in a third process: how late a 1 ms sleep wakes
# (tuned like a node). No replay can keep intervals better than its scheduler wakes it.
SLEEPER = r"""
import sys, time
from positioner.bus.zenoh_config import tune_process
tune_process()
end = time.monotonic_ns() + int(float(sys.argv[1]) * 1e9)
t, late = time.monotonic_ns(), []
while t < end:
    t += 1_000_000
    time.sleep(max(0, t - time.monotonic_ns()) * 1e-9)
    now = time.monotonic_ns()
    late.append(now - t)
    t = max(t, now - 1_000_000)
late.sort()
print(late[len(late) // 2] // 1000, late[int(len(late) * 0.99)] // 1000)
"""


def record(seconds: float, out: Path) -> None:
    from positioner.launch.inprocess import run_in_process
    from positioner.run.config import RunSpec

    run_in_process(RunSpec("hold", duration_s=seconds, out=out))


def _wait_router(p: subprocess.Popen[str], timeout: float = 30.0) -> None:
    assert p.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if sel.select(0.2):
                line = p.stdout.readline()
                if "router listening" in line:
                    return
                if not line:
                    break
        raise SystemExit(f"replay did not start: {p.communicate()}")
    finally:
        sel.close()


def replay_once(path: Path, *args: str) -> tuple[list[int], list[int], int, str]:
    """One replay into this process: (hall arrival ns, hall stamps, messages, replay's line)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([POSITIONER, "replay", str(path), "--listen", endpoint,
                          "--wait-for", "bench", *args], stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    arrivals: list[int] = []
    stamps: list[int] = []
    n = 0
    try:
        _wait_router(p)
        with ZenohBus(RIG, connect=[endpoint]) as bus:
            sub = bus.subscribe("**", capacity=1 << 16)
            token = bus.token("bench")
            wake = bus.publisher(ch.WAKE)

            done = threading.Event()

            def watchdog() -> None:  # wakes the blocking receive should replay die early
                while p.poll() is None and not done.wait(0.1):
                    pass
                if not done.wait(1.0):
                    wake.put(b"{}")

            threading.Thread(target=watchdog, daemon=True).start()
            while True:
                m = sub.recv(None)
                now = time.monotonic_ns()
                if m is None or m.key.endswith("/wake"):
                    break
                n += 1
                if m.key.endswith("/sensors/hall"):
                    arrivals.append(now)
                    stamps.append(stamp_seq(m.payload)[0])
                elif m.key.endswith("/events") and \
                        decode_json(m.payload).get("type") == events.Kind.RUN_END:
                    break
            done.set()
            token.close()
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    if p.returncode != 0:
        raise SystemExit(f"replay failed ({p.returncode}): {err.strip()}")
    return arrivals, stamps, n, out.strip().splitlines()[-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="recorded hold, s")
    ap.add_argument("--runs", type=int, default=1, help="--speed 1 replays to measure")
    a = ap.parse_args()
    tune_process()
    print(f"# bench_replay {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC, {os.cpu_count()} "
          f"CPUs, load {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hold.mcap"
        record(a.seconds, path)
        for run in range(a.runs):
            sleeper = subprocess.Popen([sys.executable, "-c", SLEEPER, str(a.seconds)],
                                       stdout=subprocess.PIPE, text=True)
            arrivals, stamps, _, line = replay_once(path, "--speed", "1")
            floor = sleeper.communicate(timeout=a.seconds + 60)[0].split()
            err_us = np.abs(np.diff(arrivals) - np.diff(stamps)) / 1e3
            p50, p99, p999 = np.percentile(err_us, [50, 99, 99.9])
            length = (arrivals[-1] - arrivals[0]) / max(1, stamps[-1] - stamps[0])
            print(f"--speed 1 run {run + 1}: {len(arrivals)} hall samples; |arrival interval "
                  f"- recorded interval| p50 {p50:.0f} us, p99 {p99:.0f} us, p99.9 "
                  f"{p999:.0f} us, max {err_us.max():.0f} us; length x{length:.4f}; the "
                  f"machine's 1 ms sleep wakes late p50 {floor[0]} us, p99 {floor[1]} us")
            print(f"  replay: {line}")
        _, _, n, line = replay_once(path, "--max", "--allow-commands")
        print(f"--max --allow-commands: this subscriber received {n} messages")
        print(f"  replay: {line}")


if __name__ == "__main__":
    main()
