"""Logic of the controller node: pair each sample's Hall and laser payloads, run the
position controller, and return the estimate, setpoint, wrench and currents payloads.

Bad samples (NaN or out-of-range voltages, a failed decode) are not acted on: the controller
raises a ``fault`` event and sends no command, so the source's watchdog takes the stage to
its safe state. The controller itself is ``control.controller.control_step``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from positioner.control.controller import (
    COMMAND,
    FAULT_RANGE,
    FAULT_READING,
    FAULT_SINGULAR,
    HALTED,
    O_EST,
    ControllerConfig,
    PositionController,
    out_of_range,
)
from positioner.control.trajectory import Trajectory
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec
from positioner.nodes.encoders import ENCODERS
from positioner.run.schedule import Slot
from positioner.sensing.params import DecoderParams
from positioner.stage.params import RigParams

# a HallSample's or LaserSample's field values: stamp_ns, seq, the readings (codec.values)
Fields = tuple[int, int, list[float]]


class ControllerLogic:
    name = "controller"

    def __init__(self, model: RigParams, calibration: DecoderParams, trajectory: Trajectory,
                 config: ControllerConfig, start_pose: np.ndarray | None = None,
                 t0_ns: int = 0) -> None:
        self.controller = PositionController(model, calibration, trajectory, config,
                                             start_pose, t0_s=t0_ns * 1e-9)
        # field values in field order (HallSample, LaserSample: stamp_ns, seq, readings)
        self._hall = codec("HallSample").values
        self._laser = codec("LaserSample").values
        # the command first: the source waits for it, the rest is for the log
        self._answer = tuple((c, ENCODERS[c].pack)
                             for c in (ch.CURRENTS, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH))
        # seq -> [hall values, laser values], each None until it arrives
        self._pending: dict[int, list[Fields | None]] = {}
        # stamp, seq and controller output of a sample commanded with log=False, until log_out
        self._logged: tuple[int, int, list[float]] | None = None
        self.faults = 0
        self.commands = 0
        self.last_stamp_ns = 0

    @property
    def halted(self) -> bool:
        return self.controller.halted

    @classmethod
    def for_slot(cls, model: RigParams, calibration: DecoderParams, slot: Slot,
                 config: ControllerConfig) -> ControllerLogic:
        """The controller of one experiment of the schedule; its trajectory's time is the
        source clock less the experiment's first stamp."""
        return cls(model, calibration, slot.experiment.trajectory(), config,
                   np.asarray(slot.experiment.start), t0_ns=slot.t0_ns)

    def on_sensor(self, key: str, payload: bytes, *, log: bool = True) -> ch.Out:
        """A message of ``sensors/*``: route by the key's last chunk.

        With ``log`` False a commanded sample's answer is its currents alone, and
        :meth:`log_out` packs its estimate, setpoint and wrench: the node sends the command
        first and packs the log's messages after (~2-3 us a sample off the loop's path).
        """
        if key.endswith("/hall"):
            return self._on(0, self._hall, payload, log)
        return self._on(1, self._laser, payload, log)

    def on_hall(self, payload: bytes) -> ch.Out:
        return self._on(0, self._hall, payload)

    def on_laser(self, payload: bytes) -> ch.Out:
        return self._on(1, self._laser, payload)

    def log_out(self) -> ch.Out:
        """The estimate, setpoint and wrench of the sample last commanded with ``log``
        False (once; empty when there is none)."""
        logged, self._logged = self._logged, None
        if logged is None:
            return []
        return [(c, pack(*logged)) for c, pack in self._answer[1:]]

    def _on(self, kind: int, values: Callable[[bytes], Fields], payload: bytes,
            log: bool = True) -> ch.Out:
        """Pair the sample's Hall (kind 0) and laser (kind 1) messages by seq; step on the
        second to arrive."""
        try:
            msg = values(payload)
        except ValueError as e:
            self.faults += 1
            return [(ch.EVENTS, events.event(self.last_stamp_ns, self.name, events.Kind.FAULT,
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
        return self._step(hall, laser, log)

    def _step(self, hall: Fields, laser: Fields, log: bool = True) -> ch.Out:
        """One sample from the field values of its HallSample and LaserSample."""
        stamp, seq = int(hall[0]), int(hall[1])
        self.last_stamp_ns = stamp
        ctl = self.controller
        status = ctl.step_status(stamp * 1e-9, np.asarray(hall[2], dtype=float),
                                 np.asarray(laser[2], dtype=float))
        if status == HALTED:
            return []
        if status != COMMAND:
            self.faults += 1
            return [(ch.EVENTS, fault_event(status, stamp, seq, ctl.out[O_EST:O_EST + 6]))]
        self.commands += 1
        o = ctl.out.tolist()
        if not log:
            self._logged = (stamp, seq, o)
            currents, pack = self._answer[0]
            return [(currents, pack(stamp, seq, o))]
        return [(c, pack(stamp, seq, o)) for c, pack in self._answer]


_REASONS = {FAULT_READING: "sensor value NaN or out of range",
            FAULT_SINGULAR: "controller: no solution for the decoder or the allocation"}


def fault_event(status: int, stamp: int, seq: int, estimate: np.ndarray) -> bytes:
    """The ``fault`` event of a sample the controller could not act on (its status)."""
    detail: dict[str, object] = {"reason": _REASONS.get(status, ""), "seq": seq}
    if status == FAULT_RANGE:
        detail["reason"] = f"estimate out of range: {out_of_range(estimate)}"
        detail["action"] = "stopped commanding"
    return events.event(stamp, ControllerLogic.name, events.Kind.FAULT, detail)
