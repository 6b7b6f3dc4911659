"""The calibrator node: serves the record in use and fits every calibration scan of a run."""

from __future__ import annotations

from positioner.bus.liveliness import Liveliness, Supervision, wait_for_nodes
from positioner.bus.protocol import Bus
from positioner.calibration.record import (
    datasheet_record,
    load_record,
)
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.nodes.calibrator_logic import CalibratorLogic
from positioner.nodes.shell import Outbox, Stop, put_counts, take_all
from positioner.run.config import RunConfig
from positioner.run.schedule import is_scan
from positioner.stage.params import NOMINAL


def run_calibrator(bus: Bus, cfg: RunConfig) -> dict[str, object]:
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
    joiners = Liveliness(bus)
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
                kind, _, at = events.kind_of(m.payload)
                stamp = max(stamp, at)
                # the end: a scan of the run was fitted before it (the source waits for it)
                ended = ended or kind == events.Kind.RUN_END
            if inbox is not None:
                for x in take_all(inbox):
                    received.add(ch.HALL.suffix if x.key.endswith("/hall") else ch.LASER.suffix)
                    box.put(logic.on_message(x.key, x.payload))
            box.put(logic.tick())
            for node in joiners.poll():  # those already there first (history)
                if node in ("logger", "monitor"):  # every recording holds the record in use
                    box.put([(ch.CALIBRATION, logic.record_payload())])
    finally:
        put_counts(box, "calibrator", stamp, received)
        token.close()
        serving.close()
    return {"fitted": [str(p) if p else r.name for r, p in logic.fitted],
            "published": box.counts.snapshot(), "received": received.snapshot()}


