"""The 1 kHz position controller: voltages -> pose estimate -> six loops -> phase currents.

This is the logic of the controller node. It works from sensor voltages through the
calibration, never from the simulator's truth (DESIGN.md section 5), and from its own model
of the rig. One sample is ``control_step`` (compiled): the Zenoh controller calls it per
sample, the in-process runner inside its compiled loop; ``PositionController`` holds its
packed terms and state for callers that hold arrays.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import NamedTuple

import numpy as np
from numba import njit

from positioner.sensing.common import (
    OUT_SIZE,
    STATE_SIZE,
    DecodedPose,
    DecoderTerms,
    decoder_terms,
    unpack_decoder,
)
from positioner.sensing.common import SINGULAR as DECODER_SINGULAR
from positioner.sensing.decoder import decode, reset
from positioner.sensing.params import DecoderParams
from positioner.stage.dynamics import axis_coefficients
from positioner.stage.motor import (
    ARMATURE_MEMBERS,
    ArmatureTerms,
    armature_terms,
    unpack_armatures,
    wrench,
)
from positioner.stage.packing import borrowed, member, pack, scalar
from positioner.stage.params import RigParams

from .allocation import allocate
from .leadlag import bank_coefficients, bank_step
from .observer import STATE as OBS_STATE
from .observer import ObserverTuning, observer_predict, observer_update, planar_terms
from .reference import reference
from .settings import ControllerConfig
from .trajectory import Trajectory

DECODER_MEMBERS = len(DecoderTerms._fields)

# Beyond these the estimate cannot be the platen: the travel of Section V plus 10 mm, and a
# gap or tilt the stage's bearings do not allow (x, y, z, theta, phi, psi).
ESTIMATE_LIMITS = (0.120, 0.110, 1.0e-3, 5e-3, 5e-3, 0.20)
AXES = ("x", "y", "z", "theta", "phi", "psi")

# control_step's status
COMMAND = 0  # currents to send
FAULT_READING = 1  # a NaN or out-of-range sensor value: no command
FAULT_SINGULAR = 2  # the decoder or the allocation found no solution: no command
FAULT_RANGE = 3  # the estimate left the travel (a decoder that lost track): halted
HALTED = 4  # halted earlier: no command

# the controller's state: decoder (common.STATE_SIZE), observer 3 x 5, bank 18, saturated 6,
# capture offset 6, captured, halted; working space (no allocation): 4 x 6
C_DEC = 0
C_OBS = C_DEC + STATE_SIZE
C_BANK = C_OBS + 15
C_SAT = C_BANK + 18
C_OFF = C_SAT + 6
C_CAPTURED = C_OFF + 6
C_HALTED = C_CAPTURED + 1
C_WORK = C_HALTED + 1
CONTROL_STATE = C_WORK + 24
# control_step's output: decoded 11 (common.OUT_SIZE), estimate 6, setpoint 6, wrench 6,
# currents 9, clipped 1
O_DEC, O_EST, O_SET, O_WRENCH, O_CUR, O_CLIP = 0, 11, 17, 23, 29, 38
CONTROL_OUT = 39


class ControllerTerms(NamedTuple):
    dec: DecoderTerms
    arm: ArmatureTerms
    bank: np.ndarray  # (6, 4) the six lead-lag designs
    observer: np.ndarray  # (3, 18) the x, y, psi filters
    use_observer: float  # 0 or 1
    feedforward: np.ndarray  # (3,) M, M, I_zz where feedforward is on, else zeros
    max_current: float
    vmax: float  # a Hall reading beyond this is out of range
    limits: np.ndarray  # (6,) ESTIMATE_LIMITS


def controller_terms(model: RigParams, calibration: DecoderParams,
                     config: ControllerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The packed terms of a controller: its decoder on the calibration, its loops, its
    observer and its allocation on the controller's model of the rig."""
    designs = tuple(replace(d, gain=d.gain * config.tilt_gain) if i in (3, 4) else d
                    for i, d in enumerate(config.designs))
    inertia, _, damping = axis_coefficients(model)
    tunings = tuple(ObserverTuning(s, w) for s, w in zip(config.meas_sigma, config.force_walk))
    obs = planar_terms((inertia[0], inertia[1], inertia[5]),
                       (damping[0], damping[1], damping[5]), model.sample_period_s,
                       model.command_delay_s, tunings)  # type: ignore[arg-type]
    ff = np.array([inertia[0], inertia[1], inertia[5]]) if config.feedforward else np.zeros(3)
    dbuf, dindex = decoder_terms(calibration, config.decoder)
    members = [dbuf[dindex[2 * k]:dindex[2 * k] + dindex[2 * k + 1]]
               for k in range(DECODER_MEMBERS)]
    return pack([*members, *armature_terms(model), bank_coefficients(designs), obs,
                 float(config.uses_observer), ff, float(model.armature.max_current_a),
                 model.hall.adc_range_v * 1.0001, np.array(ESTIMATE_LIMITS)])


