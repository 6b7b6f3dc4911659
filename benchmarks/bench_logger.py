"""Logger throughput: the highest message rate sustained with zero drops (DESIGN.md section 7:
aim >= 100x the nominal load; nominal is 7 channels x 1 kHz = 7,000 messages/s, so 700,000/s).

A router runs in this process; for each offered rate a fresh ``positioner node logger`` process
and a producer process (fresh interpreter, BLOCK publisher: back-pressure, never drop) are
started. The producer floods ``sensors/hall`` HallSample messages (pre-packed, seq 0..N-1) in
1 ms batches at the offered rate for ``--seconds``, then puts ``run_end``; the logger finalises
the MCAP. A rate is sustained when the producer kept up (>= 98 % of the offered rate: the
logger's back-pressure did not slow it down), the logger wrote every message and its per-channel
seq accounting shows zero gaps. The logger's own rate is measured from the file (receive times of
the first and last message). Whatever the search reached, 100x the nominal load is then offered
and what the logger held of it is printed, beside the rate its recording code takes when fed
from memory (no bus).

    .venv/bin/python benchmarks/bench_logger.py [--seconds 2] [--rates 7000,70000,...]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from positioner.bus.protocol import LIVELINESS_PUT
from positioner.bus.router import start_router
from positioner.bus.zenoh_config import free_port, tune_process
from positioner.bus.zenoh_session import ZenohBus
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec, pack_batch
from positioner.datasets.reader import Recording
from positioner.nodes.logger_logic import LoggerLogic

NOMINAL = 7_000
PRODUCER = r"""
import json, sys, time
from positioner.bus.zenoh_config import tune_process
tune_process()
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec, pack_batch
from positioner.datasets import events
from positioner.bus.zenoh_session import ZenohBus
endpoint, rate, seconds = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
n = int(rate * seconds)
pack = codec("HallSample").pack
volts = [0.07, -0.02, 0.05, 0.01, -0.06, 0.03]
payloads = [pack(k * 1000, k, volts) for k in range(n)]
with ZenohBus("bench", connect=[endpoint]) as bus:
    pub = bus.publisher(ch.HALL)
    put = pub.put
    per_ms = rate / 1000.0
    t0 = time.perf_counter()
    sent = 0
    tick = 0
    while sent < n:
        tick += 1
        upto = min(n, int(per_ms * tick))
        for p in payloads[sent:upto]:
            put(p)
        sent = upto
        left = t0 + tick * 1e-3 - time.perf_counter()
        if left > 0:
            time.sleep(left)
    wall = time.perf_counter() - t0
    bus.put(ch.EVENTS, events.event(n * 1000, "bench", events.Kind.RUN_END, {}))
    print(json.dumps({"sent": n, "wall": wall}), flush=True)
    time.sleep(3.0)  # a put is queued, not sent: closing now would drop the queue's tail
