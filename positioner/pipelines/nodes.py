"""The node processes: thin shells that move bytes between the bus and the node logic.

Each shell declares its liveliness token ``positioner/<rig>/nodes/<name>``, stops on SIGTERM
or SIGINT, and exits by itself when the launcher's token disappears (the launcher went
away) or its parent process changes. The logic it runs lives in ``source``,
``control_node`` and ``logger`` and is tested without a bus.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from positioner.calibration.record import from_record, load_record, nominal_record_params, \
    to_record
from positioner.control.controller import ControllerConfig
from positioner.datasets import channels as ch
from positioner.datasets.codec import decode_json, encode_json
from positioner.stage.params import NOMINAL

from . import events
from .bus import LIVELINESS_DELETE, LIVELINESS_PUT, Bus, BusError
from .control_node import ControllerLogic
from .logger import LoggerLogic
from .schedule import Schedule, load_run
from .source import SimSource, SourceConfig

Out = list[tuple[ch.Channel, bytes]]
MODES = ("lockstep", "realtime")


class Stop:
    """Set by SIGTERM/SIGINT; the loops look at it between samples."""

    def __init__(self) -> None:
        self.flag = False
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._set)

    def _set(self, signum: int, frame: Any) -> None:
        self.flag = True


class Outbox:
    """One publisher per channel, declared up front (a declaration costs a round trip to the
    router, which the first samples of a realtime run cannot afford) or on first use."""

    def __init__(self, bus: Bus, channels: Iterable[ch.Channel] = ()) -> None:
        self.bus = bus
        self.pubs: dict[str, Any] = {c.suffix: bus.publisher(c) for c in channels}

    def put(self, out: Out) -> None:
        for channel, payload in out:
            p = self.pubs.get(channel.suffix)
            if p is None:
                p = self.pubs[channel.suffix] = self.bus.publisher(channel)
            p.put(payload)


class Supervision:
    """Follows the other nodes' liveliness tokens, and notices that the launcher went away
    (its token left, or this process was orphaned)."""

    def __init__(self, bus: Bus, parent: str | None) -> None:
        self.parent = parent
        self.ppid = os.getppid()
        self.watch = bus.watch_nodes()
        self.alive: set[str] = set()
        self.left: set[str] = set()
        self.next_check = 0.0
        self._lost = False

    def poll(self) -> None:
        for m in self.watch.drain():
            node = m.key.rsplit("/", 1)[-1]
            if m.encoding == LIVELINESS_PUT:
                self.alive.add(node)
                self.left.discard(node)
            elif m.encoding == LIVELINESS_DELETE:
                self.alive.discard(node)
                self.left.add(node)
                if node == self.parent:
                    self._lost = True

    def gone(self, node: str) -> bool:
        """Whether a node that was seen has left (checked at most every 10 ms)."""
        self._tick(0.01)
        return node in self.left

    def lost(self) -> bool:
        self._tick(0.1)
        return self._lost

    def _tick(self, every: float) -> None:
        now = time.monotonic()
        if now < self.next_check:
            return
        self.next_check = now + every
        if os.getppid() != self.ppid:
            self._lost = True
        self.poll()


def wait_for_nodes(bus: Bus, names: Iterable[str], timeout_s: float) -> None:
    want = set(names)
    if not want:
        return
    watch = bus.watch_nodes()
    seen: set[str] = set()
    deadline = time.monotonic() + timeout_s
    try:
        while not want <= seen:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BusError(f"nodes {', '.join(sorted(want - seen))} did not come up "
                               f"within {timeout_s:g} s")
            m = watch.recv(timeout=min(left, 0.1))
            if m is not None and m.encoding == LIVELINESS_PUT:
                seen.add(m.key.rsplit("/", 1)[-1])
    finally:
        watch.close()


@dataclass(frozen=True)
class SourceOptions:
    target: str = "paper"
    duration_s: float | None = None
    seed: int = 0
    truth: bool = True
    mode: str = "lockstep"
    watchdog_ms: float = 20.0
    # lockstep waits this long for a command before counting a miss; it does not wait at
    # all once the controller's liveliness token has gone
    lockstep_timeout_ms: float = 500.0
    wait_for: tuple[str, ...] = ()
    parent: str | None = None


def run_source(bus: Bus, opt: SourceOptions) -> dict[str, Any]:
    """The source node's loop. Returns the loop-timing summary."""
    if opt.mode not in MODES:
        raise ValueError(f"--mode {opt.mode!r}: choose lockstep or realtime")
    stop = Stop()
    _, exps = load_run(opt.target, opt.duration_s)
    rig = NOMINAL
    period = int(round(rig.sample_period_s * 1e9))
    schedule = Schedule(exps, period)
    src = SimSource(rig, SourceConfig(seed=opt.seed, truth=opt.truth,
                                      watchdog_ns=int(opt.watchdog_ms * 1e6)),
                    np.asarray(exps[0].start))
    box = Outbox(bus, (ch.HALL, ch.LASER, ch.TRUTH, ch.EVENTS, ch.LOOP))
    realtime = opt.mode == "realtime"
    # the wait for a command blocks (a timed receive polls, which costs tens of microseconds
    # a sample and takes the CPU from the controller) and a timer wakes it at the deadline
    cmds = bus.subscribe("command/*", capacity=1024)
    alarm = _Alarm(bus.publisher(ch.COMMAND_WAKE))  # wakes the blocking wait at its deadline
    token = bus.token("source")
    sup = Supervision(bus, opt.parent)
    wait_for_nodes(bus, opt.wait_for, 30.0)
    wait_ns = (period - 50_000) if realtime else int(opt.lockstep_timeout_ms * 1e6)
    wall0 = time.monotonic_ns()
    t_pub = wall0
    first = True
    try:
        for slot in schedule.slots:
            box.put(src.begin(slot))
            for _ in range(slot.samples):
                if stop.flag or sup.lost():
                    raise KeyboardInterrupt
                if realtime and not first:
                    _sleep_until(wall0 + src.sim.t_ns)
                t_prev, t_pub = t_pub, time.monotonic_ns()
                box.put(src.sample())
                wait = wait_ns
                if first:  # the first exchange sets up the routes: wait for it, then pace
                    wait, first = int(opt.lockstep_timeout_ms * 1e6), False
                deadline = t_pub + (0 if sup.gone("controller") else wait)
                ticket = alarm.set(min(deadline, t_pub + _CHECK_NS))
                while not src.answered:
                    if time.monotonic_ns() >= deadline:
                        break
                    m = cmds.recv(None)
                    if m is None or m.key.endswith("/wake"):
                        if not alarm.rang(ticket):
                            continue  # a wake-up left over from an earlier wait
                        now = time.monotonic_ns()
                        if now >= deadline or sup.gone("controller"):
                            break  # a miss; with the controller gone, no waiting at all
                        ticket = alarm.set(min(deadline, now + _CHECK_NS))
                        continue
                    if not m.key.endswith("/currents"):
                        continue
                    lat = None
                    if realtime:  # measured from the sample the command answers
                        answered = int.from_bytes(m.payload[10:18], "little")
                        lat = time.monotonic_ns() - (t_pub if answered == src.k else t_prev)
                    box.put(src.command(m.payload, lat))
                if src.k == 0:
                    wall0 = time.monotonic_ns() - src.sim.t_ns  # the clock starts now
                box.put(src.advance())
            box.put(src.end(slot))
        fin = src.finish()
        box.put(fin)
        return decode_json(fin[0][1])["detail"]
    except KeyboardInterrupt:
        box.put([(ch.EVENTS, events.event(src.sim.t_ns, "source", "stopped", {}))])
        return {}
    finally:
        alarm.close()
        token.close()


