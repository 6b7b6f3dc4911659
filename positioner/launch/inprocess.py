"""The in-process runner: source, controller, calibrator and logger in one process, the
lockstep schedule in blocks of samples (on the simulator one compiled call each), recorded in
bulk.

A suite is one recording: its experiments run back to back on one sample clock, each
between an ``experiment_start`` and an ``experiment_end`` event. Between two experiments the
simulated stage is re-homed to the next start pose (the rig would drive there; the
simulation places it) and the controller is started afresh.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from positioner.calibration.record import CalibrationRecord, datasheet_record
from positioner.control.controller import (
    COMMAND,
    HALTED,
    O_EST,
    ControllerConfig,
    PositionController,
)
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.launch.metadata import RunResult, run_metadata
from positioner.nodes.calibrator_logic import CalibratorLogic
from positioner.nodes.controller_logic import fault_event
from positioner.nodes.encoders import ENCODERS
from positioner.nodes.logger_logic import LoggerLogic
from positioner.nodes.rig import RigFactory, RigSetup, close_rig, open_rig
from positioner.nodes.source_logic import Block, SourceConfig, SourceLogic
from positioner.run.config import RunSpec
from positioner.run.experiments import Experiment
from positioner.run.schedule import Schedule, is_scan
from positioner.stage.params import NOMINAL, RigParams

BLOCK_SAMPLES = 2000  # samples per compiled call of the in-process loop (2 s simulated)


class _Recorder(threading.Thread):
    """Encodes and writes the run's messages in the order they are handed over, in its own
    thread, so a block is recorded while the compiled loop runs the next one."""

    def __init__(self, logger: LoggerLogic, rig: str, truth: bool) -> None:
        super().__init__(daemon=True, name="in-process-recorder")
        self.logger, self.rig, self.truth = logger, rig, truth
        self.queue: queue.Queue[Block | list[tuple[ch.Channel, bytes]] | None] = \
            queue.Queue(maxsize=4)
        self.error: BaseException | None = None
        self.start()

    def put(self, item: Block | list[tuple[ch.Channel, bytes]]) -> None:
        if self.error is not None:
            raise self.error
        self.queue.put(item)

    def close(self) -> None:
        self.queue.put(None)
        self.join()
        if self.error is not None:
            raise self.error

    def run(self) -> None:
        while True:
            item = self.queue.get()
            if item is None:
                return
            if self.error is not None:
                continue  # keep draining so the producer never blocks
            try:
                if isinstance(item, Block):
                    self._block(item)
                else:
                    self._messages(item)
                self.logger.tick()
            except BaseException as e:  # noqa: BLE001 - handed to the producer
                self.error = e

    def _rows(self, c: ch.Channel, stamp: np.ndarray, seq: np.ndarray,
              arrays: dict[str, np.ndarray]) -> None:
        rows = ENCODERS[c].rows(stamp, seq, arrays)
        self.logger.on_rows(ch.key(self.rig, c), rows, stamp, seq)

    def _messages(self, out: list[tuple[ch.Channel, bytes]]) -> None:
        for c, payload in out:
            self.logger.on_message(ch.key(self.rig, c), payload)

    def _block(self, b: Block) -> None:
        """A block's messages, encoded from its arrays (one numpy pass per channel; the
        encoder table of ``nodes.encoders``, as the nodes' per-sample messages)."""
        arrays = b.arrays()
        for c in (ch.HALL, ch.LASER, *((ch.TRUTH,) if self.truth else ())):
            self._rows(c, b.stamp, b.seq, arrays)
        ok = b.status == COMMAND
        if ok.any():
            answers = {"control": b.ctl[ok]}
            for c in (ch.CURRENTS, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH):
                self._rows(c, b.stamp[ok], b.seq[ok], answers)
        for i in np.flatnonzero(~ok & (b.status != HALTED)):  # the controller's faults
            self._messages([(ch.EVENTS, fault_event(int(b.status[i]), int(b.stamp[i]),
                                                    int(b.seq[i]), b.ctl[i, O_EST:O_EST + 6]))])
        self._messages(b.out)


class _Accounts:
    """What each node of the in-process run published and received per channel, as the
    Zenoh nodes count theirs (``events.Counts``)."""

    def __init__(self, truth: bool) -> None:
        self.truth = truth
        self.src_pub, self.src_rx = events.Counts(), events.Counts()
        self.ctl_pub, self.ctl_rx = events.Counts(), events.Counts()
        self.cal_pub, self.cal_rx = events.Counts(), events.Counts()

    def block(self, b: Block, scan: bool) -> None:
        """A block's samples (to the controller, and to the calibrator during a scan), the
        controller's answers and faults, and the source's events and status."""
        n = len(b.seq)
        ok = b.status == COMMAND
        answered = int(ok.sum())
        for c in (ch.HALL, ch.LASER, *((ch.TRUTH,) if self.truth else ())):
            self.src_pub.add(c.suffix, n)
        for c in (ch.HALL, ch.LASER):
            self.ctl_rx.add(c.suffix, n)
            if scan:
                self.cal_rx.add(c.suffix, n)
        for c in (ch.CURRENTS, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH):
            self.ctl_pub.add(c.suffix, answered)
        self.ctl_pub.add(ch.EVENTS.suffix, int((~ok & (b.status != HALTED)).sum()))
        self.src_rx.add(ch.CURRENTS.suffix, answered)
        self.src_pub.out(b.out)


