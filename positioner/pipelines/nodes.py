"""The node processes: thin shells that move bytes between the bus and the node logic.

Each shell declares its liveliness token ``positioner/<rig>/nodes/<name>``, stops on SIGTERM
or SIGINT, and exits by itself when the launcher's token disappears (the launcher went
away) or its parent process changes. The logic it runs lives in ``source``,
``control_node`` and ``logger`` and is tested without a bus.
"""

from __future__ import annotations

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
    else credentials: the listener then admits only the user the nodes logged in as."""

    def __init__(self, bus: Bus, endpoint: str | None, channels: tuple[ch.Channel, ...],
                 inbox: str, *, connect: bool, credentials: Credentials | None = None) -> None:
        from .zenoh_bus import ZenohBus

        self.direct = endpoint is not None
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

    def close(self) -> None:
        if self.direct:
            self.bus.close()
        if self._secrets is not None:
            shutil.rmtree(self._secrets, ignore_errors=True)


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
    Returns the loop-timing summary. ``credentials``: what the node logged in with (a direct
    link beyond loopback asks for the same)."""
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
    realtime = spec.mode == "realtime"
    if realtime:
        box.put([(ch.EVENTS, events.event(0, "source", events.REALTIME,
                                          {"granted": realtime_setup(rt.SOURCE_PRIORITY)}))])
    spin = not rt.fifo()  # under SCHED_FIFO a spinning wait would starve the controller
    evs = bus.subscribe(ch.EVENTS, capacity=1024) if any(
        is_scan(s.experiment) for s in schedule.slots) else None
    token = bus.token("source")
    running: list[bytes | None] = [None]  # the current experiment_start, for late monitors
    serving = bus.serve(ch.EXPERIMENT, lambda: running[0])
    sup = Supervision(bus, cfg.launch.parent)
    wait_for_nodes(bus, cfg.source.wait_for, 30.0)
    # the loop's two channels: over the direct link when there is one (the controller
    # listens; it is up now), else through the router
    loop = LoopLink(bus, cfg.network.loop, (ch.HALL, ch.LASER), "command/*", connect=True,
                    credentials=credentials)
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
        fin = src.finish()
        box.put(fin)
        return decode_json(fin[0][1])["detail"]
    except KeyboardInterrupt:
        box.put([(ch.EVENTS, events.event(src.sim.t_ns, "source", "stopped", {}))])
        return {}
    finally:
        alarm.close()
        loop.close()
        serving.close()
        token.close()


_CHECK_NS = 20_000_000  # a long (lockstep) wait looks at the controller's token this often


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
                if self.ticket != ticket:  # re-armed meanwhile
                    continue
                self.rung = ticket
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
    loop = LoopLink(bus, cfg.network.loop, (ch.CURRENTS,), "sensors/*", connect=False,
                    credentials=credentials)
    sensors = loop.inbox
    evs = bus.subscribe(ch.EVENTS, capacity=1024)
    # Ready before the token says so: the first experiment's logic is built and the code
    # path warmed on a throwaway instance, so sample 0 is answered in time (realtime).
    slot = schedule.slots[0]
    logic: ControllerLogic | None = ControllerLogic.for_slot(rig, calibration, slot, config)
    _warm_up(rig, calibration, slot, config)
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
                             wake=loop.bus.publisher(ch.WAKE))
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
                "faults": logic.faults if logic else 0}
    finally:
        watch.done = True
        loop.close()
        token.close()