_CHECK_NS = 20_000_000  # a long (lockstep) wait looks at the controller's token this often


class _Alarm(threading.Thread):
    """Wakes the source's blocking receive at a deadline: ``set`` arms it and returns a ticket,
    ``rang(ticket)`` tells whether that arming has fired."""

    def __init__(self, pub: Any) -> None:
        super().__init__(daemon=True, name="source-alarm")
        self.pub = pub
        self.cv = threading.Condition()
        self.deadline_ns = 0
        self.ticket = 0
        self.rung = 0
        self.closed = False
        self.start()

    def set(self, deadline_ns: int) -> int:
        with self.cv:
            self.ticket += 1
            self.deadline_ns = deadline_ns
            self.cv.notify()
            return self.ticket

    def rang(self, ticket: int) -> bool:
        return self.rung >= ticket

    def close(self) -> None:
        with self.cv:
            self.closed = True
            self.cv.notify()

    def run(self) -> None:
        while True:
            with self.cv:
                while not self.closed and self.rung >= self.ticket:
                    self.cv.wait(0.1)
                if self.closed:
                    return
                deadline, ticket = self.deadline_ns, self.ticket
            left = deadline - time.monotonic_ns()
            if left > 0:
                time.sleep(left * 1e-9)
            with self.cv:
                if self.ticket != ticket:  # re-armed meanwhile
                    continue
                self.rung = ticket
            self.pub.put(b"{}")


