"""The node processes: thin shells that move bytes between the bus and the node logic.

Each shell declares its liveliness token ``positioner/<rig>/nodes/<name>``, stops on SIGTERM
or SIGINT, and exits by itself when the launcher's token disappears (the launcher went
away), its parent process changes, or its router stays away too long (a router that comes
back is rejoined: zenoh reconnects by itself). At its end each publishing node says what it
published and received per channel (``events.node_counts``; the source in ``run_end``). The
logic it runs lives in ``source``, ``control_node`` and ``logger`` and is tested without a bus.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from positioner.calibration.record import (
    CalibrationRecord,
    datasheet_record,
    from_dict,
    load_record,
)
from positioner.control.controller import ControllerConfig
from positioner.datasets import channels as ch
from positioner.datasets.codec import decode_json
from positioner.datasets.segments import CALIBRATION_FIGURE
from positioner.stage.build import built_rig
from positioner.stage.params import NOMINAL

from . import events
from . import realtime as rt
from .bus import LIVELINESS_DELETE, LIVELINESS_PUT, Bus, BusError
from .calibrator import CalibratorLogic
from .config import RunConfig
from .control_node import ControllerLogic
from .logger import LoggerLogic
from .schedule import Schedule, is_scan
from .security import Credentials, is_local
from .source import SimSource, SourceConfig, warm_source

Out = list[tuple[ch.Channel, bytes]]


class Stop:
    """Set by SIGTERM/SIGINT; the loops look at it between samples."""

    def __init__(self) -> None:
        self.flag = False
        self.reason = ""
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._set)

    def _set(self, signum: int, frame: Any) -> None:
        self.flag = True
        self.reason = f"stopped by {signal.Signals(signum).name}"


class Outbox:
    """One publisher per channel, declared up front (a declaration costs a round trip to the
    router, which the first samples of a realtime run cannot afford) or on first use."""

    def __init__(self, bus: Bus, channels: Iterable[ch.Channel] = ()) -> None:
        self.bus = bus
        self.pubs: dict[str, Any] = {c.suffix: bus.publisher(c) for c in channels}
        self.counts = events.Counts()  # what this node put on the router, per channel

    def put(self, out: Out) -> None:
        for channel, payload in out:
            p = self.pubs.get(channel.suffix)
            if p is None:
                p = self.pubs[channel.suffix] = self.bus.publisher(channel)
            p.put(payload)
            self.counts.add(channel.suffix)


def realtime_setup(priority: int) -> str:
    """``realtime.setup`` on the loop CPU, where this machine has one to spare."""
    return rt.setup(priority, rt.LOOP_CPU if (os.cpu_count() or 1) > 1 else 0)


class LoopLink:
    """The loop's two channels (samples to the controller, commands back to the source).

    With an endpoint they go over a direct zenoh link between the two (DESIGN.md section 4: a
    peer session, over a unix socket where both run on one host), and the router still gets
    them for the logger and monitors from a second put on the node's router session. Without
    one they go through the router. ``put`` sends what of a node's output belongs on the loop
    (its ``channels``); ``inbox`` receives the other node's.

    The link follows the router's rules (DESIGN.md section 8): loopback or a unix socket, or
    else credentials: the listener then admits only the user the nodes logged in as.

    ``counts``: the node's count of what it put on the router, which this adds to when the
    loop goes through the router."""

    def __init__(self, bus: Bus, endpoint: str | None, channels: tuple[ch.Channel, ...],
                 inbox: str, *, connect: bool, credentials: Credentials | None = None,
                 counts: events.Counts | None = None) -> None:
        from .zenoh_bus import ZenohBus

        self.direct = endpoint is not None
        self._counts = None if self.direct else counts
        self.bus: Bus = bus
        self._secrets: Path | None = None
        if endpoint is not None:
            overrides: dict[str, Any] = {}
            if not is_local(endpoint):
                if credentials is None:
                    raise BusError(f"the direct loop link on {endpoint} is beyond loopback: it "
                                   "needs credentials (--user/--password-file)")
                overrides = credentials.overrides()
                if not connect:
                    self._secrets = Path(tempfile.mkdtemp(prefix="positioner-loop-"))
                    users = self._secrets / "users.txt"
                    users.write_text(f"{credentials.user}:{credentials.password}\n")
                    users.chmod(0o600)
                    overrides["transport/auth/usrpwd/dictionary_file"] = str(users)
            self.bus = ZenohBus(bus.rig, mode="peer", connect=[endpoint] if connect else [],
                                listen=[] if connect else [endpoint],
                                config_overrides=overrides)
        self._suffixes = {c.suffix for c in channels}
        self._pubs = {c.suffix: self.bus.publisher(c) for c in channels}
        self.inbox = self.bus.subscribe(inbox, capacity=4096)

    def put(self, out: Out) -> None:
        for channel, payload in out:
            if channel.suffix in self._suffixes:
                self._pubs[channel.suffix].put(payload)
                if self._counts is not None:
                    self._counts.add(channel.suffix)

    def close(self) -> None:
        if self.direct:
            self.bus.close()
        if self._secrets is not None:
            shutil.rmtree(self._secrets, ignore_errors=True)


# A client that loses its router loses every other node's token with it, although the nodes
# run on (the loop on its direct link): tokens count only while the router is there.
ROUTER_WAIT_S = 10.0  # without a router this long a node gives up (nothing is recorded)
GONE_CONFIRM_S = 0.05  # a token that left counts once the router has been there this long
PARENT_GRACE_S = 0.5  # after the router came back, the parent's token has this long to return


class Supervision:
    """Follows the other nodes' liveliness tokens and the router, and notices that the
    launcher went away (its token left, or this process was orphaned) or that the router
    stayed away longer than ``ROUTER_WAIT_S``; ``reason`` says which."""

    def __init__(self, bus: Bus, parent: str | None) -> None:
        self.bus = bus
        self.parent = parent
        self.ppid = os.getppid()
        self.watch = bus.watch_nodes()
        self.alive: set[str] = set()
        self.left: dict[str, float] = {}  # node -> when its token left
        self.next_check = 0.0
        self.reason = ""
        self._lost = False
        self._online_since = time.monotonic()
        self._offline_since: float | None = None

    def poll(self) -> None:
        now = time.monotonic()
        for m in self.watch.drain():
            node = m.key.rsplit("/", 1)[-1]
            if m.encoding == LIVELINESS_PUT:
                self.alive.add(node)
                self.left.pop(node, None)
            elif m.encoding == LIVELINESS_DELETE:
                self.alive.discard(node)
                self.left[node] = now

    def gone(self, node: str) -> bool:
        """Whether a node that was seen has left (checked at most every 10 ms); while the
        router is away nobody can tell, so no."""
        self._tick(0.01)
        since = self.left.get(node)
        return since is not None and self._offline_since is None and \
            time.monotonic() - max(since, self._online_since) > GONE_CONFIRM_S

    def lost(self) -> bool:
        self._tick(0.1)
        return self._lost

    def give_up(self, reason: str) -> None:
        self._lost, self.reason = True, reason

    def _tick(self, every: float) -> None:
        now = time.monotonic()
        if now < self.next_check or self._lost:
            return
        self.next_check = now + every
        self.poll()
        if self.bus.connected():
            if self._offline_since is not None:
                self._offline_since, self._online_since = None, now
        elif self._offline_since is None:
            self._offline_since = now
        left = self.left.get(self.parent) if self.parent else None
        if os.getppid() != self.ppid:
            self._lost, self.reason = True, "its parent process went away"
        elif self._offline_since is not None and now - self._offline_since > ROUTER_WAIT_S:
            self._lost, self.reason = True, f"no router for {ROUTER_WAIT_S:g} s"
        elif left is not None and self._offline_since is None and \
                now - max(left, self._online_since) > PARENT_GRACE_S:
            self._lost, self.reason = True, f"the {self.parent} went away"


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


# lockstep waits this long for a command before counting a miss; it does not wait at all once
# the controller's liveliness token has gone
LOCKSTEP_TIMEOUT_MS = 500.0
SENSOR_TIMEOUT_MS = 200.0  # the controller raises sensor_timeout after this long without one


# after a calibration scan the source waits this long at most for the controller to have the
# new record (or for the calibrator to say the fit failed) before the next experiment
CALIBRATION_WAIT_S = 120.0


def run_source(bus: Bus, cfg: RunConfig,
               credentials: Credentials | None = None) -> dict[str, Any]:
    """The source node's loop (in realtime pinned to the loop CPU, SCHED_FIFO, mlockall).
    Returns the loop-timing summary with what it published and received, or, when it stopped
    before the end (the stage then in its safe state), why and those counts. ``credentials``:
    what the node logged in with (a direct link beyond loopback asks for the same)."""
    cfg.require_node("source")
    stop = Stop()
    spec = cfg.run
    _, exps = spec.experiments()
    rig = built_rig(spec.stage_seed)  # the simulated rig as built: its truth stays in here
    warm_source()  # the compiled stage, loaded before sample 0 (not during it)
    period = int(round(rig.sample_period_s * 1e9))
    schedule = Schedule(exps, period)
    src = SimSource(rig, SourceConfig(seed=spec.seed, truth=spec.truth,
                                      watchdog_ns=int(cfg.source.watchdog_ms * 1e6)),
                    np.asarray(exps[0].start))
    box = Outbox(bus, (ch.HALL, ch.LASER, ch.TRUTH, ch.EVENTS, ch.LOOP))
    received = events.Counts()  # commands
    realtime = spec.mode == "realtime"
    if realtime:  # said once the logger is there (below), with the CPU's wake-up latency
        granted = {"granted": realtime_setup(rt.SOURCE_PRIORITY), **rt.wakeup_overshoot()}
    spin = not rt.fifo()  # under SCHED_FIFO a spinning wait would starve the controller
    evs = bus.subscribe(ch.EVENTS, capacity=1024) if any(
        is_scan(s.experiment) for s in schedule.slots) else None
    token = bus.token("source")
    running: list[bytes | None] = [None]  # the current experiment_start, for late monitors
    serving = bus.serve(ch.EXPERIMENT, lambda: running[0])
    sup = Supervision(bus, cfg.launch.parent)
    wait_for_nodes(bus, cfg.source.wait_for, 30.0)
    if realtime:
        box.put([(ch.EVENTS, events.event(0, "source", events.REALTIME, granted))])
    # the loop's two channels: over the direct link when there is one (the controller
    # listens; it is up now), else through the router
    loop = LoopLink(bus, cfg.network.loop, (ch.HALL, ch.LASER), "command/*", connect=True,
                    credentials=credentials, counts=box.counts)
    # the wait for a command blocks (a timed receive polls, which costs tens of microseconds
    # a sample and takes the CPU from the controller) and a timer wakes it at the deadline
    cmds = loop.inbox
    alarm = _Alarm(loop.bus.publisher(ch.COMMAND_WAKE))
    wait_ns = (period - 50_000) if realtime else int(LOCKSTEP_TIMEOUT_MS * 1e6)
    if realtime:
        rt.freeze_gc()
    wall0 = time.monotonic_ns()
    t_pub = wall0
    first = True
    try:
        for slot in schedule.slots:
            begun = src.begin(slot)
            running[0] = begun[0][1]
            box.put(begun)
            if realtime and slot.index and is_scan(schedule.slots[slot.index - 1].experiment):
                wall0 = time.monotonic_ns() - src.sim.t_ns  # paced anew after the fit's pause
            for _ in range(slot.samples):
                if stop.flag or sup.lost():
                    raise KeyboardInterrupt
                if not realtime and not bus.connected():
                    _await_router(bus, sup, stop, cfg.source.wait_for)
                if realtime and not first:
                    _sleep_until(wall0 + src.sim.t_ns, spin)
                t_prev, t_pub = t_pub, time.monotonic_ns()
                out = src.sample()
                loop.put(out)  # the controller's two messages first ...
                log_out = out if loop.direct else out[2:]  # ... then the log's (and truth):
                if not realtime:  # while the controller computes, or in realtime
                    box.put(log_out)  # once the command is in (the CPU is shared then)
                wait = wait_ns
                if first:  # the first exchange sets up the routes: wait for it, then pace
                    wait, first = int(LOCKSTEP_TIMEOUT_MS * 1e6), False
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
                    received.add(ch.CURRENTS.suffix)
                    lat = None
                    if realtime:  # measured from the sample the command answers
                        answered = int.from_bytes(m.payload[10:18], "little")
                        lat = time.monotonic_ns() - (t_pub if answered == src.k else t_prev)
                    box.put(src.command(m.payload, lat))
                if src.k == 0:
                    wall0 = time.monotonic_ns() - src.sim.t_ns  # the clock starts now
                if realtime:
                    box.put(log_out)
                box.put(src.advance())
            box.put(src.end(slot))
            if evs is not None and is_scan(slot.experiment):
                _await_calibration(evs, stop, sup)
            if realtime:
                rt.collect()  # between experiments, outside the loop
        fin = src.finish(box.counts, received)
        box.put(fin)
        return dict(decode_json(fin[0][1])["detail"])
    except KeyboardInterrupt:
        why = stop.reason or sup.reason or "stopped"
        box.put(src.stop(why))
        box.put([(ch.EVENTS, events.node_counts(src.sim.t_ns, "source", box.counts, received))])
        return {"stopped": why, "published": box.counts.snapshot(),
                "received": received.snapshot()}
    finally:
        alarm.close()
        loop.close()
        serving.close()
        token.close()


_CHECK_NS = 20_000_000  # a long (lockstep) wait looks at the controller's token this often
ROUTES_SETTLE_S = 0.1  # after the router came back: its routes to the nodes' subscribers


def _await_router(bus: Bus, sup: Supervision, stop: Stop, nodes: Iterable[str]) -> None:
    """Lockstep without its router: hold the run (the simulation clock stops, nothing is
    published into the void) until the router is back and ``nodes`` (the logger, ...) are on
    it again; longer than ``ROUTER_WAIT_S`` stops the run. In realtime the stage cannot wait:
    the loop goes on over its direct link, and the recording has a gap."""
    deadline = time.monotonic() + ROUTER_WAIT_S
    want = set(nodes)
    while time.monotonic() < deadline:
        if stop.flag or sup.lost():
            raise KeyboardInterrupt
        sup.poll()
        if bus.connected() and want <= sup.alive:
            time.sleep(ROUTES_SETTLE_S)
            return
        time.sleep(0.01)
    sup.give_up(f"no router, or not {', '.join(sorted(want - sup.alive))} on it, for "
                f"{ROUTER_WAIT_S:g} s")
    raise KeyboardInterrupt


def _await_calibration(evs: Any, stop: Stop, sup: Supervision) -> None:
    """After a calibration scan: hold the next experiment (or the run's end) until the
    controller has the new record (``calibration_received``) or the calibrator says it has
    none (``calibration_failed``), so every experiment after the scan runs on its fit and
    the run's recording holds it."""
    deadline = time.monotonic() + CALIBRATION_WAIT_S
    while time.monotonic() < deadline:
        if stop.flag or sup.lost():
            raise KeyboardInterrupt
        m = evs.recv(timeout=0.1)
        if m is not None and (_is_event(m, events.CALIBRATION_RECEIVED)
                              or _is_event(m, events.CALIBRATION_FAILED)):
            return
        if sup.gone("controller") or sup.gone("calibrator"):
            return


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
                if self.closed:  # the link (and this publisher) may be gone by now
                    return
                if self.ticket != ticket:  # re-armed meanwhile
                    continue
                self.rung = ticket
            with contextlib.suppress(BusError):  # closed meanwhile
                self.pub.put(b"{}")


def _sleep_until(t_ns: int, spin: bool = True) -> None:
    """Sleep to a wall-clock tick; with ``spin`` the last ~150 us are spun for a punctual
    sample (not under SCHED_FIFO: the spin would keep the controller off its CPU)."""
    while True:
        left = t_ns - time.monotonic_ns()
        if left <= 0:
            return
        if not spin:
            time.sleep(left * 1e-9)
        elif left > 300_000:
            time.sleep((left - 150_000) * 1e-9)


def load_calibration(bus: Bus, rig: str, path: Path | None) -> tuple[CalibrationRecord, str]:
    """The record the controller starts with: the file it is given, else the calibrator's
    (queried on the bus), else the datasheet record."""
    if path is not None:
        return load_record(path, rig), f"file {path}"
    got = bus.query(ch.CALIBRATION, timeout=2.0)
    if got is not None:
        return from_dict(decode_json(got), rig, where="calibration from the bus"), "bus"
    return datasheet_record(rig, NOMINAL), "datasheet (no calibrator answered)"


def run_controller(bus: Bus, cfg: RunConfig,
                   credentials: Credentials | None = None) -> dict[str, Any]:
    """The controller node's loop (in realtime pinned to the loop CPU, SCHED_FIFO, mlockall,
    the GC out of the loop). ``credentials``: see ``run_source``."""
    cfg.require_node("controller")
    stop = Stop()
    realtime = cfg.run.mode == "realtime"
    decoder = cfg.run.decoder
    granted = realtime_setup(rt.CONTROLLER_PRIORITY) if realtime else ""
    _, exps = cfg.run.experiments()
    rig = NOMINAL  # the controller's model of the rig: the design, never the simulated build
    schedule = Schedule(exps, int(round(rig.sample_period_s * 1e9)))
    record, where = load_calibration(bus, bus.rig, cfg.calibration.record)
    calibration = record.params(decoder)
    config = ControllerConfig(decoder=decoder, tilt_gain=cfg.tilt_gain)
    box = Outbox(bus, (ch.CURRENTS, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH, ch.EVENTS))
    received = events.Counts()
    loop = LoopLink(bus, cfg.network.loop, (ch.CURRENTS,), "sensors/*", connect=False,
                    credentials=credentials, counts=box.counts)
    sensors = loop.inbox
    evs = bus.subscribe(ch.EVENTS, capacity=1024)
    # Ready before the token says so: the first experiment's logic is built and the code
    # path warmed on a throwaway instance, so sample 0 is answered in time (realtime).
    slot = schedule.slots[0]
    logic: ControllerLogic | None = ControllerLogic.for_slot(rig, calibration, slot, config)
    _warm_up(rig, calibration, slot, config)
    wait_for_nodes(bus, cfg.controller.wait_for, 30.0)  # then its first event is recorded
    if realtime:
        rt.freeze_gc()
        box.put([(ch.EVENTS, events.event(0, "controller", events.REALTIME,
                                          {"granted": granted}))])
    token = bus.token("controller")
    sup = Supervision(bus, cfg.launch.parent)
    box.put([(ch.EVENTS, events.event(0, "controller", events.CALIBRATION_LOADED,
                                      {"name": record.name, "decoder": decoder,
                                       "from": where}))])
    watch = _ControllerWatch(bus, evs, sup, stop, SENSOR_TIMEOUT_MS * 1e-3, record,
                             wake=loop.bus.publisher(ch.WAKE), published=box.counts,
                             received=received, holds_without_router=not realtime)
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
                received.add(ch.HALL.suffix if x.key.endswith("/hall") else ch.LASER.suffix)
                stamp = int.from_bytes(x.payload[1:9], "little", signed=True)
                s = schedule.slot_at(stamp)
                if s is not slot:
                    slot = s
                    if realtime:
                        rt.collect()  # between experiments, outside the loop
                    new = watch.take_record()
                    if new is not None:  # between experiments: decode with the new record
                        record, calibration = new, new.params(decoder)
                        box.put([(ch.EVENTS, events.event(
                            s.t0_ns, "controller", events.CALIBRATION_LOADED,
                            {"name": record.name, "decoder": decoder, "from": "bus"}))])
                    logic = ControllerLogic.for_slot(rig, calibration, s, config)
                assert logic is not None
                out = logic.on_sensor(x.key, x.payload)
                loop.put(out)  # the command to the source first ...
                box.put(out if loop.direct else out[1:] if out and out[0][0] is ch.CURRENTS
                        else out)  # ... then the log's
            watch.fed(logic.last_stamp_ns if logic else 0)
        return {"commands": logic.commands if logic else 0,
                "faults": logic.faults if logic else 0,
                "published": box.counts.snapshot(plus_event=True),
                "received": received.snapshot()}
    finally:
        watch.done = True
        watch.join(1.0)  # its last events go before the counts
        _put_counts(box, "controller", logic.last_stamp_ns if logic else 0, received)
        loop.close()
        token.close()


class _ControllerWatch(threading.Thread):
    """Beside the controller's blocking receive: ends the loop on run_end, on SIGTERM or when
    the launcher goes away, and raises ``sensor_timeout`` once when samples stop (the
    controller then has nothing to answer, so it stops commanding)."""

    def __init__(self, bus: Bus, evs: Any, sup: Supervision, stop: Stop,
                 timeout_s: float, record: CalibrationRecord, wake: Any,
                 published: events.Counts, received: events.Counts,
                 holds_without_router: bool) -> None:
        super().__init__(daemon=True, name="controller-watch")
        self.published, self.received = published, received
        # lockstep: the source holds the run while the router is away (``_await_router``)
        self.holds_without_router = holds_without_router
        self.bus, self.evs, self.sup, self.stop_ = bus, evs, sup, stop
        self.timeout_s = timeout_s
        self.done = False
        self.last_rx = time.monotonic()
        self.last_stamp = 0
        self.wake = wake  # on the session the controller's blocking receive listens on
        self._events = bus.publisher(ch.EVENTS)
        self.records = bus.subscribe(ch.CALIBRATION, capacity=16)
        self.known = record.name
        self.paused_at: float | None = None  # last sample before a scan's fit paused the run
        self._pending: CalibrationRecord | None = None
        self._lock = threading.Lock()

    def _put(self, payload: bytes) -> None:
        self._events.put(payload)
        self.published.add(ch.EVENTS.suffix)

    def fed(self, stamp_ns: int) -> None:
        self.last_rx = time.monotonic()
        self.last_stamp = stamp_ns

    def take_record(self) -> CalibrationRecord | None:
        """A record that arrived on the bus since the last call (None if none did)."""
        with self._lock:
            new, self._pending = self._pending, None
            return new

    def _records(self) -> None:
        """New records on ``calibration``: kept for the next experiment, acknowledged."""
        for m in self.records.drain():
            self.received.add(ch.CALIBRATION.suffix)
            try:
                rec = from_dict(decode_json(m.payload), self.bus.rig,
                                where="calibration from the bus")
            except ValueError as e:
                self._put(events.event(self.last_stamp, "controller",
                                       events.CALIBRATION_RECEIVED,
                                       {"accepted": False, "reason": str(e)}))
                continue
            if rec.name == self.known:
                continue
            with self._lock:
                self._pending, self.known = rec, rec.name
            self._put(events.event(self.last_stamp, "controller",
                                   events.CALIBRATION_RECEIVED,
                                   {"accepted": True, "name": rec.name}))

    def run(self) -> None:
        timed_out = False
        tick = thawed = time.monotonic()
        while not self.done:
            time.sleep(0.02)
            now = time.monotonic()
            if now - tick > self.timeout_s:  # this process itself was stopped (SIGSTOP, a
                thawed = now  # stalled VM): its own silence, not the sensors'
            tick = now
            self._records()
            evs = self.evs.drain()
            self.received.add(ch.EVENTS.suffix, len(evs))
            if self.stop_.flag or self.sup.lost() or \
                    any(_is_event(e, events.RUN_END) for e in evs):
                self.done = True
                self.wake.put(b"{}")
                return
            if any(_is_scan_end(e) for e in evs) or (
                    self.holds_without_router and not self.bus.connected()):
                # the source holds the run while the calibrator fits, or (lockstep) until the
                # router is back: a pause, not a timeout
                self.paused_at = self.last_rx
            quiet = time.monotonic() - max(self.last_rx, thawed) > self.timeout_s
            if self.paused_at is not None and self.last_rx > self.paused_at:
                self.paused_at = None  # samples again
            if quiet and not timed_out and self.last_stamp and self.paused_at is None:
                timed_out = True
                self._put(events.event(self.last_stamp, "controller", events.SENSOR_TIMEOUT,
                                       {"after_ms": self.timeout_s * 1e3,
                                        "action": "stopped commanding"}))
            elif not quiet:
                timed_out = False


def _put_counts(box: Outbox, node: str, stamp_ns: int, received: events.Counts) -> None:
    """A node's ``node_counts`` at its end (best effort: the bus may be gone by then)."""
    try:
        box.put([(ch.EVENTS, events.node_counts(stamp_ns, node, box.counts, received))])
    except BusError:
        pass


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


def _is_scan_end(m: Any) -> bool:
    """Whether a message is the ``experiment_end`` of a calibration scan."""
    try:
        e = decode_json(m.payload)
    except ValueError:
        return False
    d = e.get("detail") if isinstance(e.get("detail"), dict) else {}
    return e.get("type") == events.EXPERIMENT_END and CALIBRATION_FIGURE in (
        d.get("figures") or [])


def _is_event(m: Any, kind: str) -> bool:
    try:
        return decode_json(m.payload).get("type") == kind
    except ValueError:
        return False


FLUSH_INTERVAL_S = 1.0  # the logger's chunks reach the file at least this often
QUIET_S = 0.3  # after run_end the logger closes once nothing arrived for this long ...
COUNTED = ("controller", "calibrator")  # ... and these nodes, if there, sent node_counts,
COUNTS_WAIT_S = 3.0  # ... for this long at most
STOP_DRAIN_S = 3.0  # stopped, it takes what is still on its way for this long at most


def run_logger(bus: Bus, cfg: RunConfig) -> dict[str, Any]:
    """Records everything under the rig into ``run.out`` until the run ends (and the nodes
    still there have said what they published). A stretch without the router is an event in
    the recording when it is back; a file it cannot write (a full disk) ends the node with
    a ``fault`` event on the bus and a :class:`RecordingError`, the ``.part`` left readable
    up to its last complete chunk."""
    cfg.require_node("logger")
    assert cfg.run.out is not None
    stop = Stop()
    sub = bus.subscribe("**", capacity=1 << 16)
    logic = LoggerLogic(cfg.run.out, cfg.logger.epoch_ns or time.time_ns(),
                        metadata_from_file(cfg.logger.metadata), FLUSH_INTERVAL_S)
    token = bus.token("logger")
    sup = Supervision(bus, cfg.launch.parent)
    outage = _Outage(bus)
    published = events.Counts()  # the logger's own events (a router outage)
    ended_at: float | None = None
    stopping_at: float | None = None
    last_rx = time.monotonic()
    counted: set[str] = set()
    try:
        while True:
            m = sub.recv(timeout=0.05)
            now = time.monotonic()
            if m is not None:
                last_rx = now
                for x in (m, *sub.drain()):  # take what is queued in one go
                    logic.on_message(x.key, x.payload)
                    if x.key.endswith("/events"):
                        kind, node, _ = _kind(x)
                        if kind == events.RUN_END:
                            ended_at = now
                        elif kind == events.NODE_COUNTS:
                            counted.add(node)
            else:
                logic.tick()
            back = outage.look(now, logic.last_stamp_ns)
            if back is not None:  # reaches this session's own subscriber at once
                bus.put(ch.EVENTS, back)
                published.add(ch.EVENTS.suffix)
            if (stop.flag or sup.lost()) and stopping_at is None:
                # what is still on its way goes in too (the launcher stops the logger last:
                # the others' last messages, their counts among them, are in flight)
                stopping_at = now
            if stopping_at is not None and (now - last_rx > QUIET_S
                                            or now - stopping_at > STOP_DRAIN_S):
                break
            if m is None and ended_at is not None and now - ended_at > QUIET_S and (
                    now - ended_at > COUNTS_WAIT_S or not (sup.alive & set(COUNTED)) - counted):
                break
        token.close()
        if published.snapshot():  # what it put on the bus itself, written straight in
            logic.on_message(ch.key(bus.rig, ch.EVENTS), events.node_counts(
                logic.last_stamp_ns, "logger", published, events.Counts()))
        return logic.close()
    except OSError as e:  # the recording cannot be written (a full disk): it stops here
        token.close()
        raise _cannot_write(bus, logic, e) from None
    except BaseException:
        token.close()
        logic.close()
        raise


class RecordingError(RuntimeError):
    """The logger cannot write its recording; the message is one line."""


def _cannot_write(bus: Bus, logic: LoggerLogic, e: OSError) -> RecordingError:
    """The logger's end when its file cannot be written: the ``fault`` event (with what it had
    received per channel) on the bus, and the error. The ``.part`` is left as it is."""
    part = logic.writer.part_path
    why = e.strerror or str(e)
    received = {ch.split_key(t)[1]: s["count"] for t, s in logic.writer.stats().items()}
    try:
        bus.put(ch.EVENTS, events.event(logic.last_stamp_ns, "logger", events.FAULT, {
            "reason": f"cannot write {part}: {why}", "action": "stopped recording",
            "received": received}))
    except BusError:
        pass
    return RecordingError(f"logger: cannot write {part}: {why}; recording stopped, the file "
                          "is readable up to its last complete chunk")


class _Outage:
    """The logger's view of its router: a stretch without it becomes a ``router_outage``
    event once it is back (zenoh reconnects by itself)."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.since: float | None = None
        self.stamp = 0
        self.next = 0.0

    def look(self, now: float, stamp_ns: int) -> bytes | None:
        if now < self.next:
            return None
        self.next = now + 0.05
        up = self.bus.connected()
        if not up and self.since is None:
            self.since, self.stamp = now, stamp_ns
        elif up and self.since is not None:
            down_ms = round((now - self.since) * 1e3)
            self.since = None
            return events.event(self.stamp, "logger", events.ROUTER_OUTAGE,
                                {"down_ms": down_ms, "last_stamp_ns": self.stamp})
        return None


def _kind(m: Any) -> tuple[str, str, int]:
    """An event message's type, node and stamp ("", "", 0 when it is not an event)."""
    try:
        e = decode_json(m.payload)
        return str(e.get("type", "")), str(e.get("node", "")), int(e.get("stamp_ns", 0))
    except (ValueError, TypeError):
        return "", "", 0


def run_calibrator(bus: Bus, cfg: RunConfig) -> dict[str, Any]:
    """Serves the current calibration record (put whenever a logger or a monitor joins, so
    each gets it once, and answered as a queryable), and fits every calibration scan of the
    run when it ends (the records name the run's recording and stage seed). Ends with the run
    (``run_end``)."""
    cfg.require_node("calibrator")
    stop = Stop()
    given = cfg.calibration.record
    record = load_record(given, bus.rig) if given else datasheet_record(bus.rig, NOMINAL)
    logic = CalibratorLogic(bus.rig, record, NOMINAL,
                            recording=str(cfg.run.out) if cfg.run.out else "",
                            stage_seed=cfg.run.stage_seed, out=cfg.calibration.out,
                            records_dir=cfg.calibration.records_dir)
    # the samples only where the run has a scan to fit: elsewhere they would cost the router
    # and this process 2 kHz of messages for nothing
    _, exps = cfg.run.experiments()
    inbox = bus.subscribe("sensors/*", capacity=1 << 16) \
        if any(is_scan(e) for e in exps) else None
    evs = bus.subscribe(ch.EVENTS, capacity=4096)
    serving = bus.serve(ch.CALIBRATION, logic.record_payload)
    box = Outbox(bus, (ch.CALIBRATION, ch.EVENTS))
    watch = bus.watch_nodes()
    token = bus.token("calibrator")
    sup = Supervision(bus, cfg.launch.parent)
    received = events.Counts()
    # serving the record meanwhile (the controller's query); its first put once the logger
    # is there, so that every put is in the recording
    wait_for_nodes(bus, cfg.calibration.wait_for, 30.0)
    stamp = 0  # the source clock, as far as the run's events tell
    ended = False
    try:
        while not stop.flag and not sup.lost() and not ended:
            got = evs.drain()
            if inbox is None and not got:  # no samples to wait on: wait on the events
                m = evs.recv(timeout=0.05)
                got = [m] if m is not None else []
            for m in got:  # events first: a scan's start opens its collection
                received.add(ch.EVENTS.suffix)
                box.put(logic.on_message(m.key, m.payload))
                kind, _, at = _kind(m)
                stamp = max(stamp, at)
                # the end: a scan of the run was fitted before it (the source waits for it)
                ended = ended or kind == events.RUN_END
            if inbox is not None:
                m = inbox.recv(timeout=0.05)
                for x in ([m] if m is not None else []) + inbox.drain():
                    received.add(ch.HALL.suffix if x.key.endswith("/hall") else ch.LASER.suffix)
                    box.put(logic.on_message(x.key, x.payload))
            box.put(logic.tick())
            for w in watch.drain():  # those already there first (history)
                if w.encoding == LIVELINESS_PUT and w.key.endswith(("/logger", "/monitor")):
                    # so that every recording holds the record in use
                    box.put([(ch.CALIBRATION, logic.record_payload())])
    finally:
        _put_counts(box, "calibrator", stamp, received)
        token.close()
        serving.close()
    return {"fitted": [str(p) if p else r.name for r, p in logic.fitted],
            "published": box.counts.snapshot(), "received": received.snapshot()}


def metadata_from_file(path: Path | None) -> dict[str, dict[str, str]]:
    if path is None:
        return {}
    data = json.loads(Path(path).read_text())
    return {str(k): {str(a): str(b) for a, b in v.items()} for k, v in data.items()}
