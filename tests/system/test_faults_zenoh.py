"""Fault injection (issue 11): real runs over loopback Zenoh, one fault each, and what was kept.

Each case starts ``positioner run`` (a launcher, its router, four node processes), injects one
fault mid-run and then asserts, from the recording and from the run's events:

- the stage ends in a safe state (the source's ``safe_state``: the currents dropped; or the
  controller's ``sensor_timeout``: it stopped commanding; or the run finished under control);
- the ``events`` channel says what happened (``node_lost``, ``safe_state``, ``stopped``,
  ``router_outage``, ...; where the logger is the node that failed, the events on the bus);
- the MCAP stays readable (finalised, or a ``.part`` readable up to its last complete chunk);
- the samples lost are counted and bounded: what a node said it published (``run_end`` /
  ``node_counts``) or received, less what the file holds.

Each case adds a row to the table of the README's Reliability section; with
``POSITIONER_FAULT_TABLE=FILE`` the rows are written there (``-s`` prints them too).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import POSITIONER, find_node, wait_for_data

from positioner.bus.liveliness import GONE_CONFIRM_S
from positioner.bus.zenoh_config import free_port
from positioner.bus.zenoh_session import ZenohBus
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import decode_json
from positioner.datasets.reader import Recording
from positioner.launch.launcher import LaunchResult
from positioner.nodes.controller import GONE_GRACE_S
from positioner.nodes.logger import FLUSH_INTERVAL_S
from positioner.nodes.source import LOCKSTEP_TIMEOUT_MS
from positioner.run.sections import PUBLISH_BATCH as _BATCHES

pytestmark = pytest.mark.slow

RIG = "sim0"
HALL = ch.HALL.suffix
ROWS: list[str] = []


@pytest.fixture(scope="module", autouse=True)
def fault_table() -> Iterator[None]:
    """The README table's rows, as this run of the suite measured them."""
    yield
    if ROWS:
        text = "\n".join(ROWS) + "\n"
        if os.environ.get("POSITIONER_FAULT_TABLE"):
            Path(os.environ["POSITIONER_FAULT_TABLE"]).write_text(text)
        print("\n" + text)


def row(case: str, seen: str, safe: str, kept: str, lost: str) -> None:
    ROWS.append(f"| {case} | {seen} | {safe} | {kept} | {lost} |")


# ------------------------------------------------------------------------------ helpers


def start(tmp: Path, name: str, *args: str, connect: str | None = None,
          cwd: Path | None = None, out: Path | None = None
          ) -> tuple[subprocess.Popen[str], Path, str]:
    """``positioner run ARGS`` in the background (default ``hold --duration 60``: long
    enough, at lockstep's speed, to be mid-run when the fault comes): its process, recording
    and router endpoint (a free loopback port, or ``connect``)."""
    out = out or tmp / f"{name}.mcap"
    endpoint = connect or f"tcp/127.0.0.1:{free_port()}"
    net = ["--connect", endpoint] if connect else ["--listen", endpoint]
    p = subprocess.Popen([POSITIONER, "run", *(args or ("hold", "--duration", "60")),
                          "--out", str(out), *net],
                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=cwd)
    return p, out, endpoint


def finish(p: subprocess.Popen[str], timeout: float = 40.0) -> str:
    """The run's stderr once it has ended (killed if it outlives ``timeout``)."""
    try:
        _, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return err


def error_lines(stderr: str) -> list[str]:
    return [" ".join(ln.split()) for ln in stderr.splitlines()
            if ln.startswith("positioner: error:")]


