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
from positioner.calibration.record import nominal_record_params, to_record
from positioner.control.controller import ControllerConfig
from positioner.datasets import channels as ch
from positioner.datasets.codec import encode_json
from positioner.sensing.params import DecoderParams
from positioner.stage.params import NOMINAL, RigParams

from .bus import MemoryBus, MemoryHub
from .control_node import ControllerLogic
from .experiments import Experiment
from .schedule import Schedule, load_run
from .logger import LoggerLogic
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

    def experiments(self) -> tuple[str, list[Experiment]]:
        return load_run(self.target, self.duration_s)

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

    @property
    def speed(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


def run_metadata(spec: RunSpec, name: str, exps: list[Experiment], calibration: DecoderParams,
                 nodes: list[str], start_ns: int) -> dict[str, dict[str, str]]:
    config = {"seed": str(spec.seed), "decoder": spec.decoder, "mode": spec.mode,
              "rig": spec.rig, "truth": str(spec.truth).lower(),
              "duration_s": "" if spec.duration_s is None else str(spec.duration_s)}
    return {
        "run": {"experiment": name, "experiments": json.dumps([e.name for e in exps]),
                "package_version": __version__, "host": socket.gethostname(),
                "python": platform.python_version(),
                "start_time": _dt.datetime.fromtimestamp(start_ns / 1e9, _dt.timezone.utc)
                .isoformat(), "start_ns": str(start_ns), "nodes": json.dumps(nodes)},
        "config": config,
        "calibration": {"record": json.dumps(to_record(calibration, spec.rig))},
    }


def run_in_process(spec: RunSpec, *, rig_params: RigParams = NOMINAL,
                   calibration: DecoderParams | None = None,
                   progress: Callable[[float, float], None] | None = None) -> RunResult:
    """Source, controller and logger logic over one in-memory bus, in lockstep."""
    name, exps = spec.experiments()
    calibration = calibration or nominal_record_params(rig_params)
    path = spec.output_path(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    start_ns = time.time_ns()
    hub = MemoryHub()
    nodes = ["source", "controller", "logger"]
    meta = run_metadata(spec, name, exps, calibration, nodes, start_ns)
    logger = LoggerLogic(path, start_ns, meta)
    log_bus, src_bus, ctl_bus = (MemoryBus(spec.rig, hub) for _ in range(3))
    everything = log_bus.subscribe("**", capacity=1 << 16)
    to_ctl = ctl_bus.subscribe("sensors/*")
    to_src = src_bus.subscribe(ch.CURRENTS)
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

    schedule = Schedule(exps, int(round(rig_params.sample_period_s * 1e9)))
    total = schedule.simulated_s
    wall0 = time.perf_counter()
    source = SimSource(rig_params, SourceConfig(seed=spec.seed, truth=spec.truth),
                       np.asarray(exps[0].start))
    put(src_bus, [(ch.CALIBRATION, encode_json(to_record(calibration, spec.rig)
                                                | {"stamp_ns": 0}))])
    done = 0.0
    try:
        for slot in schedule.slots:
            put(src_bus, source.begin(slot))
            ctl = ControllerLogic.for_slot(rig_params, calibration, slot,
                                           ControllerConfig(decoder=spec.decoder))
            for k in range(slot.samples):
                put(src_bus, source.sample())
                for m in to_ctl.drain():
                    put(ctl_bus, ctl.on_sensor(m.key, m.payload))
                for m in to_src.drain():
                    put(src_bus, source.command(m.payload))
                put(src_bus, source.advance())
                if k % 100 == 99:
                    drain_logger()
                    if progress is not None:
                        progress(done + (k + 1) * 1e-3, total)
            put(src_bus, source.end(slot))
            drain_logger()
            done += slot.experiment.duration_s
        put(src_bus, source.finish())
    finally:
        drain_logger()
        stats = logger.close()
        for b in (log_bus, src_bus, ctl_bus):
            b.close()
    wall = time.perf_counter() - wall0
    return RunResult(path, name, [e.name for e in exps], total, wall, stats)
