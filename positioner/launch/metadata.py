"""A run's metadata (the MCAP ``run``, ``config`` and ``calibration`` records) and its result."""

from __future__ import annotations

import datetime as _dt
import json
import platform
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from positioner import __version__
from positioner.calibration.record import CalibrationRecord
from positioner.datasets.seq_stats import SeqCounts
from positioner.run.config import RunSpec
from positioner.run.experiments import Experiment

if TYPE_CHECKING:
    from positioner.analysis.report import Report


@dataclass
class RunResult:
    path: Path
    name: str
    experiments: list[str]
    sim_s: float
    wall_s: float
    # per topic: count, gaps, missing, first and last seq (RunWriter.stats)
    stats: dict[str, SeqCounts] = field(default_factory=dict)
    fitted: list[Path] = field(default_factory=list)  # records written by the run's fits
    # the logger's report of the recording (what its metrics record holds), for the summary
    report: Report | None = None

    @property
    def speed(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


def run_metadata(spec: RunSpec, name: str, exps: list[Experiment],
                 calibration: CalibrationRecord, nodes: list[str],
                 start_ns: int, loop_link: str | None = None,
                 publish_batch: int | None = None) -> dict[str, dict[str, str]]:
    config = {"seed": str(spec.seed), "decoder": spec.decoder, "mode": spec.mode,
              "rig": spec.rig, "truth": str(spec.truth).lower(),
              "stage_seed": str(spec.stage_seed), "rig_driver": spec.rig_driver,
              "duration_s": "" if spec.duration_s is None else str(spec.duration_s)}
    if loop_link is not None:  # a run of node processes: the loop's link between them
        config["loop_link"] = loop_link
    if publish_batch is not None:  # ... and the samples per put on the bus
        config["publish_batch"] = str(publish_batch)
    return {
        "run": {"experiment": name, "experiments": json.dumps([e.name for e in exps]),
                "package_version": __version__, "host": socket.gethostname(),
                "python": platform.python_version(),
                "start_time": _dt.datetime.fromtimestamp(start_ns / 1e9, _dt.UTC)
                .isoformat(), "start_ns": str(start_ns), "nodes": json.dumps(nodes)},
        "config": config,
        "calibration": {"name": calibration.name,
                        "record": json.dumps(calibration.to_dict())},
    }