class BusEvents(threading.Thread):
    """The run's events as they cross its router (for the cases where the logger is the node
    that failed, so the file cannot hold them), with the wall time each arrived."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(daemon=True, name="test-events")
        self.bus = ZenohBus(RIG, connect=[endpoint])
        self.sub = self.bus.subscribe(ch.EVENTS, capacity=4096)
        self.got: list[tuple[int, dict[str, Any]]] = []
        self.done = False
        self.start()

    def run(self) -> None:
        while not self.done:
            m = self.sub.recv(timeout=0.05)
            if m is not None:
                self.got.append((time.time_ns(), decode_json(m.payload)))

    def types(self) -> list[str]:
        return [e["type"] for _, e in self.got]

    def close(self) -> None:
        self.done = True
        self.join(2.0)
        self.bus.close()


@dataclass
class Kept:
    """What a recording holds: events (with the wall time the logger received each), the
    per-channel counts, and the accounting the nodes put in it."""

    path: Path
    truncated: bool
    counts: dict[str, int]
    events: list[dict[str, Any]]
    events_rx_ns: list[int]
    hall_seq: np.ndarray
    hall_rx_ns: np.ndarray
    stats: dict[str, dict[str, Any]] = field(default_factory=dict)

    def of(self, kind: str, node: str | None = None) -> list[dict[str, Any]]:
        return [e for e in self.events if e["type"] == kind and node in (None, e["node"])]

    def rx_ns(self, e: dict[str, Any]) -> int:
        return self.events_rx_ns[self.events.index(e)]

    def published(self, node: str | None = None) -> dict[str, int]:
        """What the nodes (or one) said they published per channel."""
        out: dict[str, int] = {}
        for e in self.events:
            if e["type"] in (events.Kind.RUN_END, events.Kind.NODE_COUNTS) and node in (None, e["node"]):
                for k, n in (e["detail"].get("published") or {}).items():
                    out[k] = out.get(k, 0) + n
        return out

    def received(self, node: str) -> dict[str, int]:
        got = [e for e in self.events if e["type"] in (events.Kind.RUN_END, events.Kind.NODE_COUNTS)
               and e["node"] == node]
        return dict(got[-1]["detail"].get("received") or {}) if got else {}

    def recorded(self, suffix: str) -> int:
        return self.counts.get(ch.key(RIG, suffix), 0)

    def lost(self, node: str | None = None) -> dict[str, int]:
        """Per channel the nodes (or ``node``, the ``events`` it shares with the others left
        out) published: published less recorded."""
        return {k: n - self.recorded(k) for k, n in self.published(node).items()
                if node is None or k != ch.EVENTS.suffix}

    def nothing_lost(self, *nodes: str) -> bool:
        """Every message ``nodes`` put on their own channels is in the file."""
        return all(n == 0 for node in nodes for n in self.lost(node).values())


def kept(out: Path) -> Kept:
    """The recording of a run: finalised, or else its ``.part``; readable either way."""
    path = out if out.exists() else Path(f"{out}.part")
    with Recording(path) as r:
        topic = ch.key(RIG, ch.EVENTS)
        evs, rx = [], []
        for _, _, _, pub, payload in r.records([topic]):
            evs.append(json.loads(payload))
            rx.append(int(pub))
        hall = r.read(ch.key(RIG, ch.HALL))
        hall_rx = np.array([pub for _, _, _, pub, _ in r.records([ch.key(RIG, ch.HALL)])],
                           dtype=np.int64)
        stats = {ch.split_key(t)[1]: json.loads(s)
                 for t, s in r.metadata().get("logger_stats", {}).items()}
        return Kept(path, r.truncated, r.counts(), evs, rx, hall["seq"].astype(np.int64),
                    hall_rx, stats)


def contiguous(seq: np.ndarray) -> bool:
    return len(seq) > 0 and seq[0] == 0 and bool((np.diff(seq) == 1).all())


def event_types(k: Kept, *skip: str) -> str:
    """The run's event types in order, the routine ones left out, repeats collapsed."""
    routine = {events.Kind.EXPERIMENT_START, events.Kind.EXPERIMENT_END, events.Kind.CALIBRATION_LOADED,
               events.Kind.REALTIME, *skip}
    out: list[str] = []
    for e in k.events:
        t = e["type"] if e["type"] != events.Kind.NODE_COUNTS else f"node_counts({e['node']})"
        if t not in routine and (not out or out[-1] != t):
            out.append(t)
    return ", ".join(out)


def summary_lost(k: Kept) -> str:
    lost = {c: n for c, n in k.lost().items() if n}
    return ", ".join(f"{c} {n}" for c, n in lost.items()) or "0"


# ------------------------------------------------------------------------ accounting


def _balanced(k: Kept) -> dict[str, tuple[int, int | None, int]]:
    """Per channel: published (the nodes' own counts), received (the logger), recorded."""
    return {c: (n, k.stats.get(c, {}).get("count"), k.recorded(c))
            for c, n in k.published().items()}


def test_a_clean_run_accounts_for_every_message_in_process_and_over_zenoh(
        tmp_path: Path, clean_hold: tuple[LaunchResult, Path]) -> None:
    """Issue 11, part 5: the source's ``run_end`` and the other nodes' ``node_counts`` say
    what each put on every channel; in a clean run that is what the logger received and
    what the file holds, channel by channel, in process as over Zenoh (the clean lockstep
    hold of 1 s that test_pipeline checks too: conftest.clean_hold)."""
    from positioner.launch.inprocess import run_in_process
    from positioner.run.config import RunSpec

    ip = run_in_process(RunSpec("hold", duration_s=1.0, out=tmp_path / "ip.mcap"))
    res, out = clean_hold
    assert res.ok, res.problems
    for path in (ip.path, out):
        k = kept(path)
        counts = [i for i, e in enumerate(k.events) if e["type"] == events.Kind.NODE_COUNTS]
        assert sorted(k.events[i]["node"] for i in counts) == ["calibrator", "controller"]
        ends = [i for i, e in enumerate(k.events) if e["type"] == events.Kind.RUN_END]
        assert len(ends) == 1 and ends[0] < min(counts)  # the nodes count at the run's end
        table = _balanced(k)
        assert set(table) == {ch.key(RIG, c).split("/", 2)[2] for c in
                              (ch.HALL, ch.LASER, ch.TRUTH, ch.ESTIMATE, ch.SETPOINT,
                               ch.WRENCH, ch.CURRENTS, ch.LOOP, ch.CALIBRATION, ch.EVENTS)}
        for c, (published, received, recorded) in table.items():
            assert published == received == recorded, (path.name, c, table[c])
        assert table[HALL][0] == 1000
        assert k.received("controller")[HALL] == 1000
        assert k.received("source")[ch.CURRENTS.suffix] == 1000


