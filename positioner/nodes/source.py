"""The source node: the simulated stage (or a rig) on the bus, paced in lockstep or realtime."""

from __future__ import annotations

import time
from collections.abc import Iterable

from positioner.bus.liveliness import ROUTER_WAIT_S, Supervision, wait_for_nodes
from positioner.bus.loop_link import LinkClosed
from positioner.bus.protocol import Bus, Subscription
from positioner.bus.security import Credentials
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import decode_json, stamp_seq
from positioner.nodes import realtime as rt
from positioner.nodes.rig import RigSetup, close_rig, open_rig
from positioner.nodes.shell import Outbox, Stop, realtime_setup, source_end
from positioner.nodes.source_logic import SourceConfig, SourceLogic
from positioner.nodes.warmup import warm_source
from positioner.run.config import RunConfig
from positioner.run.schedule import Schedule, is_scan
from positioner.stage.params import NOMINAL

# lockstep waits this long for a command before counting a miss; it does not wait at all once
# the controller's liveliness token has gone or its end of the link closed. Long: a living
# controller is late only because its machine held it (3 misses of 500 ms in a 30-minute hold
# at load 7-11, 2026-12-20, most likely its puts held by the logger's back-pressure), and a
# miss in lockstep changes the run (the stage in its safe state)
LOCKSTEP_TIMEOUT_MS = 5000.0

# after a calibration scan the source waits this long at most for the controller to have the
# new record (or for the calibrator to say the fit failed) before the next experiment
CALIBRATION_WAIT_S = 120.0