"""


def wait_token(bus: ZenohBus, name: str, proc: subprocess.Popen[bytes], timeout: float) -> None:
    watch = bus.watch_nodes()
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited: {proc.communicate()}")
            m = watch.recv(timeout=0.1)
            if m is not None and m.encoding == LIVELINESS_PUT and m.key.endswith("/" + name):
                return
        raise RuntimeError(f"{name} did not come up within {timeout:g} s")
    finally:
        watch.close()


def one_rate(endpoint: str, bus: ZenohBus, rate: float, seconds: float, tmp: Path) -> dict:
    out = tmp / f"logger-{int(rate)}.mcap"
    logger = subprocess.Popen([sys.executable, "-m", "positioner.cli.main", "node", "logger",
                               "--connect", endpoint, "--rig", "bench", "--out", str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        wait_token(bus, "logger", logger, 30)
        time.sleep(0.3)
        prod = subprocess.run([sys.executable, "-c", PRODUCER, endpoint, str(rate), str(seconds)],
                              capture_output=True, text=True, timeout=120 + 2 * seconds,
                              check=False)
        if prod.returncode:
            raise RuntimeError(f"producer failed: {prod.stderr.strip().splitlines()[-1:]}")
        p = json.loads(prod.stdout.strip().splitlines()[-1])
        t_end = time.monotonic()
        try:
            logger.wait(15 + seconds)
            finish = "run_end"
        except subprocess.TimeoutExpired:  # it never saw run_end: stop it (it drains, closes)
            logger.terminate()
            logger.wait(30)
            finish = "SIGTERM"
        finish += f" +{time.monotonic() - t_end:.1f}s"
    finally:
        if logger.poll() is None:
            logger.kill()
            logger.wait()
    topic = ch.key("bench", ch.HALL)
    with Recording(out) as r:
        stats = json.loads(r.metadata()["logger_stats"][topic])
        pubs = [pub for _, _, _, pub, _ in r.records([topic])]
    log_wall = (max(pubs) - min(pubs)) * 1e-9 if len(pubs) > 1 else float("nan")
    out.unlink()
    offered, achieved = rate, p["sent"] / p["wall"]
    ok = (achieved >= 0.98 * offered and stats["count"] == p["sent"] and stats["gaps"] == 0
          and stats["missing"] == 0)
    return {"offered": offered, "achieved": achieved, "written": stats["count"],
            "sent": p["sent"], "gaps": stats["gaps"], "logger_rate": stats["count"] / log_wall,
            "ok": ok, "finish": finish}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="flood duration per rate")
    ap.add_argument("--rates", default="7000,35000,70000,140000,280000,420000,560000,700000,"
                                       "1000000")
    args = ap.parse_args()
    tune_process()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    print(f"bench_logger  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}  {args.seconds:g} s per rate")
    print(f"{'offered/s':>10} {'achieved/s':>11} {'sent':>8} {'written':>8} {'gaps':>5} "
          f"{'logger/s':>10}  sustained  logger finished on")
    best = 0.0
    done: set[float] = set()
    with tempfile.TemporaryDirectory() as tmp, start_router([endpoint]), \
            ZenohBus("bench", connect=[endpoint]) as bus:
        for rate in (float(x) for x in args.rates.split(",")):
            r = one_rate(endpoint, bus, rate, args.seconds, Path(tmp))
            print(f"{r['offered']:>10,.0f} {r['achieved']:>11,.0f} {r['sent']:>8} "
                  f"{r['written']:>8} {r['gaps']:>5} {r['logger_rate']:>10,.0f}  "
                  f"{'yes' if r['ok'] else 'no':>9}  {r['finish']}", flush=True)
            done.add(rate)
            if r["ok"]:
                best = max(best, rate)
            else:
                break
        # the stress: 100x the nominal load offered, whatever the search reached
        stress = 100.0 * NOMINAL
        r = one_rate(endpoint, bus, stress, args.seconds, Path(tmp)) if stress not in done \
            else r
    print(f"highest sustained rate with zero drops: {best:,.0f} messages/s = "
          f"{best / NOMINAL:.0f}x nominal ({NOMINAL:,}/s; aim >= 100x)")
    print(f"at 100x nominal ({stress:,.0f}/s offered): the producer got {r['achieved']:,.0f}/s "
          f"onto the bus; the logger held {r['written']:,} of {r['sent']:,} sent, "
          f"{r['gaps']} seq gaps, written at {r['logger_rate']:,.0f}/s")
    n, rate_own = write_path(200_000)
    print(f"the logger's own write path (LoggerLogic.on_message -> MCAP, no bus, {n:,} "
          f"HallSample): {rate_own:,.0f} messages/s = {rate_own / NOMINAL:.0f}x nominal")
    _, rate_batch = write_path(200_000, batch=20)
    print(f"the same taken as batches of 20 (on_batch, lockstep's default): {rate_batch:,.0f} "
          f"messages/s = {rate_batch / rate_own:.2f}x on_message")


def write_path(n: int, batch: int = 0) -> tuple[int, float]:
    """Messages per second the logger's recording code takes, fed from memory: the ceiling
    under the bus's; with ``batch``, as batches of that many (``LoggerLogic.on_batch``)."""
    pack = codec("HallSample").pack
    volts = [0.07, -0.02, 0.05, 0.01, -0.06, 0.03]
    payloads = [pack(k * 1000, k, volts) for k in range(n)]
    key = ch.key("bench", ch.HALL)
    batches = [pack_batch(payloads[i:i + batch]) for i in range(0, n, batch)] if batch else []
    with tempfile.TemporaryDirectory() as tmp:
        logic = LoggerLogic(Path(tmp) / "w.mcap", 0, {})
        on, on_batch = logic.on_message, logic.on_batch
        t0 = time.perf_counter()
        if batch:
            for b in batches:
                on_batch(key + "/batch", b)
        else:
            for p in payloads:
                on(key, p)
        logic.close()
        wall = time.perf_counter() - t0
    return n, n / wall


if __name__ == "__main__":
    main()