# --------------------------------------------------------------------------- kill -9


def _kill_mid_run(tmp: Path, tag: str, node: str, name: str, *args: str,
                  data_s: float = 1.0, cwd: Path | None = None
                  ) -> tuple[subprocess.Popen[str], str, Path, int]:
    """``positioner run ARGS`` (default ``hold --duration 60``), ``node`` killed (-9) once
    ``data_s`` of samples are recorded: the run, its stderr, its recording and the wall time
    of the kill."""
    p, out, _ = start(tmp, name, *args, cwd=cwd)
    pid = find_node(tag, node)
    wait_for_data(out, p, data_s)
    os.kill(pid, signal.SIGKILL)
    killed_ns = time.time_ns()
    return p, finish(p), out, killed_ns


PUBLISH_BATCH = _BATCHES["lockstep"]  # these runs are lockstep
TAIL_MS = 200  # a killed node's unsent tail, by the run's clock: its batch and zenoh's queue
LINKS = pytest.mark.parametrize("link", ["unix", "zenoh"])  # issue 16: the loop's links


@LINKS
def test_kill_source_the_controller_stops_commanding(tmp_path: Path, no_leftovers: str,
                                                     link: str) -> None:
    """The controller stops commanding at once: over the unix link the source's end of it
    closed, over the zenoh link the source's liveliness token went away (not after a
    silence: in lockstep a silence is the machine's, LOCKSTEP_SENSOR_TIMEOUT_MS)."""
    p, err, out, killed_ns = _kill_mid_run(tmp_path, no_leftovers, "source", f"killsrc-{link}",
                                           "hold", "--duration", "60", "--loop-link", link)
    assert p.returncode != 0
    errs = error_lines(err)
    assert len(errs) == 1 and "node source was killed by SIGKILL at " in errs[0], err
    k = kept(out)
    assert out.exists() and not k.truncated  # the logger was stopped last: finalised
    lost = k.of(events.Kind.NODE_LOST)
    assert lost and lost[0]["detail"]["node"] == "source", k.events
    timeout = k.of(events.Kind.SENSOR_TIMEOUT, "controller")
    assert timeout, f"the controller did not stop commanding: {event_types(k)}"
    # the controller answered the samples it got and nothing after them
    got = k.received("controller")[HALL]
    assert k.recorded(ch.CURRENTS.suffix) <= got
    # it stops at once (no samples come); the watch thread says so at its next look (every
    # 20 ms) once GONE_GRACE_S passed without the run's end; over zenoh the token's leaving
    # is confirmed first (GONE_CONFIRM_S) and reaches it through the router
    assert timeout[0]["detail"]["after_ms"] == 0, timeout[0]
    why = "loop link closed" if link == "unix" else "liveliness token went away"
    assert why in timeout[0]["detail"]["reason"], timeout[0]
    said_ms = (k.rx_ns(timeout[0]) - killed_ns) / 1e6  # from the kill, to the logger
    delay_ms = (k.rx_ns(timeout[0]) - int(k.hall_rx_ns.max())) / 1e6
    slack = 100 if link == "unix" else 100 + GONE_CONFIRM_S * 1e3 + 100
    assert GONE_GRACE_S * 1e3 <= said_ms <= GONE_GRACE_S * 1e3 + slack, said_ms
    assert contiguous(k.hall_seq) and k.stats[HALL]["gaps"] == 0
    # the source's own count went with it: the controller's count of samples is the bound.
    # Only the tail is missing (contiguous, above): the source's batch in progress and what
    # zenoh had not sent, less than TAIL_MS of the run (samples at 1 kHz), as for the controller
    assert 0 <= got - k.recorded(HALL) < TAIL_MS, (got, k.recorded(HALL))
    assert k.nothing_lost("controller"), k.lost("controller")
    row(f"kill -9 source ({link} link)", event_types(k),
        f"controller: `sensor_timeout`, stopped commanding {delay_ms:.0f} ms (wall) after "
        "the last sample",
        f"finalised MCAP, {k.recorded(HALL)} samples, seq contiguous",
        f"{got - k.recorded(HALL)} samples the controller got and the logger did not (the "
        "source's own count died with it); controller's channels 0")