class _ControllerWatch(threading.Thread):
    """Beside the controller's blocking receive: ends the loop on run_end, on SIGTERM or when
    the launcher goes away, and raises ``sensor_timeout`` once when samples stop (the
    controller then has nothing to answer, so it stops commanding)."""

    def __init__(self, bus: Bus, evs: Any, sup: Supervision, stop: Stop,
                 timeout_s: float, record: CalibrationRecord, wake: Any) -> None:
        super().__init__(daemon=True, name="controller-watch")
        self.bus, self.evs, self.sup, self.stop_ = bus, evs, sup, stop
        self.timeout_s = timeout_s
        self.done = False
        self.last_rx = time.monotonic()
        self.last_stamp = 0
        self.wake = wake  # on the session the controller's blocking receive listens on
        self.events = bus.publisher(ch.EVENTS)
        self.records = bus.subscribe(ch.CALIBRATION, capacity=16)
        self.known = record.name
        self.paused_at: float | None = None  # last sample before a scan's fit paused the run
        self._pending: CalibrationRecord | None = None
        self._lock = threading.Lock()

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
            try:
                rec = from_dict(decode_json(m.payload), self.bus.rig,
                                where="calibration from the bus")
            except ValueError as e:
                self.events.put(events.event(self.last_stamp, "controller",
                                             events.CALIBRATION_RECEIVED,
                                             {"accepted": False, "reason": str(e)}))
                continue
            if rec.name == self.known:
                continue
            with self._lock:
                self._pending, self.known = rec, rec.name
            self.events.put(events.event(self.last_stamp, "controller",
                                         events.CALIBRATION_RECEIVED,
                                         {"accepted": True, "name": rec.name}))

    def run(self) -> None:
        timed_out = False
        while not self.done:
            time.sleep(0.02)
            self._records()
            evs = self.evs.drain()
            if self.stop_.flag or self.sup.lost() or \
                    any(_is_event(e, events.RUN_END) for e in evs):
                self.done = True
                self.wake.put(b"{}")
                return
            if any(_is_scan_end(e) for e in evs):
                # the source holds the run while the calibrator fits: a pause, not a timeout
                self.paused_at = self.last_rx
            quiet = time.monotonic() - self.last_rx > self.timeout_s
            if self.paused_at is not None and self.last_rx > self.paused_at:
                self.paused_at = None  # samples again
            if quiet and not timed_out and self.last_stamp and self.paused_at is None:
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
QUIET_S = 0.3  # after run_end the logger closes once nothing arrived for this long


def run_logger(bus: Bus, cfg: RunConfig) -> dict[str, Any]:
    """Records everything under the rig into ``run.out`` until the run ends."""
    cfg.require_node("logger")
    assert cfg.run.out is not None
    stop = Stop()
    sub = bus.subscribe("**", capacity=1 << 16)
    logic = LoggerLogic(cfg.run.out, cfg.logger.epoch_ns or time.time_ns(),
                        metadata_from_file(cfg.logger.metadata), FLUSH_INTERVAL_S)
    token = bus.token("logger")
    sup = Supervision(bus, cfg.launch.parent)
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
            if quiet_since is not None and now - quiet_since > QUIET_S:
                break
            if stop.flag or sup.lost():
                for m in sub.drain():  # what already arrived still goes in
                    logic.on_message(m.key, m.payload)
                break
    finally:
        token.close()
        stats = logic.close()
    return stats


def run_calibrator(bus: Bus, cfg: RunConfig) -> dict[str, Any]:
    """Serves the current calibration record (put on start, whenever a logger joins, and
    answered as a queryable), and fits every calibration scan of the run when it ends (the
    records name the run's recording and stage seed)."""
    cfg.require_node("calibrator")
    stop = Stop()
    given = cfg.calibration.record
    record = load_record(given, bus.rig) if given else datasheet_record(bus.rig, NOMINAL)
    logic = CalibratorLogic(bus.rig, record, NOMINAL,
                            recording=str(cfg.run.out) if cfg.run.out else "",
                            stage_seed=cfg.run.stage_seed, out=cfg.calibration.out,
                            records_dir=cfg.calibration.records_dir)
    inbox = bus.subscribe("sensors/*", capacity=1 << 16)
    evs = bus.subscribe(ch.EVENTS, capacity=4096)
    serving = bus.serve(ch.CALIBRATION, logic.record_payload)
    box = Outbox(bus, (ch.CALIBRATION, ch.EVENTS))
    watch = bus.watch_nodes()
    token = bus.token("calibrator")
    sup = Supervision(bus, cfg.launch.parent)
    box.put([(ch.CALIBRATION, logic.record_payload())])
    try:
        while not stop.flag and not sup.lost():
            for m in evs.drain():  # events first: a scan's start opens its collection
                box.put(logic.on_message(m.key, m.payload))
            m = inbox.recv(timeout=0.05)
            for x in ([m] if m is not None else []) + inbox.drain():
                box.put(logic.on_message(x.key, x.payload))
            box.put(logic.tick())
            for w in watch.drain():
                if w.encoding == LIVELINESS_PUT and w.key.endswith("/logger"):
                    # so that every recording holds the record in use
                    box.put([(ch.CALIBRATION, logic.record_payload())])
    finally:
        token.close()
        serving.close()
    return {"fitted": [str(p) if p else r.name for r, p in logic.fitted]}


def metadata_from_file(path: Path | None) -> dict[str, dict[str, str]]:
    if path is None:
        return {}
    data = json.loads(Path(path).read_text())
    return {str(k): {str(a): str(b) for a, b in v.items()} for k, v in data.items()}
