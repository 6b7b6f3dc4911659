"""Warm-ups: the compiled kernels and the loop's first calls, done before sample 0.

numba compiles a kernel the first time it is called and caches the machine code on disk
(``positioner/__init__.py`` chooses the directory). ``warm_kernels`` calls every kernel a
run uses once on throwaway data: the first run after an install does it in one process
(``python -m positioner.nodes.warmup``, started by ``launch.warm.ensure``), not in every
node at once. ``warm_source`` and ``warm_controller`` are each node's own warm-up: they load
the kernels (and, for the controller, its Python path) so that sample 0 is answered in time.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from positioner.calibration.record import datasheet_record
from positioner.control.controller import PositionController
from positioner.control.settings import ControllerConfig
from positioner.control.trajectory import Trajectory
from positioner.datasets import channels as ch
from positioner.nodes.controller_logic import ControllerLogic
from positioner.nodes.lockstep import watchdog_due
from positioner.nodes.rig import RigSetup
from positioner.nodes.sim_rig import SimRig
from positioner.nodes.source_logic import SourceConfig, SourceLogic
from positioner.run.schedule import Schedule, Slot, load_run
from positioner.sensing.decoder import DECODERS, PaperDecoder
from positioner.sensing.params import DecoderParams
from positioner.sensing.quadrature import gauss_newton_many
from positioner.stage.field import sensor_field_many
from positioner.stage.geometry import point_gaps_many
from positioner.stage.params import NOMINAL, RigParams
from positioner.stage.simulator import StageSimulator


def warm_source() -> None:
    """Load (or, after an install, compile) the simulator's kernels and the source's
    watchdog now: a throwaway stage samples, takes a command and steps once."""
    sim = StageSimulator(NOMINAL, seed=0)
    sim.sample()
    sim.command(np.zeros(9), 200_000)
    sim.step(1_000_000)
    sim.safe_state()  # else compiled at a realtime run's first watchdog trip (0.6 s here)
    watchdog_due(0, True, 1_000_000, -1, 20_000_000)


def warm_controller(model: RigParams, calibration: DecoderParams, slot: Slot,
                    config: ControllerConfig) -> None:
    """Run a throwaway controller on a few simulated samples (first-call costs, caches)."""
    rig = SimRig(RigSetup(seed=1, start_pose=tuple(slot.experiment.start)), model)
    src = SourceLogic(rig, SourceConfig(), model)
    logic = ControllerLogic.for_slot(model, calibration, slot, config)
    for _ in range(20):
        out = src.sample()
        for c, payload in logic.on_hall(out[0][1]) + logic.on_laser(out[1][1]):
            if c is ch.CURRENTS:
                src.command(payload)
        src.advance()


def warm_kernels() -> float:
    """Run every kernel once on throwaway data (the node loops, the in-process loop, the
    calibration fits); returns the seconds it took."""
    t0 = time.perf_counter()
    warm_source()
    record = datasheet_record("sim0", NOMINAL)
    slot = Schedule(load_run("hold", 0.01)[1], 1_000_000).slots[0]
    for decoder in DECODERS:
        params = record.params(decoder)
        rig = SimRig(RigSetup(), NOMINAL)
        s = rig.read(0, 0)
        src = SourceLogic(rig, SourceConfig())
        DECODERS[decoder](params).decode(s.hall_v, s.laser_m)
        ctl = PositionController(NOMINAL, params, Trajectory(np.zeros(6), {}),
                                 ControllerConfig(decoder=decoder), np.zeros(6))
        ctl.step_status(0.0, s.hall_v, s.laser_m)
        src.begin(slot)
        src.run_block(ctl, 2)  # the in-process loop
        if decoder == "paper":  # the paper fit's expected angles, channels and pairs
            paper = PaperDecoder(params)
            paper.tracked_angles(np.zeros((1, 3)))
            n, _ = paper.norm.normalise(s.hall_v, paper.norm.vertical(s.laser_m, 0.0), 0.0)
            paper.pair_inputs(n, 0.0)
    xyp, gaps = np.zeros((1, 3)), np.full((1, 3), 4e-3)
    pts, rot, one = np.zeros((3, 2)), np.zeros(3), np.ones(1)
    sensor_field_many(xyp, gaps, pts, rot, one, one, 123.0, 0.0, 0.0)
    point_gaps_many(np.full(3, 4e-3), np.zeros((1, 3)), np.zeros(1), pts)  # the fits' gaps
    gauss_newton_many(np.zeros((1, 6)), np.ones((1, 6)), xyp, gaps, pts, rot, one, one, 123.0,
                      0.0, 0.0, 1)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"{warm_kernels():.1f}", flush=True)
    sys.exit(0)
