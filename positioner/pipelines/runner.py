"""Runs: what to run (experiment or suite, seed, decoder), the run's metadata, and the
in-process runner that drives the node logic over the in-memory bus in lockstep.

A suite is one recording: its experiments run back to back on one sample clock, each
between an ``experiment_start`` and an ``experiment_end`` event. Between two experiments the
simulated stage is re-homed to the next start pose (the rig would drive there; the
simulation places it) and the controller is started afresh.
"""

from __future__ import annotations

import datetime as _dt
import json
import platform
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from positioner import __version__
from positioner.calibration.record import CalibrationRecord, datasheet_record
from positioner.control.controller import ControllerConfig
from positioner.datasets import channels as ch
from positioner.stage.build import built_rig
from positioner.stage.params import NOMINAL, RigParams

from . import events
from .bus import MemoryBus, MemoryHub
from .calibrator import CalibratorLogic
from .control_node import ControllerLogic
from .experiments import Experiment
from .logger import LoggerLogic
from .schedule import Schedule, load_run
from .source import SimSource, SourceConfig


@dataclass(frozen=True)
class RunSpec:
    target: str  # experiment or suite name, or a TOML path
    seed: int = 0
    decoder: str = "quadrature"
    duration_s: float | None = None
    rig: str = ch.DEFAULT_RIG
    out: Path | None = None
    truth: bool = True
    mode: str = "in-process"
    stage_seed: int = 0  # the simulated build (stage.build)
    # a suite that asks for it begins with the calibration scan (no record was given)
    calibrate_first: bool = False

    def experiments(self) -> tuple[str, list[Experiment]]:
        return load_run(self.target, self.duration_s, self.calibrate_first)

    def output_path(self, name: str, runs_dir: Path = Path("runs")) -> Path:
        if self.out is not None:
            return Path(self.out)
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        return runs_dir / f"{name}-{stamp}.mcap"


@dataclass
class RunResult:
    path: Path
    name: str
    experiments: list[str]
    sim_s: float
    wall_s: float
    stats: dict[str, Any] = field(default_factory=dict)
    fitted: list[Path] = field(default_factory=list)  # records written by the run's fits

    @property
    def speed(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


def run_metadata(spec: RunSpec, name: str, exps: list[Experiment],
                 calibration: CalibrationRecord, nodes: list[str],
                 start_ns: int) -> dict[str, dict[str, str]]:
    config = {"seed": str(spec.seed), "decoder": spec.decoder, "mode": spec.mode,
              "rig": spec.rig, "truth": str(spec.truth).lower(),
              "stage_seed": str(spec.stage_seed),
              "duration_s": "" if spec.duration_s is None else str(spec.duration_s)}
    return {
        "run": {"experiment": name, "experiments": json.dumps([e.name for e in exps]),
                "package_version": __version__, "host": socket.gethostname(),
                "python": platform.python_version(),
                "start_time": _dt.datetime.fromtimestamp(start_ns / 1e9, _dt.timezone.utc)
                .isoformat(), "start_ns": str(start_ns), "nodes": json.dumps(nodes)},
        "config": config,
        "calibration": {"name": calibration.name,
                        "record": json.dumps(calibration.to_dict())},
    }


def run_in_process(spec: RunSpec, *, design: RigParams = NOMINAL,
                   calibration: CalibrationRecord | None = None,
                   record_out: Path | None = None, records_dir: Path | None = None,
                   progress: Callable[[float, float], None] | None = None,
                   status: Callable[[str], None] | None = None) -> RunResult:
    """Source, controller, calibrator and logger logic over one in-memory bus, in lockstep.

    The simulator runs the rig as built for ``spec.stage_seed``; the controller and the
    calibrator know only ``design`` and the calibration record (the datasheet record unless
    one is given). A calibration scan in the run is fitted when it ends, and the experiments
    after it run on the fit (written to ``record_out``, or into ``records_dir``)."""
    name, exps = spec.experiments()
    record = calibration or datasheet_record(spec.rig, design)
    path = spec.output_path(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    start_ns = time.time_ns()
    hub = MemoryHub()
    nodes = ["source", "controller", "calibrator", "logger"]
    meta = run_metadata(spec, name, exps, record, nodes, start_ns)
    logger = LoggerLogic(path, start_ns, meta)
    log_bus, src_bus, ctl_bus, cal_bus = (MemoryBus(spec.rig, hub) for _ in range(4))
    everything = log_bus.subscribe("**", capacity=1 << 16)
    to_ctl = ctl_bus.subscribe("sensors/*")
    to_src = src_bus.subscribe(ch.CURRENTS)
    to_cal = cal_bus.subscribe("**", capacity=1 << 16)
    calibrator = CalibratorLogic(spec.rig, record, design, recording=str(path),
                                 stage_seed=spec.stage_seed, out=record_out,
                                 records_dir=records_dir, progress=status)
    pubs: dict[str, Any] = {}

    def put(bus: MemoryBus, out: list[tuple[ch.Channel, bytes]]) -> None:
        for channel, payload in out:
            key = (id(bus), channel.suffix)
            p = pubs.get(key)  # type: ignore[call-overload]
            if p is None:
                p = pubs[key] = bus.publisher(channel)  # type: ignore[index]
            p.put(payload)

    def drain_logger() -> None:
        for m in everything.drain():
            logger.on_message(m.key, m.payload)

    def drain_calibrator() -> None:
        for m in to_cal.drain():
            put(cal_bus, calibrator.on_message(m.key, m.payload))

    schedule = Schedule(exps, int(round(design.sample_period_s * 1e9)))
    total = schedule.simulated_s
    wall0 = time.perf_counter()
    source = SimSource(built_rig(spec.stage_seed), SourceConfig(seed=spec.seed,
                                                                truth=spec.truth),
                       np.asarray(exps[0].start))
    put(cal_bus, [(ch.CALIBRATION, calibrator.record_payload())])
    config = ControllerConfig(decoder=spec.decoder)
    done = 0.0
    try:
        for slot in schedule.slots:
            put(src_bus, source.begin(slot))
            if calibrator.record is not record:  # a scan was fitted: decode with its record
                record = calibrator.record
                put(ctl_bus, [(ch.EVENTS, events.event(
                    slot.t0_ns, "controller", events.CALIBRATION_LOADED,
                    {"name": record.name, "decoder": spec.decoder, "from": "calibrator"}))])
            ctl = ControllerLogic.for_slot(design, record.params(spec.decoder), slot, config)
            for k in range(slot.samples):
                put(src_bus, source.sample())
                for m in to_ctl.drain():
                    put(ctl_bus, ctl.on_sensor(m.key, m.payload))
                for m in to_src.drain():
                    put(src_bus, source.command(m.payload))
                put(src_bus, source.advance())
                if k % 100 == 99:
                    drain_logger()
                    drain_calibrator()
                    if progress is not None:
                        progress(done + (k + 1) * 1e-3, total)
            put(src_bus, source.end(slot))
            drain_calibrator()  # fits a scan that just ended
            drain_logger()
            done += slot.experiment.duration_s
        put(src_bus, source.finish())
    finally:
        drain_logger()
        stats = logger.close()
        for b in (log_bus, src_bus, ctl_bus, cal_bus):
            b.close()
    wall = time.perf_counter() - wall0
    return RunResult(path, name, [e.name for e in exps], total, wall, stats,
                     fitted=[p for _, p in calibrator.fitted if p is not None])