@LINKS
def test_kill_controller_watchdog_takes_the_stage_to_safe_state(tmp_path: Path,
                                                                no_leftovers: str,
                                                                link: str) -> None:
    """Over the unix link the source sees the controller's end close and drops the currents
    at once: safe_state within 5 ms (source clock) of the last command (issue 16). Over the
    zenoh link the launched run keeps the source going long enough for its watchdog:
    safe_state within 50 ms. The error is one line naming the node and the kept logs."""
    p, err, out, killed_ns = _kill_mid_run(tmp_path, no_leftovers, "controller",
                                           f"killctl-{link}", "hold", "--duration", "60",
                                           "--loop-link", link)
    assert p.returncode != 0
    errs = error_lines(err)
    assert len(errs) == 1, err
    assert "node controller was killed by SIGKILL" in errs[0], err
    logs = out.with_name(f"killctl-{link}.logs")
    assert f"node logs: {logs}" in errs[0] and (logs / "source.log").is_file(), err
    k = kept(out)
    assert out.exists() and not k.truncated
    safe = [e for e in k.of(events.Kind.SAFE_STATE, "source") if e["stamp_ns"] > 0]
    assert safe, f"no safe_state event; events: {event_types(k)}"
    # from the last command the source applied, by its own clock (the recording lacks the
    # killed controller's batch in progress: its last commands died with it)
    last_cmd = int(safe[0]["detail"]["last_command_ns"])
    with Recording(k.path) as r:
        assert last_cmd >= int(r.read(ch.key(RIG, ch.CURRENTS))["stamp_ns"][-1])
    delay_ms = (safe[0]["stamp_ns"] - last_cmd) / 1e6
    wall_ms = (k.rx_ns(safe[0]) - killed_ns) / 1e6  # as the logger received it
    if link == "unix":
        assert 0 < delay_ms <= 5, delay_ms
        assert safe[0]["detail"]["reason"] == "controller gone", safe[0]
    else:
        assert 0 < delay_ms <= 50, delay_ms
        assert safe[0]["detail"]["reason"] == "no command"
    assert [e["detail"]["node"] for e in k.of(events.Kind.NODE_LOST)] == ["controller"]
    assert k.of(events.Kind.STOPPED, "source") and k.of(events.Kind.NODE_COUNTS, "source")
    assert k.nothing_lost("source"), k.lost("source")
    assert contiguous(k.hall_seq)
    got = k.received("source")[ch.CURRENTS.suffix]  # commands the source took
    extra = got - k.recorded(ch.CURRENTS.suffix)
    # what the recording lacks died with the controller: its batch in progress (fewer than
    # PUBLISH_BATCH commands, DESIGN.md section 3) and what zenoh had not sent yet (its
    # transmit queue holds batches: 65 commands, 65 ms of the run, in a clean-clone run of
    # 2026-12-20 at lockstep's speed). Only the tail: the recorded ones run on without a gap
    # from the first, and end less than TAIL_MS of the run before the safe state
    with Recording(k.path) as r:
        cur = r.read(ch.key(RIG, ch.CURRENTS))
    assert contiguous(cur["seq"].astype(np.int64))
    tail_ms = (safe[0]["stamp_ns"] - int(cur["stamp_ns"][-1])) / 1e6
    assert 0 <= extra and tail_ms < TAIL_MS, (got, k.recorded(ch.CURRENTS.suffix), tail_ms)
    row(f"kill -9 controller ({link} link)", event_types(k),
        f"source: `safe_state` ({safe[0]['detail']['reason']}) {delay_ms:.1f} ms (source "
        f"clock) after the last command, logged {wall_ms:.0f} ms (wall) after the kill",
        f"finalised MCAP, {k.recorded(HALL)} samples, seq contiguous",
        f"source's channels 0; {extra} command(s) the source took that the logger did not, "
        f"the last {tail_ms:.0f} ms of the run (the controller's batch in progress, < "
        f"{PUBLISH_BATCH}, and zenoh's queue died with it)")


