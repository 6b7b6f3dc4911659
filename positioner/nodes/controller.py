"""The controller node: samples in, currents out, one experiment's loops at a time."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from positioner.bus.liveliness import Supervision, wait_for_nodes
from positioner.bus.loop_link import LoopLink
from positioner.bus.protocol import Bus, Publisher, Subscription
from positioner.bus.security import Credentials
from positioner.calibration.record import (
    CalibrationRecord,
    datasheet_record,
    from_dict,
    load_record,
)
from positioner.control.settings import ControllerConfig
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import decode_json, stamp_seq
from positioner.nodes import realtime as rt
from positioner.nodes.controller_logic import ControllerLogic
from positioner.nodes.shell import Outbox, Stop, put_counts, realtime_setup
from positioner.nodes.warmup import warm_controller
from positioner.run.config import RunConfig
from positioner.run.schedule import Schedule
from positioner.stage.params import NOMINAL

SENSOR_TIMEOUT_MS = 200.0  # the controller raises sensor_timeout after this long without one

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
                   credentials: Credentials | None = None) -> dict[str, object]:
    """The controller node's loop (in realtime pinned to the loop CPU, SCHED_FIFO, mlockall,
    the GC out of the loop). ``credentials``: see ``run_source``."""
    cfg.require_node("controller")
    stop = Stop()
    realtime = cfg.run.mode == "realtime"
    decoder = cfg.run.decoder
    granted = realtime_setup(rt.CONTROLLER_PRIORITY) if realtime else ""
    _, exps = cfg.run.experiments()
    model = NOMINAL  # the controller's model of the rig: the design, never the simulated build
    schedule = Schedule(exps, int(round(model.sample_period_s * 1e9)))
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
    logic: ControllerLogic | None = ControllerLogic.for_slot(model, calibration, slot, config)
    warm_controller(model, calibration, slot, config)
    wait_for_nodes(bus, cfg.controller.wait_for, 30.0)  # then its first event is recorded
    if realtime:
        rt.freeze_gc()
        box.put([(ch.EVENTS, events.event(0, "controller", events.Kind.REALTIME,
                                          {"granted": granted}))])
    token = bus.token("controller")
    sup = Supervision(bus, cfg.launch.parent)
    box.put([(ch.EVENTS, events.event(0, "controller", events.Kind.CALIBRATION_LOADED,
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
                try:
                    stamp = stamp_seq(x.payload)[0]
                except ValueError:  # the logic says why in a fault event; same experiment
                    stamp = logic.last_stamp_ns if logic else 0
                s = schedule.slot_at(stamp)
                if s is not slot:
                    slot = s
                    if realtime:
                        rt.collect()  # between experiments, outside the loop
                    new = watch.take_record()
                    if new is not None:  # between experiments: decode with the new record
                        record, calibration = new, new.params(decoder)
                        box.put([(ch.EVENTS, events.event(
                            s.t0_ns, "controller", events.Kind.CALIBRATION_LOADED,
                            {"name": record.name, "decoder": decoder, "from": "bus"}))])
                    logic = ControllerLogic.for_slot(model, calibration, s, config)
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
        put_counts(box, "controller", logic.last_stamp_ns if logic else 0, received)
        loop.close()
        token.close()


class _ControllerWatch(threading.Thread):
    """Beside the controller's blocking receive: ends the loop on run_end, on SIGTERM or when
    the launcher goes away, and raises ``sensor_timeout`` once when samples stop (the
    controller then has nothing to answer, so it stops commanding)."""

    def __init__(self, bus: Bus, evs: Subscription, sup: Supervision, stop: Stop,
                 timeout_s: float, record: CalibrationRecord, wake: Publisher,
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
                                       events.Kind.CALIBRATION_RECEIVED,
                                       {"accepted": False, "reason": str(e)}))
                continue
            if rec.name == self.known:
                continue
            with self._lock:
                self._pending, self.known = rec, rec.name
            self._put(events.event(self.last_stamp, "controller",
                                   events.Kind.CALIBRATION_RECEIVED,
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
                    any(events.is_event(e.payload, events.Kind.RUN_END) for e in evs):
                self.done = True
                self.wake.put(b"{}")
                return
            if any(events.is_scan_end(e.payload) for e in evs) or (
                    self.holds_without_router and not self.bus.connected()):
                # the source holds the run while the calibrator fits, or (lockstep) until the
                # router is back: a pause, not a timeout
                self.paused_at = self.last_rx
            quiet = time.monotonic() - max(self.last_rx, thawed) > self.timeout_s
            if self.paused_at is not None and self.last_rx > self.paused_at:
                self.paused_at = None  # samples again
            if quiet and not timed_out and self.last_stamp and self.paused_at is None:
                timed_out = True
                self._put(events.event(self.last_stamp, "controller", events.Kind.SENSOR_TIMEOUT,
                                       {"after_ms": self.timeout_s * 1e3,
                                        "action": "stopped commanding"}))
            elif not quiet:
                timed_out = False



