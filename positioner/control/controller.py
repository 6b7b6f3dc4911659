"""The 1 kHz position controller: voltages -> pose estimate -> six loops -> phase currents.

This is the logic of the controller node, with an explicit ``step`` that tests call without
a bus. It works from sensor voltages through the calibration, never from the simulator's
truth (DESIGN.md section 5), and from its own model of the rig.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from positioner.sensing.common import DecodedPose
from positioner.sensing.paper import PaperDecoder
from positioner.sensing.params import DecoderParams
from positioner.sensing.quadrature import QuadratureDecoder
from positioner.stage.dynamics import axis_coefficients
from positioner.stage.params import RigParams

from .allocation import Allocator
from .leadlag import PAPER_DESIGNS, ControllerBank, LeadLagDesign
from .observer import ObserverTuning, PlanarObserver
from .trajectory import Trajectory

DECODERS = ("paper", "quadrature")
ESTIMATORS = ("none", "kalman")


@dataclass(frozen=True)
class ControllerConfig:
    decoder: str = "quadrature"
    # "auto": the paper's system has no estimator; the better decoder runs with the filter
    estimator: str = "auto"
    feedforward: bool = False  # M * a_ref on x, y (not in the paper)
    designs: tuple[LeadLagDesign, ...] = PAPER_DESIGNS
    # scale of the tilt loops' gains (eqs. 15-16). 1 is the paper. On the stated inertias
    # eq. 16 has 9 deg of phase margin at the modelled 0.2 ms delay and none beyond ~0.45 ms:
    # a loop with more sample-to-command latency (realtime over Zenoh, ~0.8 ms here) needs
    # ~0.3 (phi: 24 deg at 0.9 ms, theta 40 deg).
    tilt_gain: float = 1.0
    # observer tuning (m, m, rad noise; N, N, N m force walk per sample)
    meas_sigma: tuple[float, float, float] = (4e-6, 4e-6, 8e-5)
    force_walk: tuple[float, float, float] = (2e-3, 2e-3, 2e-5)

    def __post_init__(self) -> None:
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder {self.decoder!r}: choose one of {', '.join(DECODERS)}")
        if self.estimator not in (*ESTIMATORS, "auto"):
            raise ValueError(f"estimator {self.estimator!r}: choose one of none, kalman, auto")
        if not 0.05 <= self.tilt_gain <= 2.0:
            raise ValueError(f"tilt gain {self.tilt_gain:g}: allowed 0.05 to 2")

    @property
    def uses_observer(self) -> bool:
        if self.estimator == "auto":
            return self.decoder == "quadrature"
        return self.estimator == "kalman"


@dataclass(frozen=True)
class ControlOutput:
    decoded: DecodedPose  # the decoder's raw pose
    estimate: np.ndarray  # (6,) the pose the loops act on
    setpoint: np.ndarray  # (6,)
    wrench: np.ndarray  # (6,) controller outputs
    currents: np.ndarray  # (9,)
    saturated: bool


class PositionController:
    def __init__(self, model: RigParams, calibration: DecoderParams, trajectory: Trajectory,
                 config: ControllerConfig = ControllerConfig(),
                 start_pose: np.ndarray | None = None) -> None:
        self.model = model
        self.config = config
        self.trajectory = trajectory
        start = trajectory.at(0.0)[0] if start_pose is None else np.asarray(start_pose, float)
        dec = PaperDecoder if config.decoder == "paper" else QuadratureDecoder
        self.decoder = dec(calibration, start_pose=start)
        designs = tuple(replace(d, gain=d.gain * config.tilt_gain) if i in (3, 4) else d
                        for i, d in enumerate(config.designs))
        self.bank = ControllerBank(designs)
        self.allocator = Allocator(model)
        inertia, _, damping = axis_coefficients(model)
        self.inertia = inertia
        self.observer: PlanarObserver | None = None
        if config.uses_observer:
            tunings = tuple(ObserverTuning(s, w) for s, w in zip(config.meas_sigma,
                                                                 config.force_walk))
            self.observer = PlanarObserver((inertia[0], inertia[1], inertia[5]),
                                           (damping[0], damping[1], damping[5]),
                                           model.sample_period_s, model.command_delay_s,
                                           tunings)  # type: ignore[arg-type]
            self.observer.reset(start)
        self._saturated = np.zeros(6, dtype=bool)
        self.capture_offset: np.ndarray | None = None

    def step(self, t_s: float, hall_v: np.ndarray, laser_m: np.ndarray) -> ControlOutput:
        decoded = self.decoder.decode(hall_v, laser_m)
        est = decoded.pose if self.observer is None else self.observer.update(decoded.pose)
        ref, _, acc = self.trajectory.at(t_s)
        if self.capture_offset is None:
            # bumpless capture: the loops take over the platen where the decoder finds it
            # and run the experiment relative to that; with a decoder's cyclic error the
            # found pose differs from the true start by that error, and a jump of the
            # reference by it would saturate the armatures on the first sample.
            self.capture_offset = est - ref
        ref = ref + self.capture_offset
        err = ref - est
        err[5] = math.remainder(err[5], 2.0 * math.pi)
        wrench = self.bank.step(err, self._saturated)
        if self.config.feedforward:
            wrench = wrench.copy()
            wrench[0] += self.inertia[0] * acc[0]
            wrench[1] += self.inertia[1] * acc[1]
            wrench[5] += self.inertia[5] * acc[5]
        currents, clipped = self.allocator.currents(est, wrench)
        if clipped:
            achieved = self.allocator.geometry.wrench(est, currents)
            self._saturated = np.abs(achieved - wrench) > 1e-9 * (1.0 + np.abs(wrench))
        else:
            achieved = wrench
            self._saturated[:] = False
        if self.observer is not None:
            self.observer.predict(achieved)
        return ControlOutput(decoded, est, ref, wrench, currents, clipped)
