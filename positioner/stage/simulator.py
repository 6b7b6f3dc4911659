"""The simulated stage: plant, sensors, D/A path and disturbances, stepped by the caller.

Time is passed in. The caller (the source node) asks for a sample at t_k, hands over the
command computed from it with the time it reaches the armatures (t_k + d), and advances the
plant to t_k+1. Between t_k and the arrival the D/A holds the previous command (DESIGN.md 4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .dynamics import RigidBody
from .motor import ArmatureGeometry
from .noise import NoiseSource, quantize
from .params import RigParams
from .sensors import HallSensors, LaserSensors


@dataclass(frozen=True)
class Sample:
    t: float
    hall_v: np.ndarray  # (6,) V as read by the A/D
    laser_m: np.ndarray  # (3,) m
    pose: np.ndarray  # (6,) truth
    twist: np.ndarray  # (6,) truth


class StageSimulator:
    """Simulated rig. ``step`` integrates the plant with a fine internal step."""

    def __init__(self, rig: RigParams, seed: int, start_pose: np.ndarray | None = None,
                 max_substep_ns: int = 1_000_000) -> None:
        self.rig = rig
        self.noise = NoiseSource(seed)
        self.body = RigidBody(rig)
        self.armatures = ArmatureGeometry(rig)
        self.hall = HallSensors(rig, self.noise)
        self.laser = LaserSensors(rig, self.noise)
        self.q = np.zeros(6) if start_pose is None else np.array(start_pose, dtype=float)
        self.dq = np.zeros(6)
        self.t_ns = 0  # integer ns, so step lengths repeat exactly (cached discretisations)
        self.max_substep = int(max_substep_ns)
        self._z_min = 0.2e-3 - rig.z0_m  # z is the gap's deviation from z0
        self.currents = np.zeros(9)  # what the D/A + amplifiers drive now
        self._pending: tuple[float, np.ndarray] | None = None
        d = rig.disturbance
        self._bias = np.array(d.bias_wrench)
        self._dist = np.zeros(6)
        a = math.exp(-2.0 * math.pi * d.noise_corner_hz * rig.sample_period_s)
        self._ar = a
        sig = np.array([d.force_noise_n] * 3 + [d.torque_noise_nm] * 3)
        self._dist_drive = sig * math.sqrt(1.0 - a * a)
        self._dist = self.noise.normal("airflow", 6) * sig

    # -- D/A path -----------------------------------------------------------------------
    def dac(self, currents: np.ndarray) -> np.ndarray:
        """Currents the amplifiers actually drive for a commanded set: D/A code, +-10 V clip."""
        a = self.rig.armature
        volts = quantize(np.asarray(currents, dtype=float) / a.amp_a_per_v, a.dac_range_v,
                         a.dac_bits)
        return np.clip(volts * a.amp_a_per_v, -a.max_current_a, a.max_current_a)

    @property
    def t(self) -> float:
        return self.t_ns * 1e-9

    def command(self, currents: np.ndarray, apply_at_ns: int) -> None:
        """Schedule a command to reach the armatures at ``apply_at_ns`` (>= now)."""
        if len(currents) != 9 or not np.all(np.isfinite(currents)):
            raise ValueError("command: expected 9 finite phase currents")
        self._pending = (max(int(apply_at_ns), self.t_ns), self.dac(currents))

    def safe_state(self) -> None:
        """Drop the currents to zero now: the platen settles on its air bearings."""
        self._pending = None
        self.currents = np.zeros(9)

    # -- sensing ------------------------------------------------------------------------
    def sample(self) -> Sample:
        return Sample(self.t, self.hall.read(self.q), self.laser.read(self.q), self.q.copy(),
                      self.dq.copy())

    def wrench(self, pose: np.ndarray | None = None) -> np.ndarray:
        """Total wrench on the platen (now, or at ``pose``): motors + bias + airflow."""
        q = self.q if pose is None else pose
        return self.armatures.wrench(q, self.currents) + self._bias + self._dist

    def _hard_stops(self) -> None:
        """The platen cannot go through the magnet matrix or tilt past its bearing pads:
        assumed stops at 0.2 mm of air gap and 5 mrad of tilt keep a runaway bounded."""
        z_min = self._z_min
        if self.q[2] < z_min:
            self.q[2], self.dq[2] = z_min, max(0.0, self.dq[2])
        for i in (3, 4):
            if abs(self.q[i]) > 5e-3:
                self.q[i] = math.copysign(5e-3, self.q[i])
                self.dq[i] = 0.0

    # -- time ---------------------------------------------------------------------------
    def step(self, t_end_ns: int) -> None:
        """Integrate to t_end_ns, applying a pending command at its arrival time."""
        t_end_ns = int(t_end_ns)
        while self.t_ns < t_end_ns:
            if self._pending is not None and self._pending[0] <= self.t_ns:
                self.currents = self._pending[1]
                self._pending = None
            t_next = t_end_ns
            if self._pending is not None and self._pending[0] < t_next:
                t_next = self._pending[0]
            t_next = min(t_next, self.t_ns + self.max_substep)
            dt = (t_next - self.t_ns) * 1e-9
            # the wrench is held over the step, evaluated at the step's predicted midpoint
            # (commutation and gap move with the platen: second order in the step length)
            self.q, self.dq = self.body.step(self.q, self.dq, self.wrench(self.q + 0.5 * dt
                                                                          * self.dq), dt)
            self._hard_stops()
            self.t_ns = t_next
        # airflow noise: first-order band-limited, one new value per sample period
        self._dist = self._ar * self._dist + self._dist_drive * self.noise.normal("airflow", 6)