def test_kill_calibrator_mid_run_stops_the_run_safely(tmp_path: Path,
                                                      no_leftovers: str) -> None:
    p, err, out, killed_ns = _kill_mid_run(tmp_path, no_leftovers, "calibrator", "killcal")
    assert p.returncode != 0
    errs = error_lines(err)
    assert len(errs) == 1 and "node calibrator was killed by SIGKILL at " in errs[0], err
    assert " of hold" in errs[0], err
    k = kept(out)
    assert out.exists() and not k.truncated
    assert [e["detail"]["node"] for e in k.of(events.Kind.NODE_LOST)] == ["calibrator"]
    safe = k.of(events.Kind.SAFE_STATE, "source")
    assert safe and safe[0]["detail"]["reason"] == "stopped", event_types(k)
    after_ms = (k.rx_ns(safe[0]) - killed_ns) / 1e6
    assert after_ms < 5000, after_ms
    assert k.nothing_lost("source", "controller"), k.lost()
    # the calibrator had put no event; the launcher counts its node_lost
    assert k.lost()[ch.EVENTS.suffix] == 0, k.lost()
    assert contiguous(k.hall_seq)
    row("kill -9 calibrator", event_types(k),
        f"run stopped, source dropped the currents (`safe_state` stopped) {after_ms:.0f} ms "
        "(wall) after the kill",
        f"finalised MCAP, {k.recorded(HALL)} samples, seq contiguous",
        "0 on every channel of the source and the controller")


def test_kill_logger_loses_at_most_its_flush_window(tmp_path: Path, no_leftovers: str) -> None:
    p, out, endpoint = start(tmp_path, "killlog")
    pid = find_node(no_leftovers, "logger")
    wait_for_data(out, p, 2.5)
    bus = BusEvents(endpoint)
    try:
        time.sleep(0.2)
        os.kill(pid, signal.SIGKILL)
        killed_ns = time.time_ns()
        err = finish(p)
    finally:
        bus.close()
    assert p.returncode != 0
    errs = error_lines(err)
    assert len(errs) == 1 and "node logger was killed by SIGKILL" in errs[0], err
    part = Path(f"{out}.part")
    assert part.exists() and not out.exists()
    k = kept(out)
    assert k.truncated and contiguous(k.hall_seq)
    # at the kill: what the logger had received and not yet written, its flush window
    window_s = (killed_ns - int(k.hall_rx_ns.max())) * 1e-9
    assert window_s <= FLUSH_INTERVAL_S + 0.5, window_s
    rate = (len(k.hall_rx_ns) - 1) / ((k.hall_rx_ns[-1] - k.hall_rx_ns[0]) * 1e-9)
    at_kill = round(window_s * rate)
    # the run's events after the kill are on the bus only
    for t in (events.Kind.NODE_LOST, events.Kind.SAFE_STATE, events.Kind.STOPPED):
        assert t in bus.types(), bus.types()
    counts = [e for _, e in bus.got if e["type"] == events.Kind.NODE_COUNTS and e["node"] == "source"]
    assert counts, bus.types()
    published = counts[-1]["detail"]["published"][HALL]
    total = published - k.recorded(HALL)
    assert at_kill <= total
    seen = ", ".join(dict.fromkeys(
        t for t in bus.types() if t in (events.Kind.NODE_LOST, events.Kind.SAFE_STATE, events.Kind.STOPPED,
                                        events.Kind.NODE_COUNTS)))
    row("kill -9 logger", f"on the bus (the file cannot hold them): {seen}",
        "run stopped, source dropped the currents (`safe_state` stopped)",
        f"`.part` readable up to its last chunk: {k.recorded(HALL)} samples, seq contiguous",
        f"{at_kill} samples at the kill ({window_s:.2f} s of {rate:.0f}/s, flush window "
        f"{FLUSH_INTERVAL_S:g} s); {total} in all, with the run's tail until it stopped")


# ------------------------------------------------------------------------- SIGSTOP


