"""A rig driver that is not the simulator's: the stage model of ``stage.simulator`` driven
through its public array API, one call per read, write and step, as a lab's driver would
drive its DAQ. It reads when the sample is due (no reading taken ahead), has no truth to
publish and cannot place the platen; it counts what it was asked to do."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from positioner.nodes.rig import Reading, RigSetup
from positioner.stage.build import built_rig
from positioner.stage.simulator import StageSimulator


class StageRig:
    truth = False
    opened: ClassVar[list[StageRig]] = []  # every one opened in this process, for the tests

    def __init__(self, setup: RigSetup) -> None:
        StageRig.opened.append(self)
        self.sim = StageSimulator(built_rig(setup.stage_seed), setup.seed,
                                  np.asarray(setup.start_pose, dtype=float))
        self.reads = self.writes = self.safe_states = 0
        self.closed = False

    def read(self, k: int, t_ns: int) -> Reading:
        if t_ns != self.sim.t_ns:
            raise AssertionError(f"sample {k} read at {t_ns} ns, the rig is at {self.sim.t_ns}")
        self.reads += 1
        s = self.sim.sample()
        return Reading(s.hall_v, s.laser_m)

    def write(self, currents: np.ndarray, at_ns: int) -> None:
        self.writes += 1
        self.sim.command(currents, at_ns)

    def safe_state(self) -> None:
        self.safe_states += 1
        self.sim.safe_state()

    def advance(self, t_ns: int) -> None:
        self.sim.step(t_ns)

    def close(self) -> None:
        self.closed = True
