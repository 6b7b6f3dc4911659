"""The 1 kHz position controller: voltages -> pose estimate -> six loops -> phase currents.

This is the logic of the controller node, with an explicit ``step`` that tests call without
a bus. It works from sensor voltages through the calibration, never from the simulator's
truth (DESIGN.md section 5), and from its own model of the rig.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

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


class ControlValues(NamedTuple):
    """``ControlOutput`` on plain floats: what ``PositionController.step_f`` returns."""

    decoded: DecodedPose
    estimate: list[float]  # 6
    setpoint: list[float]  # 6
    wrench: list[float]  # 6
    currents: list[float]  # 9
    saturated: bool


_TWO_PI = 2.0 * math.pi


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
        self._saturated = [False] * 6
        self._offset: list[float] | None = None
        # the per-sample path works on plain floats (numpy costs more than the arithmetic on
        # six values); a trajectory without ``at_f`` is sampled through ``at``
        self._at = getattr(trajectory, "at_f", None) or self._at_arrays
        self._ff = tuple(float(inertia[i]) for i in (0, 1, 5)) if config.feedforward else None

    def _at_arrays(self, t: float) -> tuple[list[float], list[float], list[float]]:
        p, v, a = self.trajectory.at(t)
        return (np.asarray(p, dtype=float).tolist(), np.asarray(v, dtype=float).tolist(),
                np.asarray(a, dtype=float).tolist())

    @property
    def capture_offset(self) -> np.ndarray | None:
        """Estimate less reference at the first sample (None before it)."""
        return None if self._offset is None else np.array(self._offset)

    def step(self, t_s: float, hall_v: np.ndarray, laser_m: np.ndarray) -> ControlOutput:
        o = self.step_f(t_s, hall_v, laser_m)
        return ControlOutput(o.decoded, np.array(o.estimate), np.array(o.setpoint),
                             np.array(o.wrench), np.array(o.currents), o.saturated)

    def step_f(self, t_s: float, hall_v: np.ndarray | list[float],
               laser_m: np.ndarray | list[float]) -> ControlValues:
        """``step`` with the results as lists of floats (readings as arrays or sequences)."""
        decoded = self.decoder.decode(hall_v, laser_m)
        pose = decoded.pose
        est = pose.tolist() if type(pose) is np.ndarray else [float(v) for v in pose]
        if self.observer is not None:
            est = self.observer.update_f(est)
        ref, _, acc = self._at(t_s)
        if self._offset is None:
            # bumpless capture: the loops take over the platen where the decoder finds it
            # and run the experiment relative to that; with a decoder's cyclic error the
            # found pose differs from the true start by that error, and a jump of the
            # reference by it would saturate the armatures on the first sample.
            self._offset = [e - r for e, r in zip(est, ref)]
        ref = [r + o for r, o in zip(ref, self._offset)]
        err = [r - e for r, e in zip(ref, est)]
        err[5] = math.remainder(err[5], _TWO_PI)
        wrench = self.bank.step_f(err, self._saturated)
        if self._ff is not None:
            mx, my, mpsi = self._ff
            wrench[0] += mx * acc[0]
            wrench[1] += my * acc[1]
            wrench[5] += mpsi * acc[5]
        currents, clipped = self.allocator.currents_f(est, wrench)
        if clipped:
            achieved = self.allocator.geometry.wrench_values(est, currents)
            self._saturated = [abs(a - w) > 1e-9 * (1.0 + abs(w))
                               for a, w in zip(achieved, wrench)]
        else:
            achieved = wrench
            self._saturated = [False] * 6
        if self.observer is not None:
            self.observer.predict_f(achieved)
        return ControlValues(decoded, est, ref, wrench, currents, clipped)