@LINKS
def test_sigstop_controller_200_ms_realtime_safe_state_then_resumed(
        tmp_path: Path, no_leftovers: str, link: str) -> None:
    """Realtime (lockstep would just wait for the command: the stage would not notice): the
    watchdog drops the currents 20 ms after the last command, the controller comes back,
    catches up on the samples it missed, and the source is driven again; over either link."""
    p, out, _ = start(tmp_path, f"stopctl-{link}", "hold", "--duration", "6", "--mode",
                      "realtime", "--loop-link", link)
    pid = find_node(no_leftovers, "controller")
    wait_for_data(out, p, 1.0)
    stop_ns = time.time_ns()
    os.kill(pid, signal.SIGSTOP)
    time.sleep(0.2)
    os.kill(pid, signal.SIGCONT)
    cont_ns = time.time_ns()
    err = finish(p, timeout=60)
    assert p.returncode == 0, err
    k = kept(out)
    assert out.exists() and not k.truncated
    early = [e for e in k.of(events.Kind.FAULT, "controller") if k.rx_ns(e) < stop_ns]
    if early:
        # The loop did not hold 1 kHz on this machine (a VM whose own sleeps overshoot by
        # milliseconds): the controller faulted before the stop. What such a run must keep is
        # checked; the SIGSTOP, which found a controller already silent, cannot be.
        f = early[0]
        after = [e for e in k.of(events.Kind.SAFE_STATE, "source")
                 if e["stamp_ns"] >= f["stamp_ns"]]
        assert after, f"no safe_state after the controller's fault: {event_types(k)}"
        gap_ms = (after[0]["stamp_ns"] - after[0]["detail"]["last_command_ns"]) / 1e6
        assert 0 < gap_ms <= 25, gap_ms
        assert k.nothing_lost("source", "controller", "calibrator"), k.lost()
        end = k.of(events.Kind.RUN_END)[0]["detail"]
        pytest.skip(
            f"realtime did not hold 1 kHz here: the controller faulted "
            f"{f['stamp_ns'] / 1e6:.0f} ms into the run, before the SIGSTOP "
            f"({f['detail'].get('reason')}; {end['misses']} of {end['samples']} deadlines "
            f"missed); its safe state {gap_ms:.1f} ms after the last command was checked, the "
            "SIGSTOP's could not be")
    # The first exchange (the routes set up) ends on its answer, though in realtime it
    # comes after the period: sample 0 goes to the log ~10 ms after experiment_start, not
    # after the source's LOCKSTEP_TIMEOUT_MS (5 s each realtime run until 2026-12-20)
    start_rx = k.rx_ns(k.of(events.Kind.EXPERIMENT_START)[0])
    first_s = (int(k.hall_rx_ns[k.hall_seq == 0][0]) - start_rx) * 1e-9
    assert first_s < LOCKSTEP_TIMEOUT_MS * 1e-3 / 5, first_s
    safe = [e for e in k.of(events.Kind.SAFE_STATE, "source") if k.rx_ns(e) > stop_ns]
    assert safe, f"no safe_state after the SIGSTOP: {event_types(k)}"
    s = safe[0]
    delay_ms = (s["stamp_ns"] - s["detail"]["last_command_ns"]) / 1e6
    assert 0 < delay_ms <= 25, delay_ms
    resumed = [e for e in k.of("resumed", "source") if e["stamp_ns"] > s["stamp_ns"]]
    assert resumed, event_types(k)
    back_ms = (k.rx_ns(resumed[0]) - cont_ns) / 1e6
    before = [e for e in k.of(events.Kind.SAFE_STATE) if k.rx_ns(e) < stop_ns]
    end = k.of(events.Kind.RUN_END)[0]["detail"]
    assert k.nothing_lost("source", "controller", "calibrator"), k.lost()
    assert k.lost()[ch.EVENTS.suffix] == 0, k.lost()
    row(f"SIGSTOP controller 200 ms, SIGCONT (realtime, {link} link)", event_types(k),
        f"source watchdog: `safe_state` {delay_ms:.1f} ms after the last command; `resumed` "
        f"{back_ms:.0f} ms (wall) after SIGCONT"
        + (f" ({len(before)} safe state(s) before the stop: realtime on this VM)"
           if before else ""),
        f"finalised MCAP, {k.recorded(HALL)} samples; {end['misses']} deadline misses in the "
        "run",
        "0 on every channel")


# ----------------------------------------------------------------------------- router


def _router(endpoint: str) -> subprocess.Popen[str]:
    r = subprocess.Popen([POSITIONER, "router", "--listen", endpoint], stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert r.stdout is not None
    line = r.stdout.readline()
    assert "listening on" in line, line
    return r


def test_router_killed_and_restarted_the_run_holds_and_goes_on(tmp_path: Path,
                                                                no_leftovers: str) -> None:
    """The run's nodes on a router of their own (``--connect``), which is killed (-9) and
    started again 0.5 s later on the same endpoint. The loop goes on over its direct link,
    lockstep holds while the router is away, zenoh reconnects by itself, the run finishes."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _router(endpoint)
    try:
        # long enough that every session is back before the end (zenoh retries after 1 s,
        # then 2 s more; the launcher's warning comes when its own is back)
        p, out, _ = start(tmp_path, "router", "hold", "--duration", "12", connect=endpoint)
        find_node(no_leftovers, "source")
        wait_for_data(out, p, 1.0)
        router.kill()
        router.wait()
        killed_ns = time.time_ns()
        time.sleep(0.5)
        router = _router(endpoint)
        err = finish(p, timeout=60)
    finally:
        router.terminate()
        router.wait(10)
    assert p.returncode == 0, err
    text = " ".join(err.split())
    assert f"warning: the router at {endpoint} was away for " in text, err
    k = kept(out)
    assert out.exists() and not k.truncated
    outage = k.of(events.Kind.ROUTER_OUTAGE, "logger")
    assert outage, event_types(k)
    down_ms = outage[0]["detail"]["down_ms"]
    assert 400 <= down_ms <= 8000, down_ms  # zenoh retries after 1 s, then 2 s more
    assert not k.of(events.Kind.SAFE_STATE) and not k.of(events.Kind.SENSOR_TIMEOUT), event_types(k)
    end = k.of(events.Kind.RUN_END)[0]["detail"]
    assert end["misses"] == 0, end
    lost = k.lost("source")[HALL]
    missing = k.stats[HALL]["missing"]
    assert lost == missing and 0 <= lost <= 300, (lost, missing)  # in flight at the kill
    assert k.lost()[ch.EVENTS.suffix] == 0, k.lost()
    assert k.published("controller")[ch.CURRENTS.suffix] == end["samples"]
    back_ms = (k.rx_ns(outage[0]) - killed_ns) / 1e6
    row("router killed (-9), restarted 0.5 s later", event_types(k),
        "the loop ran on over its direct link, lockstep held while the router was away: 0 "
        "misses, no safe state needed",
        f"finalised MCAP, {k.recorded(HALL)} of {end['samples']} samples; the logger was "
        f"without a router {down_ms} ms, recording again {back_ms:.0f} ms after the kill",
        f"{lost} samples of sensors/hall ({k.stats[HALL]['gaps']} seq gap: in flight at the "
        f"kill); the same on every 1 kHz channel ({summary_lost(k)})")


# ---------------------------------------------------------------------------- disk full


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 1 MiB tmpfs (root may mount one; elsewhere the case is skipped)."""
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs for the full-disk case needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m,mode=0700", "tmpfs", str(mnt)],
                       capture_output=True, text=True, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True, check=False).returncode:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True, check=False)


