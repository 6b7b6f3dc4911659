"""The controller node: samples in, currents out, one experiment's loops at a time."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from pathlib import Path

from positioner.bus.liveliness import Supervision, wait_for_nodes
from positioner.bus.loop_link import LinkClosed, LinkTimeout, LoopEnd, UnixListening
from positioner.bus.protocol import Bus, BusError, Subscription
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
from positioner.nodes.shell import (
    LINK_TIMEOUT_S,
    Outbox,
    Stop,
    controller_listens,
    put_counts,
    realtime_setup,
)
from positioner.nodes.warmup import warm_controller
from positioner.run.config import RunConfig
from positioner.run.schedule import Schedule
from positioner.stage.params import NOMINAL

SENSOR_TIMEOUT_MS = 200.0  # the controller raises sensor_timeout after this long without one
# ... in lockstep: there a source is held up by nothing but its machine (9 silences of 200 ms
# in a 30-minute hold at load 7-11, 2026-12-20, most likely the logger's back-pressure), while
# its death is seen at once (its end of the link, its token)
LOCKSTEP_SENSOR_TIMEOUT_MS = 5000.0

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
    granted = realtime_setup(rt.CONTROLLER_PRIORITY) if realtime else \
        rt.pin(rt.LOOP_CPU) if cfg.pinned else ""
    _, exps = cfg.run.experiments()
    model = NOMINAL  # the controller's model of the rig: the design, never the simulated build
    schedule = Schedule(exps, int(round(model.sample_period_s * 1e9)))
    record, where = load_calibration(bus, bus.rig, cfg.calibration.record)
    calibration = record.params(decoder)
    config = ControllerConfig(decoder=decoder, tilt_gain=cfg.tilt_gain)
    box = Outbox(bus, (ch.CURRENTS, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH, ch.EVENTS),
                 batch=cfg.publish_batch)
    received = events.Counts()
    # the link's listening side exists before the token, so the source finds it
    listening = controller_listens(bus, cfg, credentials, box.counts)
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
    loop: LoopEnd | None = None
    # on_sensor routes by key (the stalled-controller test patches it: the warm-up does not
    # go through it)
    keys = {c.suffix: ch.key(bus.rig, c) for c in (ch.HALL, ch.LASER)}
    timeout_ms = SENSOR_TIMEOUT_MS if realtime else LOCKSTEP_SENSOR_TIMEOUT_MS
    watch = _ControllerWatch(bus, evs, sup, stop, timeout_ms * 1e-3, record,
                             published=box.counts, received=received,
                             holds_without_router=not realtime)
    try:
        loop = _accept(listening, stop, sup)
        watch.wake = loop.wake
        watch.start()
        while not watch.done:
            # a blocking receive: the link wakes this thread the moment a sample lands (a
            # timed receive polls); the watch thread wakes it when the run ends or the node
            # must stop
            try:
                got = loop.recv(None)
            except LinkClosed:  # the source died: nothing to answer, nothing commanded
                watch.source_gone()
                while not watch.done:
                    time.sleep(0.02)
                break
            if got is None:
                continue
            # Every sample, in order: the loops are discrete filters at 1 kHz, and a skipped
            # sample would change their dynamics. Answers that come too late are ignored by
            # the source (the D/A keeps the last one that arrived in time).
            for channel, payload in got:
                if channel is not ch.HALL and channel is not ch.LASER:
                    continue
                received.add(channel.suffix)
                try:
                    stamp = stamp_seq(payload)[0]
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
                out = logic.on_sensor(keys[channel.suffix], payload, log=False)
                with contextlib.suppress(LinkClosed):  # the next recv says so
                    loop.send(out)  # the command to the source first ...
                if out and out[0][0] is ch.CURRENTS and not loop.direct:
                    out = out[1:]  # the loop went through the router: on the bus already
                box.put(out + logic.log_out())  # ... then the log's, packed now
            watch.fed(logic.last_stamp_ns if logic else 0)
        return {"commands": logic.commands if logic else 0,
                "faults": logic.faults if logic else 0,
                "published": box.counts.snapshot(plus_event=True),
                "received": received.snapshot()}
    finally:
        watch.done = True
        if watch.ident is not None:  # started (it is not while the link is accepted)
            watch.join(1.0)  # its last events go before the counts
        put_counts(box, "controller", logic.last_stamp_ns if logic else 0, received,
                   box.cost(received.snapshot().get(ch.HALL.suffix, 0), loop))
        if loop is not None:
            loop.close()
        token.close()


def _accept(listening: UnixListening | LoopEnd, stop: Stop, sup: Supervision) -> LoopEnd:
    """The controller's end of the link: the unix link once the source has connected
    (a signal or the launcher going away ends the wait), the zenoh link as it is."""
    if not isinstance(listening, UnixListening):
        return listening
    deadline = time.monotonic() + LINK_TIMEOUT_S
    try:
        while True:
            if stop.flag or sup.lost():
                raise KeyboardInterrupt
            try:  # accepted: the listener closes itself (its socket file goes)
                return listening.accept(min(0.2, max(0.01, deadline - time.monotonic())))
            except LinkTimeout:
                if time.monotonic() >= deadline:
                    raise BusError(f"controller: the source did not connect to the loop link "
                                   f"within {LINK_TIMEOUT_S:g} s") from None
    except BaseException:
        listening.close()
        raise


GONE_GRACE_S = 0.1  # see _ControllerWatch.source_gone
_TOKEN_GONE = "the source's liveliness token went away"


class _ControllerWatch(threading.Thread):
    """Beside the controller's blocking receive: ends the loop on run_end, on SIGTERM or when
    the launcher goes away, and raises ``sensor_timeout`` once when samples stop (the
    controller then has nothing to answer, so it stops commanding)."""

    def __init__(self, bus: Bus, evs: Subscription, sup: Supervision, stop: Stop,
                 timeout_s: float, record: CalibrationRecord,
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
        self.wake: Callable[[], None] = lambda: None  # ends the loop's blocking receive
        self._source_gone = False
        self._gone_at = 0.0
        self._gone_why = ""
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
                self.wake()
                return
            if any(events.is_scan_end(e.payload) for e in evs) or (
                    self.holds_without_router and not self.bus.connected()):
                # the source holds the run while the calibrator fits, or (lockstep) until the
                # router is back: a pause, not a timeout
                self.paused_at = self.last_rx
            quiet = time.monotonic() - max(self.last_rx, thawed) > self.timeout_s
            if self.paused_at is not None and self.last_rx > self.paused_at:
                self.paused_at = None  # samples again
            # the zenoh link has no end to close: the source's token says it went (a token
            # back within the grace, a router's blip, takes that back)
            token_gone = self.sup.gone("source")
            if not self._source_gone and token_gone:
                self.source_gone(_TOKEN_GONE)
            elif self._source_gone and self._gone_why == _TOKEN_GONE and not token_gone \
                    and not timed_out:
                self._source_gone = False
            if self._source_gone and not timed_out and now - self._gone_at >= GONE_GRACE_S:
                timed_out = True  # its end of the link closed: no waiting for the silence
                self._put(events.event(self.last_stamp, "controller", events.Kind.SENSOR_TIMEOUT,
                                       {"after_ms": 0, "action": "stopped commanding",
                                        "reason": self._gone_why}))
            elif quiet and not timed_out and self.last_stamp and self.paused_at is None:
                timed_out = True
                self._put(events.event(self.last_stamp, "controller", events.Kind.SENSOR_TIMEOUT,
                                       {"after_ms": self.timeout_s * 1e3,
                                        "action": "stopped commanding"}))
            elif not quiet and not self._source_gone:
                timed_out = False

    def source_gone(self, why: str = "the source's end of the loop link closed") -> None:
        """The source's end of the link closed (or its token went): said
        (``sensor_timeout``) unless the run's end comes within GONE_GRACE_S (a source that
        finished closes its end right after its ``run_end``, which comes the slower way,
        through the router)."""
        self._gone_at = time.monotonic()
        self._gone_why = why
        self._source_gone = True



