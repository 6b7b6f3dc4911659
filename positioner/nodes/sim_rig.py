"""The simulator as a rig driver (``sim``, the default): ``stage.simulator.StageSimulator``
built for the run's stage seed, with its seeded noise, behind ``nodes.rig.RigIO``.

Its readings are taken at the end of ``advance`` (the state at t_k+1 is final then), so in
realtime a sample goes out at its tick without the simulator's compute time. ``closed_loop``
is its fast path: a block of samples with the controller in the loop, in one compiled call
(``nodes.lockstep.closed_loop``), the same bits as sample by sample.
"""

from __future__ import annotations

import numpy as np

from positioner.control.controller import PositionController
from positioner.nodes.lockstep import closed_loop
from positioner.nodes.rig import Reading, RigSetup
from positioner.stage.build import built_rig
from positioner.stage.params import RigParams
from positioner.stage.simulator import StageSimulator


class SimRig:
    """The simulated rig as built for ``setup.stage_seed`` (or as ``built``: a benchmark's,
    a test's), its noise from ``setup.seed``."""

    truth = True

    def __init__(self, setup: RigSetup, built: RigParams | None = None) -> None:
        self.sim = StageSimulator(built_rig(setup.stage_seed) if built is None else built,
                                  setup.seed, np.asarray(setup.start_pose, dtype=float))
        self._next: Reading | None = None  # the readings at the sim's time, taken in advance

    def read(self, k: int, t_ns: int) -> Reading:
        r = self._next if self._next is not None else self._read()
        self._next = None
        return r

    def _read(self) -> Reading:
        s = self.sim.sample()
        return Reading(s.hall_v, s.laser_m, s.pose, s.twist)

    def write(self, currents: np.ndarray, at_ns: int) -> None:
        self.sim.command(currents, at_ns)

    def safe_state(self) -> None:
        self.sim.safe_state()

    def advance(self, t_ns: int) -> None:
        self.sim.step(t_ns)
        self._next = self._read()

    def place(self, pose: np.ndarray, t_ns: int) -> None:
        """The platen at rest at ``pose`` at ``t_ns`` (a rig would drive there; the simulation
        places it)."""
        sim = self.sim
        sim.t_ns = t_ns
        sim.q = np.asarray(pose, dtype=float).copy()
        sim.dq = np.zeros(6)
        self._next = None

    def closed_loop(self, ctl: PositionController, loop: np.ndarray, period_ns: int,
                    delay_ns: int, watchdog_ns: int, stamp: np.ndarray, hall_out: np.ndarray,
                    laser_out: np.ndarray, pose: np.ndarray, twist: np.ndarray,
                    ctl_out: np.ndarray, status: np.ndarray, flags: np.ndarray) -> None:
        """``len(stamp)`` samples of lockstep with ``ctl`` in the loop, in one compiled call:
        the samples ``read``, ``write`` and ``advance`` would take with a controller that
        answers every sample at t_k + d. ``loop``: the source's loop state
        (``nodes.lockstep``), updated; the rest: one row per sample, filled (the rows of
        ``lockstep.closed_loop``)."""
        sim, noise, n = self.sim, self.sim.noise, len(stamp)
        first = self.read(0, sim.t_ns)
        hall, laser = first.hall_v.copy(), first.laser_m.copy()
        noise_read = np.empty((n, 15))
        noise_read[:, 0:6] = noise.normal("hall.field", 6 * n).reshape(n, 6)
        noise_read[:, 6:12] = noise.normal("hall.electronics", 6 * n).reshape(n, 6)
        noise_read[:, 12:15] = noise.normal("laser", 3 * n).reshape(n, 3)
        noise_air = noise.normal("airflow", 6 * n).reshape(n, 6)
        closed_loop(n, sim.sf, sim.si, sim.tf, sim.ti, loop, ctl.buf, ctl.index, ctl.state,
                    ctl.knots, ctl.table, ctl.t0_s, period_ns, delay_ns, watchdog_ns, hall,
                    laser, noise_read, noise_air, stamp, hall_out, laser_out, pose, twist,
                    ctl_out, status, flags)
        self._next = Reading(hall, laser, sim.q, sim.dq)  # the next sample's, read already