def test_disk_full_the_logger_stops_in_one_line_the_part_stays_readable(
        tmp_path: Path, small_disk: Path, no_leftovers: str) -> None:
    out = small_disk / "full.mcap"
    p, _, endpoint = start(tmp_path, "full", out=out)
    find_node(no_leftovers, "logger")
    part = Path(f"{out}.part")
    deadline = time.monotonic() + 25
    while not part.exists():
        assert time.monotonic() < deadline and p.poll() is None, "no recording started"
        time.sleep(0.05)
    bus = BusEvents(endpoint)
    try:
        err = finish(p)
    finally:
        bus.close()
    assert p.returncode != 0
    errs = error_lines(err)
    assert len(errs) == 1, err
    assert "node logger exited with code 2 at " in errs[0], err
    assert f"positioner: error: logger: cannot write {part}: No space left on device" \
        in errs[0], err
    assert "Traceback" not in err
    # the node logs could not go beside the recording on the full disk: they stay in the
    # run's scratch directory, which the error names, and with them the chunk the disk
    # refused, as a recording of its own that the error names too
    logs = Path(errs[0].split("(node logs: ", 1)[1].split(")", 1)[0])
    assert (logs / "logger.log").is_file(), errs[0]
    assert "Traceback" not in (logs / "logger.log").read_text()
    rescued = Path(errs[0].split(" messages after it are in ", 1)[1].split(" ", 1)[0])
    assert rescued.parent == logs and rescued.name == "full.rescued.mcap", errs[0]
    k, rest = kept(out), kept(rescued)
    if logs.parent != small_disk:  # (removed here, as a user would once they have it)
        shutil.rmtree(logs)
    assert k.truncated and contiguous(k.hall_seq) and not rest.truncated
    fault = [e for _, e in bus.got if e["type"] == events.Kind.FAULT and e["node"] == "logger"]
    assert fault and "No space left on device" in fault[0]["detail"]["reason"], bus.types()
    received = fault[0]["detail"]["received"][HALL]
    # by design, not by timing: every hall sample the logger had received is in one of the
    # two files, once and in order (the part up to its last whole chunk, the rescued the rest)
    both = np.concatenate([k.hall_seq, rest.hall_seq])
    np.testing.assert_array_equal(both, np.arange(received))
    at_fault = received - k.recorded(HALL)
    rate = (len(k.hall_rx_ns) - 1) / ((k.hall_rx_ns[-1] - k.hall_rx_ns[0]) * 1e-9)
    for t in (events.Kind.NODE_LOST, events.Kind.SAFE_STATE, events.Kind.STOPPED):
        assert t in bus.types(), bus.types()
    seen = ", ".join(dict.fromkeys(
        t if t != events.Kind.FAULT else "fault(logger: no space left on device)"
        for t in bus.types() if t in (events.Kind.FAULT, events.Kind.NODE_LOST, events.Kind.SAFE_STATE,
                                      events.Kind.STOPPED)))
    row("logger's disk full (1 MiB tmpfs)", f"on the bus: {seen}",
        "run stopped, source dropped the currents (`safe_state` stopped)",
        f"`.part` readable up to its last complete chunk: {k.recorded(HALL)} samples, seq "
        "contiguous; one error line naming the file and the rescued chunk",
        f"none of what the logger had received: the {at_fault} samples the disk refused "
        f"({at_fault / rate:.2f} s at {rate:.0f}/s) are in the rescued recording; then the "
        "run's tail")