def run_source(bus: Bus, cfg: RunConfig,
               credentials: Credentials | None = None) -> dict[str, object]:
    """The source node's loop (in realtime pinned to the loop CPU, SCHED_FIFO, mlockall).
    Returns the loop-timing summary with what it published and received, or, when it stopped
    before the end (the stage then in its safe state), why and those counts. ``credentials``:
    what the node logged in with (a direct link beyond loopback asks for the same)."""
    cfg.require_node("source")
    stop = Stop()
    spec = cfg.run
    _, exps = spec.experiments()
    warm_source()  # the compiled kernels, loaded before sample 0 (not during it)
    period = int(round(NOMINAL.sample_period_s * 1e9))
    schedule = Schedule(exps, period)
    # the rig's I/O (the simulator by default: its truth stays in there)
    rig = open_rig(spec.rig_driver, RigSetup(spec.seed, spec.stage_seed, tuple(exps[0].start),
                                             period))
    try:  # the rig closes (its currents dropped) however the node ends
        src = SourceLogic(rig, SourceConfig(truth=spec.truth,
                                            watchdog_ns=int(cfg.source.watchdog_ms * 1e6)))
        box = Outbox(bus, (ch.HALL, ch.LASER, ch.TRUTH, ch.EVENTS, ch.LOOP),
                     batch=cfg.publish_batch)
        received = events.Counts()  # commands
        realtime = spec.mode == "realtime"
        if realtime:  # said once the logger is there (below), with the CPU's wake-up latency
            granted = {"granted": realtime_setup(rt.SOURCE_PRIORITY), **rt.wakeup_overshoot()}
        elif cfg.pinned:
            rt.pin(rt.LOOP_CPU)  # lockstep: only the pinning of realtime's setup
        spin = not rt.fifo()  # under SCHED_FIFO a spinning wait would starve the controller
        evs = bus.subscribe(ch.EVENTS, capacity=1024) if any(
            is_scan(s.experiment) for s in schedule.slots) else None
        token = bus.token("source")
        running: list[bytes | None] = [None]  # the current experiment_start, for late monitors
        serving = bus.serve(ch.EXPERIMENT, lambda: running[0])
        sup = Supervision(bus, cfg.launch.parent)
        wait_for_nodes(bus, cfg.source.wait_for, 30.0)
        if realtime:
            box.put([(ch.EVENTS, events.event(0, "source", events.Kind.REALTIME, granted))])
        # the loop's two channels: on the loop's link (the controller listens; it is up now)
        loop = source_end(bus, cfg, credentials, box.counts)
        wait_ns = (period - 50_000) if realtime else int(LOCKSTEP_TIMEOUT_MS * 1e6)
        controller_gone = False  # its end of the link closed: no waiting for it any more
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
                    wall0 = time.monotonic_ns() - src.t_ns  # paced anew after the fit's pause
                for _ in range(slot.samples):
                    if stop.flag or sup.lost():
                        raise KeyboardInterrupt
                    if not realtime and not bus.connected():
                        _await_router(bus, sup, stop, cfg.source.wait_for)
                    if realtime and not first:
                        _sleep_until(wall0 + src.t_ns, spin)
                    t_prev, t_pub = t_pub, time.monotonic_ns()
                    out = src.sample()
                    if not controller_gone:
                        try:
                            loop.send(out)  # the controller's two messages first ...
                        except LinkClosed:
                            controller_gone = True
                            box.put(src.controller_lost())
                    log_out = out if loop.direct else out[2:]  # ... then the log's (and truth):
                    if not realtime:  # while the controller computes, or in realtime
                        box.put(log_out)  # once the command is in (the CPU is shared then)
                    wait = wait_ns
                    # the first exchange sets up the routes: wait for its answer, on time or
                    # not (in realtime it comes after the period: a miss), then pace
                    routing = first
                    if first:
                        wait, first = int(LOCKSTEP_TIMEOUT_MS * 1e6), False
                    gone = controller_gone or sup.gone("controller")
                    deadline = t_pub + (0 if gone else wait)
                    while not src.answered:
                        now = time.monotonic_ns()
                        if now >= deadline:
                            break
                        try:
                            got = loop.recv((min(deadline, now + _CHECK_NS) - now) * 1e-9)
                        except LinkClosed:  # the controller died: the currents drop now
                            controller_gone = True
                            box.put(src.controller_lost())
                            break
                        if got is None:  # the check interval passed, or the deadline
                            if sup.gone("controller"):
                                break  # a miss; with the controller gone, no waiting at all
                            continue
                        replied = False
                        for channel, payload in got:
                            if channel is not ch.CURRENTS:
                                continue
                            replied = True
                            received.add(ch.CURRENTS.suffix)
                            lat = None
                            if realtime:  # measured from the sample the command answers
                                try:
                                    answered = stamp_seq(payload)[1]
                                except ValueError:  # src.command refuses it in a fault event
                                    answered = -1
                                lat = time.monotonic_ns() - (t_pub if answered == src.k
                                                             else t_prev)
                            box.put(src.command(payload, lat))
                        if routing and replied:
                            break  # answered, if late: the routes are up
                    if src.k == 0:
                        wall0 = time.monotonic_ns() - src.t_ns  # the clock starts now
                    if realtime:
                        box.put(log_out)
                    elif controller_gone or sup.gone("controller"):
                        # lockstep with nobody to wait for: the stage in its safe state
                        # until the launcher stops the run, paced at real time rather than
                        # flooding the logger with samples at the simulator's speed
                        time.sleep(period * 1e-9)
                    box.put(src.advance())
                box.put(src.end(slot))
                if evs is not None and is_scan(slot.experiment):
                    _await_calibration(evs, stop, sup)
                if realtime:
                    rt.collect()  # between experiments, outside the loop
            fin = src.finish(box.counts, received, box.cost(src.timing.samples, loop))
            box.put(fin)
            return dict(decode_json(fin[0][1])["detail"])
        except KeyboardInterrupt:
            why = stop.reason or sup.reason or "stopped"
            box.put(src.stop(why))
            box.put([(ch.EVENTS, events.node_counts(src.t_ns, "source", box.counts, received))])
            return {"stopped": why, "published": box.counts.snapshot(),
                    "received": received.snapshot()}
        finally:
            loop.close()
            serving.close()
            token.close()
    finally:
        close_rig(rig)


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


def _await_calibration(evs: Subscription, stop: Stop, sup: Supervision) -> None:
    """After a calibration scan: hold the next experiment (or the run's end) until the
    controller has the new record (``calibration_received``) or the calibrator says it has
    none (``calibration_failed``), so every experiment after the scan runs on its fit and
    the run's recording holds it."""
    deadline = time.monotonic() + CALIBRATION_WAIT_S
    while time.monotonic() < deadline:
        if stop.flag or sup.lost():
            raise KeyboardInterrupt
        m = evs.recv(timeout=0.1)
        if m is not None and (events.is_event(m.payload, events.Kind.CALIBRATION_RECEIVED)
                              or events.is_event(m.payload, events.Kind.CALIBRATION_FAILED)):
            return
        if sup.gone("controller") or sup.gone("calibrator"):
            return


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


