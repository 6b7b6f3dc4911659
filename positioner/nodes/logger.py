"""The logger node: everything under the rig into the run's MCAP file."""

from __future__ import annotations

import contextlib
import tempfile
import time
from pathlib import Path

from positioner.bus.liveliness import RouterOutage, Supervision
from positioner.bus.protocol import Bus, BusError
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.seq_stats import SeqCounts
from positioner.nodes.logger_logic import LoggerLogic
from positioner.nodes.shell import Stop, metadata_from_file, take_all
from positioner.run.config import RunConfig

FLUSH_INTERVAL_S = 1.0  # the logger's chunks reach the file at least this often
QUIET_S = 0.3  # after run_end the logger closes once nothing arrived for this long ...
COUNTED = ("controller", "calibrator")  # ... and these nodes, if there, sent node_counts,
COUNTS_WAIT_S = 3.0  # ... for this long at most
STOP_DRAIN_S = 3.0  # stopped, it takes what is still on its way for this long at most


def run_logger(bus: Bus, cfg: RunConfig) -> dict[str, SeqCounts]:
    """Records everything under the rig into ``run.out`` until the run ends (and the nodes
    still there have said what they published). A stretch without the router is an event in
    the recording when it is back; a file it cannot write (a full disk) ends the node with
    a ``fault`` event on the bus and a :class:`RecordingError`, the ``.part`` left readable
    up to its last complete chunk."""
    cfg.require_node("logger")
    assert cfg.run.out is not None
    stop = Stop()
    # batches whole: a block of samples goes into the file in one go, not message by message
    sub = bus.subscribe("**", capacity=1 << 16, batches=True)
    logic = LoggerLogic(cfg.run.out, cfg.logger.epoch_ns or time.time_ns(),
                        metadata_from_file(cfg.logger.metadata), FLUSH_INTERVAL_S)
    logic.report_to = cfg.logger.report_to
    token = bus.token("logger")
    sup = Supervision(bus, cfg.launch.parent)
    outage = RouterOutage(bus)
    published = events.Counts()  # the logger's own events (a router outage)
    ended_at: float | None = None
    stopping_at: float | None = None
    last_rx = time.monotonic()
    counted: set[str] = set()
    try:
        while True:
            got = take_all(sub)  # what is queued, in one go
            now = time.monotonic()
            if got:
                last_rx = now
                for x in got:
                    if ch.batched(x.key) is not None:
                        logic.on_batch(x.key, x.payload)
                        continue
                    logic.on_message(x.key, x.payload)
                    if x.key.endswith("/events"):
                        kind, node, _ = events.kind_of(x.payload)
                        if kind == events.Kind.RUN_END:
                            ended_at = now
                        elif kind == events.Kind.NODE_COUNTS:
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
            if not got and ended_at is not None and now - ended_at > QUIET_S and (
                    now - ended_at > COUNTS_WAIT_S or not (sup.alive & set(COUNTED)) - counted):
                break
        token.close()
        if published.snapshot():  # what it put on the bus itself, written straight in
            logic.on_message(ch.key(bus.rig, ch.EVENTS), events.node_counts(
                logic.last_stamp_ns, "logger", published, events.Counts()))
        return logic.close()
    except OSError as e:  # the recording cannot be written (a full disk): it stops here
        token.close()
        raise _cannot_write(bus, logic, e, cfg.logger.rescue_dir) from None
    except BaseException:
        token.close()
        logic.close()
        raise


class RecordingError(RuntimeError):
    """The logger cannot write its recording; the message is one line."""


def _cannot_write(bus: Bus, logic: LoggerLogic, e: OSError,
                  rescue_dir: Path | None) -> RecordingError:
    """The logger's end when its file cannot be written: the chunk the file did not take goes
    to a recording of its own in ``rescue_dir`` (so a full disk costs no message the logger
    had), the ``fault`` event (with what it had received per channel, and where the rest is)
    on the bus, and the error. The ``.part`` ends at its last whole chunk."""
    writer = logic.writer
    part = writer.part_path
    why = e.strerror or str(e)
    received = {ch.split_key(t)[1]: s["count"] for t, s in writer.stats().items()}
    rescued = ""
    if writer.pending():
        where = Path(rescue_dir or tempfile.gettempdir())
        name = writer.path.stem + ".rescued.mcap"
        try:
            path, n = writer.rescue(where / name, {"rescued": {
                "recording": str(writer.path), "reason": why,
                "note": "the messages the recording's disk refused, after its last chunk"}})
        except OSError as again:
            rescued = f"; {writer.pending()} messages lost ({again.strerror or again})"
        else:
            rescued = f"; the {n} messages after it are in {path}"
    with contextlib.suppress(OSError):  # the file closed; what it refused is counted above
        writer.abort()
    try:
        bus.put(ch.EVENTS, events.event(logic.last_stamp_ns, "logger", events.Kind.FAULT, {
            "reason": f"cannot write {part}: {why}", "action": "stopped recording",
            "received": received, "rescued": rescued.removeprefix("; ")}))
    except BusError:
        pass
    return RecordingError(f"logger: cannot write {part}: {why}; recording stopped, the file "
                          f"is readable up to its last complete chunk{rescued}")