def _sleep_until(t_ns: int) -> None:
    """Sleep to a wall-clock tick; the last ~150 us are spun for a punctual sample."""
    while True:
        left = t_ns - time.monotonic_ns()
        if left <= 0:
            return
        if left > 300_000:
            time.sleep((left - 150_000) * 1e-9)


@dataclass(frozen=True)
class ControllerOptions:
    target: str = "paper"
    duration_s: float | None = None
    decoder: str = "quadrature"
    calibration: Path | None = None
    sensor_timeout_ms: float = 200.0
    parent: str | None = None
    tilt_gain: float = 1.0


def load_calibration(bus: Bus, rig: str, path: Path | None) -> tuple[Any, str]:
    if path is not None:
        return load_record(path, rig), f"file {path}"
    got = bus.query(ch.CALIBRATION, timeout=2.0)
    if got is not None:
        return from_record(decode_json(got), rig, where="calibration from the bus"), "bus"
    return nominal_record_params(NOMINAL), "nominal (no calibrator answered)"


def run_controller(bus: Bus, opt: ControllerOptions) -> dict[str, Any]:
    stop = Stop()
    _, exps = load_run(opt.target, opt.duration_s)
    rig = NOMINAL
    schedule = Schedule(exps, int(round(rig.sample_period_s * 1e9)))
    calibration, where = load_calibration(bus, bus.rig, opt.calibration)
    config = ControllerConfig(decoder=opt.decoder, tilt_gain=opt.tilt_gain)
    box = Outbox(bus, (ch.CURRENTS, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH, ch.EVENTS))
    sensors = bus.subscribe("sensors/*", capacity=4096)
    evs = bus.subscribe(ch.EVENTS, capacity=1024)
    # Ready before the token says so: the first experiment's logic is built and the code
    # path warmed on a throwaway instance, so sample 0 is answered in time (realtime).
    slot = schedule.slots[0]
    logic: ControllerLogic | None = ControllerLogic.for_slot(rig, calibration, slot, config)
    _warm_up(rig, calibration, slot, config)
    token = bus.token("controller")
    sup = Supervision(bus, opt.parent)
    box.put([(ch.EVENTS, events.event(0, "controller", "calibration_loaded",
                                      {"from": where, "source": calibration.source}))])
    watch = _ControllerWatch(bus, evs, sup, stop, opt.sensor_timeout_ms * 1e-3)
    watch.start()
    try:
        while not watch.done:
            # blocking receive: zenoh wakes this thread the moment a sample lands (a timed
            # receive polls, which costs tens of microseconds a hop); the watch thread wakes
            # it with a WAKE message when the run ends or the node must stop
            m = sensors.recv(None)
            if m is None or m.key.endswith("/wake"):
                continue
            # Every sample, in order: the loops are discrete filters at 1 kHz, and a skipped
            # sample would change their dynamics. Answers that come too late are ignored by
            # the source (the D/A keeps the last one that arrived in time).
            for x in (m, *sensors.drain()):
                if x.key.endswith("/wake"):
                    continue
                stamp = int.from_bytes(x.payload[1:9], "little", signed=True)
                s = schedule.slot_at(stamp)
                if s is not slot:
                    slot = s
                    logic = ControllerLogic.for_slot(rig, calibration, s, config)
                assert logic is not None
                box.put(logic.on_sensor(x.key, x.payload))
            watch.fed(logic.last_stamp_ns if logic else 0)
        return {"commands": logic.commands if logic else 0,
                "faults": logic.faults if logic else 0}
    finally:
        watch.done = True
        token.close()


class _ControllerWatch(threading.Thread):
    """Beside the controller's blocking receive: ends the loop on run_end, on SIGTERM or when
    the launcher goes away, and raises ``sensor_timeout`` once when samples stop (the
    controller then has nothing to answer, so it stops commanding)."""

    def __init__(self, bus: Bus, evs: Any, sup: Supervision, stop: Stop,
                 timeout_s: float) -> None:
        super().__init__(daemon=True, name="controller-watch")
        self.bus, self.evs, self.sup, self.stop_ = bus, evs, sup, stop
        self.timeout_s = timeout_s
        self.done = False
        self.last_rx = time.monotonic()
        self.last_stamp = 0
        self.wake = bus.publisher(ch.WAKE)
        self.events = bus.publisher(ch.EVENTS)

    def fed(self, stamp_ns: int) -> None:
        self.last_rx = time.monotonic()
        self.last_stamp = stamp_ns

    def run(self) -> None:
        timed_out = False
        while not self.done:
            time.sleep(0.02)
            if self.stop_.flag or self.sup.lost() or \
                    any(_is_event(e, events.RUN_END) for e in self.evs.drain()):
                self.done = True
                self.wake.put(b"{}")
                return
            quiet = time.monotonic() - self.last_rx > self.timeout_s
            if quiet and not timed_out and self.last_stamp:
                timed_out = True
                self.events.put(events.event(self.last_stamp, "controller",
                                             events.SENSOR_TIMEOUT,
                                             {"after_ms": self.timeout_s * 1e3}))
            elif not quiet:
                timed_out = False


