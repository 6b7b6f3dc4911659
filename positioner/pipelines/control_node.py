"""Logic of the controller node: pair each sample's Hall and laser payloads, run the
position controller, and return the estimate, setpoint, wrench and currents payloads.

Bad samples (NaN or out-of-range voltages, a failed decode) are not acted on: the controller
raises a ``fault`` event and sends no command, so the source's watchdog takes the stage to
its safe state.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from positioner.control.controller import ControllerConfig, PositionController
from positioner.control.trajectory import Trajectory
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec
from positioner.sensing.params import DecoderParams
from positioner.stage.params import RigParams

from . import events
from .schedule import Slot

Out = list[tuple[ch.Channel, bytes]]


class ControllerLogic:
    name = "controller"

    def __init__(self, model: RigParams, calibration: DecoderParams, trajectory: Trajectory,
                 config: ControllerConfig, start_pose: np.ndarray | None = None) -> None:
        self.controller = PositionController(model, calibration, trajectory, config, start_pose)
        self.adc_limit = model.hall.adc_range_v
        self._vmax = self.adc_limit * 1.0001
        # field values in field order (HallSample, LaserSample: stamp_ns, seq, readings)
        self._hall = codec("HallSample").values
        self._laser = codec("LaserSample").values
        self._est = codec("EstimatePose").pack
        self._set = codec("SetpointPose").pack
        self._wrench = codec("Wrench").pack
        self._currents = codec("PhaseCurrents").pack
        # seq -> [hall values, laser values], each None until it arrives
        self._pending: dict[int, list[tuple[Any, ...] | None]] = {}
        self.faults = 0
        self.halted = False
        self.commands = 0
        self.last_stamp_ns = 0

    @classmethod
    def for_slot(cls, model: RigParams, calibration: DecoderParams, slot: Slot,
                 config: ControllerConfig) -> "ControllerLogic":
        """The controller of one experiment of the schedule; its trajectory's time is the
        source clock less the experiment's first stamp."""
        return cls(model, calibration, _Shifted(slot.experiment.trajectory(), slot.t0_ns),
                   config, np.asarray(slot.experiment.start))

    def on_sensor(self, key: str, payload: bytes) -> Out:
        """A message of ``sensors/*``: route by the key's last chunk."""
        if key.endswith("/hall"):
            return self._on(0, self._hall, payload)
        return self._on(1, self._laser, payload)

    def on_hall(self, payload: bytes) -> Out:
        return self._on(0, self._hall, payload)

    def on_laser(self, payload: bytes) -> Out:
        return self._on(1, self._laser, payload)

    def _on(self, kind: int, values: Callable[[bytes], tuple[Any, ...]], payload: bytes) -> Out:
        """Pair the sample's Hall (kind 0) and laser (kind 1) messages by seq; step on the
        second to arrive."""
        try:
            msg = values(payload)
        except ValueError as e:
            self.faults += 1
            return [(ch.EVENTS, events.event(self.last_stamp_ns, self.name, events.FAULT,
                                             {"reason": str(e)}))]
        seq = int(msg[1])
        pending = self._pending
        slot = pending.get(seq)
        if slot is None:
            slot = pending[seq] = [None, None]
        slot[kind] = msg
        hall, laser = slot
        if hall is None or laser is None:
            if len(pending) > 8:  # a partner that never came: drop the oldest
                del pending[min(pending)]
            return []
        del pending[seq]
        if pending:
            for old in [s for s in pending if s < seq]:
                del pending[old]
        return self._step(hall, laser)

    def step(self, hall: dict[str, object], laser: dict[str, object]) -> Out:
        """One sample from its decoded Hall and laser messages ({field: value})."""
        return self._step((hall["stamp_ns"], hall["seq"], hall["volts"]),
                          (laser["stamp_ns"], laser["seq"], laser["distances"]))

    def _step(self, hall: tuple[Any, ...], laser: tuple[Any, ...]) -> Out:
        """One sample from the field values of its HallSample and LaserSample."""
        stamp, seq = int(hall[0]), int(hall[1])
        self.last_stamp_ns = stamp
        v, d = hall[2], laser[2]  # lists of floats from the codec
        # (sums as numpy's of six and three values: left to right from zero)
        if not (math.isfinite(sum(v) + sum(d)) and max(map(abs, v)) <= self._vmax):
            self.faults += 1
            return [(ch.EVENTS, events.event(stamp, self.name, events.FAULT,
                                             {"reason": "sensor value NaN or out of range",
                                              "seq": seq}))]
        if self.halted:
            return []
        try:
            out = self.controller.step_f(stamp * 1e-9, v, d)
        except (ValueError, np.linalg.LinAlgError) as e:
            self.faults += 1
            return [(ch.EVENTS, events.event(stamp, self.name, events.FAULT,
                                             {"reason": f"controller: {e}", "seq": seq}))]
        e = out.estimate
        bad = out_of_range(e)
        if bad:
            # a decoder that lost track would drive the platen into the frame: stop
            # commanding for the rest of the experiment, and the source's watchdog takes the
            # stage to its safe state
            self.halted = True
            self.faults += 1
            return [(ch.EVENTS, events.event(stamp, self.name, events.FAULT,
                                             {"reason": f"estimate out of range: {bad}",
                                              "seq": seq, "action": "stopped commanding"}))]
        r, dp = out.setpoint, out.decoded
        self.commands += 1
        return [  # the command first: the source waits for it, the rest is for the log
            (ch.CURRENTS, self._currents(stamp, seq, out.currents)),
            (ch.ESTIMATE, self._est(stamp, seq, e[0], e[1], e[2], e[3], e[4], e[5],
                                    dp.section_x, dp.section_y, dp.pitch_x, dp.pitch_y,
                                    dp.residual)),
            (ch.SETPOINT, self._set(stamp, seq, r[0], r[1], r[2], r[3], r[4], r[5])),
            (ch.WRENCH, self._wrench(stamp, seq, out.wrench)),
        ]


class _Shifted:
    """A trajectory whose time starts at an experiment's first stamp on the source clock."""

    def __init__(self, traj: Trajectory, t0_ns: int) -> None:
        self.traj = traj
        self.t0 = t0_ns * 1e-9

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.traj.at(t - self.t0)

    def at_f(self, t: float) -> tuple[list[float], list[float], list[float]]:
        return self.traj.at_f(t - self.t0)


# Beyond these the estimate cannot be the platen: the travel of Section V plus 10 mm, and
# a gap or tilt the stage's bearings do not allow.
_ESTIMATE_LIMITS = (("x", 0, 0.120), ("y", 1, 0.110), ("z", 2, 1.0e-3), ("theta", 3, 5e-3),
                    ("phi", 4, 5e-3), ("psi", 5, 0.20))


def out_of_range(pose: np.ndarray | list[float]) -> str:
    for name, i, limit in _ESTIMATE_LIMITS:
        if not abs(float(pose[i])) <= limit:
            return f"{name} = {float(pose[i]):.6g} beyond +-{limit:g}"
    return ""
