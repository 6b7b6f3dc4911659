"""Round trip of the loop link between two processes (issue 16): the floor, the unix LoopLink,
the zenoh LoopLink, side by side from one run.

- raw: a SOCK_SEQPACKET socketpair between this process and a child that echoes (the floor);
- unix: ``bus.unix_link`` as the nodes use it, a step's Hall + laser payloads out, a
  PhaseCurrents payload back (framing, the spin-then-block wait);
- zenoh: the link the nodes had before it, a zenoh peer session each over a unix socket,
  the same payloads on the loop's keys.

Each round trip is paced at 1 kHz (as the loop runs; back-to-back round trips are faster
and say less). Prints p50/p99/p99.9 and max in microseconds and the ratio to the floor.

    python benchmarks/bench_loop_link.py [--n 5000] [--spin-us 0] [--pin]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from positioner.bus import unix_link
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec

HALL = codec("HallSample").pack(1_000_000, 1, [0.01] * 6)
LASER = codec("LaserSample").pack(1_000_000, 1, [2.3e-3] * 3)
CURRENTS = codec("PhaseCurrents").pack(1_000_000, 1, [0.1] * 9)


def _pin(cpu: int) -> None:
    if hasattr(os, "sched_setaffinity") and (os.cpu_count() or 1) > 1:
        os.sched_setaffinity(0, {cpu})


def echo(mode: str, where: str, spin_us: float, pin: bool) -> None:
    """The child: answers every message until the link closes."""
    if pin:
        _pin(1)
    if mode == "raw":
        sock = socket.socket(fileno=int(where))
        while True:
            data = sock.recv(65536)
            if not data:
                return
            sock.send(CURRENTS)
    elif mode == "unix":
        end = unix_link.connect(Path(where), spin_us)
        try:
            while True:
                got = end.recv(None)
                if got is None:
                    continue
                end.send([(ch.CURRENTS, CURRENTS)])
        except unix_link.LinkClosed:
            return
        finally:
            end.close()
    else:
        from positioner.bus.zenoh_config import tune_process
        from positioner.bus.zenoh_session import ZenohBus

        tune_process()
        with ZenohBus("sim0", mode="peer", connect=[where], listen=[]) as bus:
            sub = bus.subscribe("sensors/*", capacity=4096)
            pub = bus.publisher(ch.CURRENTS)
            stop = bus.subscribe("sensors/wake", capacity=4)
            while True:
                m = sub.recv(None)
                if m is None:
                    continue
                if m.key.endswith("/wake"):
                    return
                if m.key.endswith("/laser"):
                    pub.put(CURRENTS)
            del stop


def _stats(rtt_ns: list[int]) -> dict[str, float]:
    a = np.asarray(rtt_ns[len(rtt_ns) // 10:], dtype=float) / 1e3  # the first 10 %: warm-up
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "p999": float(np.percentile(a, 99.9)), "max": float(a.max())}


def _paced(n: int, once: object) -> list[int]:
    out = []
    period = 1_000_000
    t_next = time.monotonic_ns()
    for _ in range(n):
        t_next += period
        while time.monotonic_ns() < t_next - 150_000:
            time.sleep(max(0.0, (t_next - time.monotonic_ns() - 150_000) * 1e-9))
        while time.monotonic_ns() < t_next:
            pass
        t0 = time.monotonic_ns()
        once()  # type: ignore[operator]
        out.append(time.monotonic_ns() - t0)
    return out


def bench_raw(n: int, pin: bool) -> list[int]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    child = subprocess.Popen([sys.executable, __file__, "--echo", "raw", str(b.fileno()),
                              "--pin" if pin else "--no-pin"], pass_fds=(b.fileno(),))
    b.close()

    def once() -> None:
        a.send(HALL + LASER)
        a.recv(65536)

    try:
        return _paced(n, once)
    finally:
        a.close()
        child.wait(5)


def bench_unix(n: int, spin_us: float, pin: bool) -> tuple[list[int], float]:
    lis = unix_link.UnixLoopListener(spin_us=spin_us)
    child = subprocess.Popen([sys.executable, __file__, "--echo", "unix", str(lis.path),
                              "--spin-us", str(spin_us), "--pin" if pin else "--no-pin"])
    end = lis.accept(30.0)
    step = [(ch.HALL, HALL), (ch.LASER, LASER)]

    def once() -> None:
        end.send(step)
        while end.recv(1.0) is None:
            pass

    try:
        rtt = _paced(n, once)
        return rtt, end.spent_spinning_ns / max(1, n)
    finally:
        end.close()
        lis.close()
        child.wait(5)


def bench_zenoh(n: int, pin: bool) -> list[int]:
    from positioner.bus.zenoh_config import tune_process
    from positioner.bus.zenoh_session import ZenohBus

    tune_process()
    with tempfile.TemporaryDirectory(prefix="bench-link-") as tmp:
        ep = f"unixsock-stream/{tmp}/loop.sock"
        with ZenohBus("sim0", mode="peer", connect=[], listen=[ep]) as bus:
            child = subprocess.Popen([sys.executable, __file__, "--echo", "zenoh", ep,
                                      "--pin" if pin else "--no-pin"])
            hall, laser = bus.publisher(ch.HALL), bus.publisher(ch.LASER)
            sub = bus.subscribe("command/*", capacity=4096)
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:  # routes up: the first answer comes back
                hall.put(HALL)
                laser.put(LASER)
                if sub.recv(0.2) is not None:
                    break
            sub.drain()

            def once() -> None:
                hall.put(HALL)
                laser.put(LASER)
                while sub.recv(1.0) is None:
                    pass

            try:
                return _paced(n, once)
            finally:
                bus.publisher(ch.WAKE).put(b"{}")
                child.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--spin-us", type=float, default=0.0)
    ap.add_argument("--pin", action=argparse.BooleanOptionalAction, default=False)
    ap.add_argument("--echo", nargs=2, metavar=("MODE", "WHERE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.echo:
        echo(args.echo[0], args.echo[1], args.spin_us, args.pin)
        return
    if args.pin:
        _pin(0)
    print(f"bench_loop_link  {time.strftime('%Y-%m-%d %H:%M')}  n={args.n} at 1 kHz  "
          f"spin={args.spin_us:g} us  pin={args.pin}  cpus={os.cpu_count()}  "
          f"load={os.getloadavg()[0]:.2f}")
    raw = _stats(bench_raw(args.n, args.pin))
    unix_rtt, spin_ns = bench_unix(args.n, args.spin_us, args.pin)
    unix = _stats(unix_rtt)
    zen = _stats(bench_zenoh(args.n, args.pin))
    print(f"{'link':<8}{'p50 us':>9}{'p99 us':>9}{'p99.9 us':>10}{'max us':>9}"
          f"{'p50 / raw':>11}{'p99 / raw':>11}")
    for name, s in (("raw", raw), ("unix", unix), ("zenoh", zen)):
        print(f"{name:<8}{s['p50']:>9.1f}{s['p99']:>9.1f}{s['p999']:>10.1f}{s['max']:>9.0f}"
              f"{s['p50'] / raw['p50']:>10.2f}x{s['p99'] / raw['p99']:>10.2f}x")
    print(f"unix link: spinning cost {spin_ns / 1e3:.1f} us of CPU per round trip")


if __name__ == "__main__":
    main()
