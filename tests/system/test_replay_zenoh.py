"""``positioner replay`` as a real process over loopback Zenoh (issue 9): into a fresh logger,
at recorded timing, as the source of a live controller, and its one-line errors.

The recording replayed is a 1 s in-process ``hold`` run made once per module. Every endpoint
is a free loopback port; every process is stopped in ``finally`` (``conftest.no_leftovers``
fails a test that leaves one behind).
"""

from __future__ import annotations

import json
import selectors
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    POSITIONER,
    CliResult,
    assert_one_line_error,
    finish_cli,
    run_cli,
    start_cli,
    tagged,
)

from positioner.bus.zenoh_config import free_port
from positioner.bus.zenoh_session import ZenohBus
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import decode_json, stamp_seq
from positioner.datasets.reader import Recording
from positioner.launch.inprocess import run_in_process
from positioner.run.config import RunSpec

pytestmark = pytest.mark.slow

RIG = "sim0"


def topic(c: ch.Channel) -> str:
    return ch.key(RIG, c)


@pytest.fixture(scope="module")
def original(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 1 s ``hold`` recorded in-process (seconds; its chunks are what replay must order)."""
    out = tmp_path_factory.mktemp("replay") / "hold.mcap"
    run_in_process(RunSpec("hold", duration_s=1.0, out=out))
    return out


def start_replay(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([POSITIONER, "replay", *args], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def node(name: str, endpoint: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "positioner.cli.main", "node", name,
                             "--connect", endpoint, "--rig", RIG, *args],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def wait_line(p: subprocess.Popen[str], needle: str, timeout: float = 20.0) -> str:
    """The first stdout line of ``p`` containing ``needle``, read without blocking past the
    timeout."""
    assert p.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if sel.select(timeout=0.2):
                line = p.stdout.readline()
                if needle in line:
                    return line
                if not line:
                    break
        raise AssertionError(f"no {needle!r} line from replay: {p.poll()=}")
    finally:
        sel.close()


def stop_all(*procs: subprocess.Popen[str]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[str]]]:
    started: list[subprocess.Popen[str]] = []
    yield started
    stop_all(*started)


def by_channel(path: Path) -> dict[str, list[bytes]]:
    with Recording(path) as r:
        out: dict[str, list[bytes]] = {t: [] for t in r.topics()}
        for t, _, data in r.messages():
            out[t].append(data)
    return out


# ------------------------------------------------------------------- into a fresh logger


def test_max_replay_into_a_fresh_logger_records_the_same_payloads(
        original: Path, endpoint: str, tmp_path: Path,
        procs: list[subprocess.Popen[str]]) -> None:
    out = tmp_path / "again.mcap"
    replay = start_replay(str(original), "--max", "--listen", endpoint, "--wait-for", "logger")
    procs.append(replay)
    assert endpoint in wait_line(replay, "router listening on")
    logger = node("logger", endpoint, "--out", str(out))
    procs.append(logger)
    stdout, stderr = replay.communicate(timeout=60)
    assert replay.returncode == 0, stderr
    logger_out, _ = logger.communicate(timeout=20)  # it closes its file after run_end
    assert logger.returncode == 0, logger_out
    assert out.exists() and not Path(f"{out}.part").exists()
    notes = [ln for ln in stderr.splitlines() if "command/" in ln]
    assert len(notes) == 1 and "command/currents, command/wrench" in notes[0], stderr
    assert "messages/s" in stdout.strip().splitlines()[-1], stdout

    want, got = by_channel(original), by_channel(out)
    replayed = {t for t in want if "/command/" not in t}
    assert set(got) == replayed, "the new recording's channels are not the replayed ones"
    for t in sorted(replayed):
        assert got[t] == want[t], f"{t}: {len(got[t])} payloads vs {len(want[t])} recorded"
    assert len(got[topic(ch.HALL)]) == 1000


# ------------------------------------------------------------------------ recorded timing


class Sleeper(threading.Thread):
    """How late 1 ms sleeps wake on this machine meanwhile: the scheduling jitter that no
    replay can beat, measured beside the subscriber."""

    def __init__(self) -> None:
        super().__init__(daemon=True, name="jitter-baseline")
        self.late_ns: list[int] = []
        self.done = threading.Event()

    def run(self) -> None:
        t = time.monotonic_ns()
        while not self.done.is_set():
            t += 1_000_000
            time.sleep(max(0, t - time.monotonic_ns()) * 1e-9)
            now = time.monotonic_ns()
            self.late_ns.append(now - t)
            t = max(t, now - 1_000_000)  # no catch-up bursts after a stall

    def p99_ms(self) -> float:
        return float(np.percentile(self.late_ns, 99)) / 1e6 if self.late_ns else 0.0


def test_speed_one_keeps_the_recorded_intervals(original: Path, endpoint: str,
                                                procs: list[subprocess.Popen[str]]) -> None:
    """A subscriber in another process sees the 1 kHz samples at their recorded intervals.
    Bounds are loose for this shared 2-core VM: p99 below 5 ms plus what the machine's own
    scheduling costs meanwhile (a background CI run can stall everyone), and the replay's
    length within 10 % (what catches a replay that does not pace at all). The figures to
    reach (p99 < 1 ms) are measured by benchmarks/bench_replay.py."""
    replay = start_replay(str(original), "--speed", "1", "--topics", "sensors/*,events",
                          "--listen", endpoint, "--wait-for", "probe")
    procs.append(replay)
    wait_line(replay, "router listening on")
    arrivals: list[int] = []
    stamps: list[int] = []
    baseline = Sleeper()
    with ZenohBus(RIG, connect=[endpoint]) as bus:
        sub = bus.subscribe("**", capacity=1 << 14)
        token = bus.token("probe")
        baseline.start()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            m = sub.recv(timeout=0.5)
            if m is None:
                assert replay.poll() is None, replay.communicate()
                continue
            now = time.monotonic_ns()
            if m.key.endswith("/sensors/hall"):
                arrivals.append(now)
                stamps.append(stamp_seq(m.payload)[0])
            elif m.key.endswith("/events") and decode_json(m.payload)["type"] == events.Kind.RUN_END:
                break
        baseline.done.set()
        token.close()
    baseline.join(1)
    stdout, stderr = replay.communicate(timeout=30)
    assert replay.returncode == 0, stderr
    assert len(arrivals) == 1000
    err_ms = np.abs(np.diff(arrivals) - np.diff(stamps)) / 1e6
    p50, p99 = np.percentile(err_ms, [50, 99])
    length = (arrivals[-1] - arrivals[0]) / (stamps[-1] - stamps[0])
    print(f"interval error p50 {p50:.3f} ms, p99 {p99:.3f} ms; length x{length:.3f}; "
          f"machine's 1 ms sleep p99 late {baseline.p99_ms():.3f} ms; {stdout.strip()}")
    assert p99 < 5.0 + baseline.p99_ms(), (
        f"interval error p99 {p99:.2f} ms (p50 {p50:.3f}); the machine's own p99 "
        f"{baseline.p99_ms():.2f} ms")
    assert 0.9 < length < 1.1, length
    assert "timing error p50" in stdout


def test_sigterm_stops_the_replay_with_its_summary(original: Path, endpoint: str,
                                                   procs: list[subprocess.Popen[str]]) -> None:
    replay = start_replay(str(original), "--speed", "0.25", "--listen", endpoint)
    procs.append(replay)
    wait_line(replay, "router listening on")
    time.sleep(1.5)
    replay.terminate()
    stdout, _ = replay.communicate(timeout=20)
    assert replay.returncode == 130
    line = stdout.strip().splitlines()[-1]
    assert "stopped at" in line and "speed 0.25" in line, line


# --------------------------------------------------------------------- a live controller


def test_as_source_drives_a_live_controller(original: Path, endpoint: str,
                                            procs: list[subprocess.Popen[str]]) -> None:
    """Software in the loop: the controller node answers every replayed sample, and with the
    recorded calibration and schedule it computes the recorded commands bit for bit."""
    replay = start_replay(str(original), "--as-source", "--listen", endpoint,
                          "--wait-for", "controller,probe")
    procs.append(replay)
    wait_line(replay, "router listening on")
    hint = wait_line(replay, "run the controller with")
    assert "--experiment hold --duration 1.0" in hint, hint
    assert "--loop-link zenoh" in hint, hint  # the replayed samples are on the bus
    with ZenohBus(RIG, connect=[endpoint]) as bus:
        sub = bus.subscribe(ch.CURRENTS, capacity=1 << 14)
        evs = bus.subscribe(ch.EVENTS, capacity=1024)
        token = bus.token("probe")
        controller = node("controller", endpoint, "--experiment", "hold", "--duration", "1",
                          "--loop-link", "zenoh")
        procs.append(controller)
        ctl_out, _ = controller.communicate(timeout=60)  # it stops at the replayed run_end
        time.sleep(0.2)
        currents = [m.payload for m in sub.drain()]
        seen = [decode_json(m.payload) for m in evs.drain()]
        token.close()
    stdout, stderr = replay.communicate(timeout=30)
    assert controller.returncode == 0, ctl_out
    assert replay.returncode == 0, stderr
    result = json.loads(ctl_out.strip().splitlines()[-1])["controller"]
    assert result["faults"] == 0 and result["commands"] >= 990, result
    assert len(currents) == result["commands"]
    recorded = by_channel(original)[topic(ch.CURRENTS)]
    assert currents == recorded[:len(currents)], "the live controller's commands differ"
    loaded = [e for e in seen if e["type"] == events.Kind.CALIBRATION_LOADED]
    assert loaded and loaded[0]["detail"]["from"] == "bus", loaded  # the recorded record
    assert "sensors/hall 1000" in stdout and "command" not in stdout.split("(")[1]


# ---------------------------------------------------------------------------- bad input


BAD_CASES = ("commands-only", "not-mcap", "missing", "speed", "user-alone")


@pytest.fixture(scope="module")
def bad_inputs(original: Path, tmp_path_factory: pytest.TempPathFactory
               ) -> dict[str, tuple[CliResult, tuple[str, ...]]]:
    """Each bad input's replay (what it said, what its error must name), the five processes
    side by side (each refuses within its start-up), each on a port of its own."""
    tmp = tmp_path_factory.mktemp("bad-input")
    bad = tmp / "notes.mcap"
    bad.write_text("hello\n")
    cases = {
        "commands-only": ([str(original), "--topics", "command/*"],
                          ("only command channels", "--allow-commands")),
        "not-mcap": ([str(bad)], ("not an MCAP file", str(bad))),
        "missing": ([str(tmp / "nope.mcap")], ("no such file",)),
        "speed": ([str(original), "--speed", "0"], ("--speed 0", "> 0")),
        "user-alone": ([str(original), "--user", "lab"], ("--user and --password-file",)),
    }
    with tagged("the bad inputs' replays"):
        started = {case: start_cli(["replay", *args, "--listen",
                                    f"tcp/127.0.0.1:{free_port()}"])
                   for case, (args, _) in cases.items()}
        return {case: (finish_cli(p, timeout=30), cases[case][1])
                for case, p in started.items()}


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_is_one_line_and_publishes_nothing(
        case: str, bad_inputs: dict[str, tuple[CliResult, tuple[str, ...]]]) -> None:
    res, needles = bad_inputs[case]
    assert res.returncode == 2
    assert_one_line_error(res, *needles)
    assert "router listening" not in res.stdout  # refused before the bus was touched


def test_a_truncated_part_file_replays_to_its_last_complete_chunk(
        original: Path, endpoint: str, tmp_path: Path) -> None:
    # a logger killed mid-run leaves the flushed chunks and a torn one; make one of two
    # chunks: the in-process run wrote a single chunk, so write a second recording in two
    from positioner.datasets.mcap_io import RunWriter

    two = tmp_path / "two.mcap"
    with Recording(original) as r, RunWriter(two, fsync=False) as w:
        ids: dict[int, int] = {}
        for n, (cid, seq, log, pub, data) in enumerate(r.records_by_time()):
            c = r.channels[cid]
            if cid not in ids:
                ids[cid] = w.channel(c.topic, r.topics()[c.topic])
            w.write(ids[cid], data, log, pub, seq)
            if n == 3000:
                w.flush()
    part = tmp_path / "cut.mcap.part"
    data = two.read_bytes()
    part.write_bytes(data[:len(data) - len(data) // 4])
    res = run_cli(["replay", str(part), "--max", "--topics", "sensors/hall", "--listen",
                   endpoint], timeout=30)
    assert res.returncode == 0, res.stderr
    line = res.stdout.strip().splitlines()[-1]
    assert "the recording is truncated: replayed up to" in line, line
    hall = int(line.split("sensors/hall ")[1].split(")")[0])
    assert 300 < hall < 1000, line