@njit(cache=True, error_model="numpy")
def unpack_controller(buf: np.ndarray, index: np.ndarray) -> ControllerTerms:
    k = DECODER_MEMBERS + ARMATURE_MEMBERS
    return ControllerTerms(unpack_decoder(buf, index), unpack_armatures(buf, index,
                                                                        DECODER_MEMBERS),
                           member(buf, index, k).reshape((6, 4)),
                           member(buf, index, k + 1).reshape((3, 18)), scalar(buf, index, k + 2),
                           member(buf, index, k + 3), scalar(buf, index, k + 4),
                           scalar(buf, index, k + 5), member(buf, index, k + 6))


@njit(cache=True, error_model="numpy")
def control_reset(t: ControllerTerms, cs: np.ndarray, start: np.ndarray) -> None:
    """A fresh controller, its decoder homed at ``start``."""
    cs[:] = 0.0
    reset(t.dec, cs[C_DEC:C_DEC + STATE_SIZE], start)


@njit(cache=True, error_model="numpy")
def _remainder(x: float, y: float) -> float:
    """IEEE remainder: x less the multiple of y nearest it (ties to even)."""
    n = x / y
    r = (n + 1.5 * 2.0 ** 52) - 1.5 * 2.0 ** 52
    return x - r * y


@njit(cache=True, error_model="numpy")
def control_step(t: ControllerTerms, cs: np.ndarray, knots: np.ndarray, table: np.ndarray,
                 t0_s: float, t_s: float, hall: np.ndarray, laser: np.ndarray,
                 out: np.ndarray) -> int:
    """One sample: decode, filter, the experiment's reference at ``t_s - t0_s`` (relative to
    where the platen was found at the first sample), the six loops, the allocation. Writes
    ``out`` (CONTROL_OUT) and returns the status (COMMAND: send ``out[O_CUR:O_CUR + 9]``)."""
    total = 0.0
    vmax = 0.0
    for j in range(6):
        total += hall[j]
        vmax = max(vmax, abs(hall[j]))
    for j in range(3):
        total += laser[j]
    if not (math.isfinite(total) and vmax <= t.vmax):
        return FAULT_READING
    if cs[C_HALTED] != 0.0:
        return HALTED
    dec = out[O_DEC:O_DEC + OUT_SIZE]
    if decode(t.dec, cs[C_DEC:C_DEC + STATE_SIZE], hall, laser, dec) == DECODER_SINGULAR:
        return FAULT_SINGULAR
    est = out[O_EST:O_EST + 6]
    obs_state = cs[C_OBS:C_OBS + 3 * OBS_STATE].reshape((3, OBS_STATE))
    if t.use_observer != 0.0:
        observer_update(t.observer, obs_state, dec[0:6], est)
    else:
        est[:] = dec[0:6]
    ref = out[O_SET:O_SET + 6]
    vel, acc = cs[C_WORK:C_WORK + 6], cs[C_WORK + 6:C_WORK + 12]
    reference(t_s - t0_s, knots, table, ref, vel, acc)
    if cs[C_CAPTURED] == 0.0:
        # bumpless capture: the loops take over the platen where the decoder finds it and
        # run the experiment relative to that; with a decoder's cyclic error the found pose
        # differs from the true start by that error, and a jump of the reference by it would
        # saturate the armatures on the first sample.
        for i in range(6):
            cs[C_OFF + i] = est[i] - ref[i]
        cs[C_CAPTURED] = 1.0
    err = cs[C_WORK + 12:C_WORK + 18]
    for i in range(6):
        ref[i] += cs[C_OFF + i]
        err[i] = ref[i] - est[i]
    err[5] = _remainder(err[5], 2.0 * math.pi)
    w = out[O_WRENCH:O_WRENCH + 6]
    bank_step(t.bank, cs[C_BANK:C_BANK + 18], err, cs[C_SAT:C_SAT + 6], w)
    w[0] += t.feedforward[0] * acc[0]
    w[1] += t.feedforward[1] * acc[1]
    w[5] += t.feedforward[2] * acc[5]
    cur = out[O_CUR:O_CUR + 9]
    clipped = allocate(est, w, t.arm, t.max_current, cur)
    if clipped < 0:
        return FAULT_SINGULAR
    achieved = cs[C_WORK + 18:C_WORK + 24]
    if clipped:
        wrench(est, cur, t.arm, achieved)
        for i in range(6):
            cs[C_SAT + i] = 1.0 if abs(achieved[i] - w[i]) > 1e-9 * (1.0 + abs(w[i])) else 0.0
    else:
        achieved[:] = w
        cs[C_SAT:C_SAT + 6] = 0.0
    if t.use_observer != 0.0:
        observer_predict(t.observer, obs_state, achieved)
    out[O_CLIP] = float(clipped)
    for i in range(6):
        if not abs(est[i]) <= t.limits[i]:
            # a decoder that lost track would drive the platen into the frame: stop
            # commanding for the rest of the experiment (the source's watchdog then takes
            # the stage to its safe state)
            cs[C_HALTED] = 1.0
            return FAULT_RANGE
    return COMMAND