def run_in_process(spec: RunSpec, *, design: RigParams = NOMINAL,
                   calibration: CalibrationRecord | None = None,
                   record_out: Path | None = None, records_dir: Path | None = None,
                   progress: Callable[[float, float], None] | None = None,
                   status: Callable[[str], None] | None = None,
                   controller: ControllerConfig | None = None,
                   rig_factory: RigFactory | None = None, catalog: bool = True) -> RunResult:
    """Source, controller, calibrator and logger in this process, in lockstep: each
    experiment runs in blocks of samples through the compiled loop (``lockstep``) and is
    written to the recording in bulk.

    The rig is ``spec.rig_driver``'s (``nodes.rig``): by default the simulator, which runs
    the rig as built for ``spec.stage_seed`` in compiled blocks; the controller and the
    calibrator know only ``design`` and the calibration record (the datasheet record unless
    one is given). A calibration scan in the run is fitted when it ends, and the experiments
    after it run on the fit (written to ``record_out``, or into ``records_dir``).

    ``controller`` sets the loops (gains, estimator; its decoder is ``spec.decoder``'s), by
    default the paper's; ``rig_factory`` opens the rig instead of ``spec.rig_driver``'s
    driver (a study's simulator built with its own tolerances and noise); ``catalog`` False
    leaves the recording out of the catalog beside it (a scratch recording).

    The recording's accounting is a Zenoh run's: the source's ``run_end`` says what it
    published and received per channel, then the controller's and the calibrator's
    ``node_counts``."""
    name, exps = spec.experiments()
    period_ns = int(round(design.sample_period_s * 1e9))
    setup = RigSetup(spec.seed, spec.stage_seed, tuple(exps[0].start), period_ns)
    rig = open_rig(spec.rig_driver, setup) if rig_factory is None else rig_factory(setup)
    config = replace(controller or ControllerConfig(), decoder=spec.decoder)
    try:
        return _run(spec, name, exps, SourceLogic(rig, SourceConfig(truth=spec.truth), design),
                    design, calibration, record_out, records_dir, progress, status, config,
                    catalog)
    finally:
        close_rig(rig)


def _run(spec: RunSpec, name: str, exps: list[Experiment], source: SourceLogic,
         design: RigParams, calibration: CalibrationRecord | None, record_out: Path | None,
         records_dir: Path | None, progress: Callable[[float, float], None] | None,
         status: Callable[[str], None] | None, config: ControllerConfig,
         catalog: bool = True) -> RunResult:
    record = calibration or datasheet_record(spec.rig, design)
    path = spec.output_path(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    start_ns = time.time_ns()
    nodes = ["source", "controller", "calibrator", "logger"]
    logger = LoggerLogic(path, start_ns, run_metadata(spec, name, exps, record, nodes,
                                                      start_ns))
    logger.catalog = catalog
    log = _Recorder(logger, spec.rig, source.truth)
    calibrator = CalibratorLogic(spec.rig, record, design, recording=str(path),
                                 stage_seed=spec.stage_seed, out=record_out,
                                 records_dir=records_dir, progress=status)
    events_key = ch.key(spec.rig, ch.EVENTS)
    schedule = Schedule(exps, source.period_ns)
    total = schedule.simulated_s
    wall0 = time.perf_counter()
    counts = _Accounts(source.truth)
    log.put(counts.cal_pub.out([(ch.CALIBRATION, calibrator.record_payload())]))
    done = 0.0
    try:
        for slot in schedule.slots:
            begin = source.begin(slot)
            log.put(counts.src_pub.out(begin))
            scan = is_scan(slot.experiment)
            if scan:
                counts.cal_rx.add(ch.EVENTS.suffix)
                calibrator.on_message(events_key, begin[0][1])
            if calibrator.record is not record:  # a scan was fitted: decode with its record
                record = calibrator.record
                log.put(counts.ctl_pub.out([(ch.EVENTS, events.event(
                    slot.t0_ns, "controller", events.Kind.CALIBRATION_LOADED,
                    {"name": record.name, "decoder": spec.decoder, "from": "calibrator"}))]))
            ctl = PositionController(design, record.params(spec.decoder),
                                     slot.experiment.trajectory(), config,
                                     np.asarray(slot.experiment.start), t0_s=slot.t0_ns * 1e-9)
            for k0 in range(0, slot.samples, BLOCK_SAMPLES):
                n = min(BLOCK_SAMPLES, slot.samples - k0)
                block = source.run_block(ctl, n)
                counts.block(block, scan)
                log.put(block)
                if scan:
                    arrays = block.arrays()
                    calibrator.add_columns(
                        ENCODERS[ch.HALL].columns(block.stamp, block.seq, arrays),
                        ENCODERS[ch.LASER].columns(block.stamp, block.seq, arrays))
                if progress is not None:
                    progress(done + (k0 + n) * 1e-3, total)
            end = source.end(slot)
            log.put(counts.src_pub.out(end))
            if scan:  # fits the scan that just ended
                counts.cal_rx.add(ch.EVENTS.suffix)
                log.put(counts.cal_pub.out(calibrator.on_message(events_key, end[0][1])))
            done += slot.experiment.duration_s
        log.put(counts.src_pub.out(source.finish(counts.src_pub, counts.src_rx)))
        t_end = source.t_ns
        log.put([(ch.EVENTS, events.node_counts(t_end, "controller", counts.ctl_pub,
                                                counts.ctl_rx)),
                 (ch.EVENTS, events.node_counts(t_end, "calibrator", counts.cal_pub,
                                                counts.cal_rx))])
    finally:
        try:
            log.close()
        finally:
            stats = logger.close()
    wall = time.perf_counter() - wall0
    return RunResult(path, name, [e.name for e in exps], total, wall, stats,
                     fitted=[p for _, p in calibrator.fitted if p is not None],
                     report=logger.report)