def _warm_up(rig: Any, calibration: Any, slot: Any, config: ControllerConfig) -> None:
    """Run a throwaway controller on a few simulated samples (first-call costs, caches)."""
    src = SimSource(rig, SourceConfig(seed=1), np.asarray(slot.experiment.start))
    logic = ControllerLogic.for_slot(rig, calibration, slot, config)
    for _ in range(20):
        out = src.sample()
        for c, payload in logic.on_hall(out[0][1]) + logic.on_laser(out[1][1]):
            if c is ch.CURRENTS:
                src.command(payload)
        src.advance()


def _seq(payload: bytes) -> int:
    """seq of a fixed-layout sample payload (field 2, fixed64, after the stamp)."""
    return int.from_bytes(payload[10:18], "little")


def _is_event(m: Any, kind: str) -> bool:
    try:
        return decode_json(m.payload).get("type") == kind
    except ValueError:
        return False


@dataclass(frozen=True)
class LoggerOptions:
    out: Path
    epoch_ns: int = 0
    metadata: dict[str, dict[str, str]] | None = None
    flush_interval_s: float = 1.0
    quiet_s: float = 0.3  # after run_end: close once nothing arrived for this long
    parent: str | None = None


def run_logger(bus: Bus, opt: LoggerOptions) -> dict[str, Any]:
    stop = Stop()
    sub = bus.subscribe("**", capacity=1 << 16)
    logic = LoggerLogic(opt.out, opt.epoch_ns or time.time_ns(), opt.metadata or {},
                        opt.flush_interval_s)
    token = bus.token("logger")
    sup = Supervision(bus, opt.parent)
    ended_at: float | None = None
    try:
        while True:
            m = sub.recv(timeout=0.05)
            now = time.monotonic()
            if m is not None:
                for x in (m, *sub.drain()):  # take what is queued in one go
                    logic.on_message(x.key, x.payload)
                    if x.key.endswith("/events") and _is_event(x, events.RUN_END):
                        ended_at = now
                continue
            logic.tick()
            quiet_since = ended_at if ended_at is not None else None
            if quiet_since is not None and now - quiet_since > opt.quiet_s:
                break
            if stop.flag or sup.lost():
                for m in sub.drain():  # what already arrived still goes in
                    logic.on_message(m.key, m.payload)
                break
    finally:
        token.close()
        stats = logic.close()
    return stats


@dataclass(frozen=True)
class CalibratorOptions:
    calibration: Path | None = None
    parent: str | None = None


def run_calibrator(bus: Bus, opt: CalibratorOptions) -> None:
    """Serves the current calibration record (put on start and whenever a node joins, and
    answered as a queryable). Fitting from recordings is the calibration issue's work."""
    stop = Stop()
    params = load_record(opt.calibration, bus.rig) if opt.calibration else \
        nominal_record_params(NOMINAL)
    record = encode_json(to_record(params, bus.rig) | {"stamp_ns": 0})
    serving = bus.serve(ch.CALIBRATION, lambda: record)
    pub = bus.publisher(ch.CALIBRATION)
    watch = bus.watch_nodes()
    token = bus.token("calibrator")
    sup = Supervision(bus, opt.parent)
    pub.put(record)
    try:
        while not stop.flag and not sup.lost():
            m = watch.recv(timeout=0.1)
            if m is not None and m.encoding == LIVELINESS_PUT and m.key.endswith("/logger"):
                pub.put(record)  # so that every recording holds the record in use
    finally:
        token.close()
        serving.close()


def metadata_from_file(path: Path | None) -> dict[str, dict[str, str]]:
    if path is None:
        return {}
    data = json.loads(Path(path).read_text())
    return {str(k): {str(a): str(b) for a, b in v.items()} for k, v in data.items()}
