"""The sample schedule of a run: which experiment a sample belongs to, and when it starts.

A suite runs its experiments back to back on one source clock with a short pause between
them. Source and controller each build the same schedule from the same experiment list, so
the controller knows which trajectory a sample's stamp belongs to without relying on the
order in which events and samples cross the network.
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass

from positioner.datasets.segments import CALIBRATION_FIGURE
from positioner.run.experiments import (
    CALIBRATION_SCAN,
    Experiment,
    Suite,
    SuiteDurationError,
    load_experiment,
)

GAP_NS = 100_000_000  # source-clock pause between two experiments of a suite


@dataclass(frozen=True)
class Slot:
    index: int
    experiment: Experiment
    t0_ns: int  # first sample's stamp
    samples: int


class Schedule:
    def __init__(self, experiments: list[Experiment], period_ns: int) -> None:
        if not experiments:
            raise ValueError("a run needs at least one experiment")
        self.period_ns = period_ns
        self.slots: list[Slot] = []
        t = 0
        for i, e in enumerate(experiments):
            n = int(round(e.duration_s * 1e9 / period_ns))
            self.slots.append(Slot(i, e, t, n))
            t += n * period_ns + GAP_NS
        self._starts = [s.t0_ns for s in self.slots]

    @property
    def total_samples(self) -> int:
        return sum(s.samples for s in self.slots)

    @property
    def simulated_s(self) -> float:
        return sum(s.experiment.duration_s for s in self.slots)

    def slot_at(self, stamp_ns: int) -> Slot:
        return self.slots[max(0, bisect_right(self._starts, stamp_ns) - 1)]


def load_run(target: str, duration_s: float | None = None,
             calibrate_first: bool = False) -> tuple[str, list[Experiment]]:
    """Experiments of a target (name or TOML path of an experiment or suite). With
    ``calibrate_first``, a suite that asks for it (``calibrate_first = true``) begins with the
    calibration scan."""
    try:
        loaded = load_experiment(target, duration_s)
    except SuiteDurationError:  # said in the words of the run's option
        raise ValueError(f"--duration applies to one experiment, not the suite {target!r}"
                         ) from None
    if isinstance(loaded, Suite):
        exps = loaded.load()
        if calibrate_first and loaded.calibrate_first:
            scan = load_experiment(CALIBRATION_SCAN)
            assert not isinstance(scan, Suite)
            exps = [scan, *exps]
        return loaded.name, exps
    return loaded.name, [loaded]


def asks_to_calibrate(target: str) -> bool:
    """Whether a target is a suite that begins with the calibration scan when uncalibrated."""
    loaded = load_experiment(target)
    return isinstance(loaded, Suite) and loaded.calibrate_first


def is_scan(experiment: Experiment) -> bool:
    """Whether an experiment is a calibration scan (the calibrator fits when it ends)."""
    return CALIBRATION_FIGURE in experiment.figures