@njit(cache=True, error_model="numpy")
def _step_packed(buf: np.ndarray, index: np.ndarray, cs: np.ndarray, knots: np.ndarray,
                 table: np.ndarray, t0_s: float, t_s: float, hall: np.ndarray,
                 laser: np.ndarray, out: np.ndarray) -> int:
    b = borrowed  # every argument outlives the call
    return control_step(unpack_controller(b(buf), b(index)), b(cs), b(knots), b(table), t0_s,
                        t_s, b(hall), b(laser), b(out))


@njit(cache=True, error_model="numpy")
def _reset_packed(buf: np.ndarray, index: np.ndarray, cs: np.ndarray,
                  start: np.ndarray) -> None:
    control_reset(unpack_controller(buf, index), cs, start)


class ControlValues(NamedTuple):
    """One sample's result."""

    decoded: DecodedPose  # the decoder's raw pose
    estimate: np.ndarray  # (6,) the pose the loops act on
    setpoint: np.ndarray  # (6,)
    wrench: np.ndarray  # (6,) controller outputs
    currents: np.ndarray  # (9,)
    saturated: bool


ControlOutput = ControlValues


def out_of_range(pose: np.ndarray) -> str:
    """Which axis of an estimate lies beyond ESTIMATE_LIMITS (a fault's reason), or ''."""
    for name, v, limit in zip(AXES, pose, ESTIMATE_LIMITS):
        if not abs(float(v)) <= limit:
            return f"{name} = {float(v):.6g} beyond +-{limit:g}"
    return ""


class PositionController:
    """One experiment's controller: its packed terms, its state, its trajectory (time in s
    on the caller's clock, the trajectory's own time 0 at ``t0_s``)."""

    def __init__(self, model: RigParams, calibration: DecoderParams, trajectory: Trajectory,
                 config: ControllerConfig = ControllerConfig(),
                 start_pose: np.ndarray | None = None, t0_s: float = 0.0) -> None:
        self.model, self.config, self.trajectory = model, config, trajectory
        self.buf, self.index = controller_terms(model, calibration, config)
        self.knots, self.table = trajectory.knots, trajectory.table
        self.t0_s = float(t0_s)
        start = trajectory.at(0.0)[0] if start_pose is None else np.asarray(start_pose, float)
        self.state = np.zeros(CONTROL_STATE)
        _reset_packed(self.buf, self.index, self.state, np.asarray(start, dtype=float))
        self.out = np.empty(CONTROL_OUT)

    @property
    def capture_offset(self) -> np.ndarray | None:
        """Estimate less reference at the first sample (None before it)."""
        if self.state[C_CAPTURED] == 0.0:
            return None
        return self.state[C_OFF:C_OFF + 6].copy()

    @property
    def halted(self) -> bool:
        return bool(self.state[C_HALTED])

    def step_status(self, t_s: float, hall_v: np.ndarray, laser_m: np.ndarray) -> int:
        """One sample into ``self.out``; returns the status (COMMAND, FAULT_..., HALTED)."""
        return _step_packed(self.buf, self.index, self.state, self.knots, self.table,
                            self.t0_s, float(t_s), np.asarray(hall_v, dtype=float),
                            np.asarray(laser_m, dtype=float), self.out)

    def values(self) -> ControlValues:
        """The last sample's result, as arrays (copies)."""
        o = self.out
        d = DecodedPose(o[0:6].copy(), int(o[6]), int(o[7]), int(o[8]), int(o[9]),
                        float(o[10]))
        return ControlValues(d, o[O_EST:O_EST + 6].copy(), o[O_SET:O_SET + 6].copy(),
                             o[O_WRENCH:O_WRENCH + 6].copy(), o[O_CUR:O_CUR + 9].copy(),
                             bool(o[O_CLIP]))

    def step(self, t_s: float, hall_v: np.ndarray, laser_m: np.ndarray) -> ControlValues:
        """One sample; a reading or a decode that cannot be acted on raises ValueError or
        LinAlgError (an estimate out of range halts the controller and raises ValueError)."""
        status = self.step_status(t_s, hall_v, laser_m)
        if status == FAULT_READING:
            raise ValueError("controller: sensor value NaN or out of range")
        if status == FAULT_SINGULAR:
            raise np.linalg.LinAlgError("controller: no solution for the decoder or the "
                                        "allocation")
        if status == FAULT_RANGE:
            raise ValueError(f"controller: estimate out of range: "
                             f"{out_of_range(self.out[O_EST:O_EST + 6])}")
        if status == HALTED:
            raise ValueError("controller: halted")
        return self.values()