# --------------------------------------------------------------------- stalled subscriber

_STALLED = textwrap.dedent("""
    import sys, time, zenoh
    from positioner.bus.zenoh_config import zenoh_config
    s = zenoh.open(zenoh_config("client", [sys.argv[1]]))
    # a FIFO of 8 that nobody reads: zenoh's receive thread in this process blocks on it
    sub = s.declare_subscriber("positioner/**", zenoh.handlers.FifoChannel(8))
    print("subscribed", flush=True)
    time.sleep(120)
""")


@pytest.mark.parametrize("router", ["run's", "standalone"])
def test_stalled_subscriber_does_not_stall_the_run(tmp_path: Path, no_leftovers: str,
                                                   router: str) -> None:
    """A subscriber that never reads, on the run's own router or on a standalone `positioner
    router` the run connects to: either router sends the rig's nodes (their zids) every sample
    with BLOCK and everyone else DROP, so nothing waits for it. (Before: the run's router
    blocked on it, the logger starved after ~4 s and the run ended in 'did not finish' errors
    with half the samples; the standalone router did so until 2026-12-19.)"""
    standalone = None
    # a message per sample: the most a reader can fall behind by (batches fill its queue
    # 20 times more slowly)
    batch = ("--publish-batch", "1")
    if router == "standalone":
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        standalone = subprocess.Popen([POSITIONER, "router", "--listen", endpoint],
                                      stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True)
        assert standalone.stdout is not None
        assert "listening on" in standalone.stdout.readline()
    try:
        p, out, endpoint = start(tmp_path, "stalled", "hold", "--duration", "6", *batch,
                                 connect=endpoint if standalone else None)
        find_node(no_leftovers, "source")
        wait_for_data(out, p, 0.3)
        stalled = subprocess.Popen([sys.executable, "-c", _STALLED, endpoint],
                                   stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
        try:
            assert stalled.stdout is not None
            assert stalled.stdout.readline().strip() == "subscribed"
            t0 = time.monotonic()
            err = finish(p, timeout=60)
            wall = time.monotonic() - t0
        finally:
            stalled.kill()
            stalled.wait()
    finally:
        if standalone is not None:
            standalone.terminate()
            standalone.communicate(timeout=20)
    assert p.returncode == 0, err
    k = kept(out)
    assert out.exists() and not k.truncated
    end = k.of(events.Kind.RUN_END)[0]["detail"]
    assert end["misses"] == 0 and not k.of(events.Kind.SAFE_STATE), event_types(k)
    assert k.nothing_lost("source", "controller", "calibrator"), k.lost()
    assert k.lost()[ch.EVENTS.suffix] == 0, k.lost()
    speed = " ".join(err.split()).split("real time", 1)[0].rsplit(": ", 1)[-1].strip()
    row(f"a subscriber that never reads, on the {router} router", event_types(k) or "none",
        "run finished under control: 0 misses, no safe state needed",
        f"finalised MCAP, all {k.recorded(HALL)} samples (the run at {speed} real time, "
        f"{wall:.1f} s wall after the subscriber came)",
        "0 on every channel")


# ----------------------------------------------------------- calibrator during a scan


def test_calibrator_dies_during_a_calibration_scan(tmp_path: Path, no_leftovers: str) -> None:
    p, err, out, _ = _kill_mid_run(tmp_path, no_leftovers, "calibrator", "scan",
                                   "calibration-scan", "--duration", "30", data_s=1.5,
                                   cwd=tmp_path)
    assert p.returncode != 0
    errs = error_lines(err)
    assert len(errs) == 1, err
    assert "node calibrator was killed by SIGKILL at " in errs[0], err
    assert " of calibration-scan" in errs[0], err
    k = kept(out)
    assert out.exists() and not k.truncated
    lost = k.of(events.Kind.NODE_LOST)
    assert [e["detail"]["node"] for e in lost] == ["calibrator"], event_types(k)
    assert lost[0]["detail"]["experiment"] == "calibration-scan"
    assert not k.of(events.Kind.CALIBRATION_FITTED)
    assert not (tmp_path / "calibrations").exists() or \
        not any((tmp_path / "calibrations").iterdir()), "a record was written"
    safe = k.of(events.Kind.SAFE_STATE, "source")
    assert safe and safe[0]["detail"]["reason"] == "stopped", event_types(k)
    assert k.nothing_lost("source", "controller"), k.lost()
    row("calibrator killed (-9) during the calibration scan", event_types(k),
        "run stopped mid-scan, source dropped the currents (`safe_state` stopped)",
        f"finalised MCAP, {k.recorded(HALL)} samples of the scan; no record fitted or "
        "written, the run fails in one line naming the scan",
        "0 on every channel of the source and the controller")
