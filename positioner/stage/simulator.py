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
from .motor import ArmatureGeometry, floats
from .noise import NoiseSource, quantize_values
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
    """Simulated rig. ``step`` integrates the plant with a fine internal step.

    The state (``q``, ``dq``) and the driven ``currents`` are numpy arrays for the callers; the
    per-sample path works on lists of floats (numpy calls on six or nine elements cost
    several microseconds each) and converts once at each end."""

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
        self._pending: tuple[int, np.ndarray] | None = None
        d = rig.disturbance
        self._bias = list(map(float, d.bias_wrench))
        a = math.exp(-2.0 * math.pi * d.noise_corner_hz * rig.sample_period_s)
        self._ar = a
        sig = [float(d.force_noise_n)] * 3 + [float(d.torque_noise_nm)] * 3
        self._dist_drive = [v * math.sqrt(1.0 - a * a) for v in sig]
        self._dist = [n * s for n, s in zip(self.noise.normals("airflow", 6), sig)]
        arm = rig.armature
        self._amp, self._i_max = arm.amp_a_per_v, arm.max_current_a
        self._dac_range, self._dac_bits = arm.dac_range_v, arm.dac_bits

    # -- D/A path -----------------------------------------------------------------------
    def _dac_values(self, currents: list[float]) -> list[float]:
        """``dac`` on floats: volts = current / transconductance, quantised, back to amps,
        clipped at the amplifier limit (NaN passes through, as with ``np.clip``)."""
        amp, lim = self._amp, self._i_max
        volts = quantize_values([c / amp for c in currents], self._dac_range, self._dac_bits)
        out = []
        for v in volts:
            i = v * amp
            out.append(-lim if i < -lim else min(i, lim))  # NaN passes, as in np.clip
        return out

    def dac(self, currents: np.ndarray) -> np.ndarray:
        """Currents the amplifiers actually drive for a commanded set: D/A code, +-10 V clip."""
        return np.array(self._dac_values(floats(currents)))

    @property
    def t(self) -> float:
        return self.t_ns * 1e-9

    def command(self, currents: np.ndarray, apply_at_ns: int) -> None:
        """Schedule a command to reach the armatures at ``apply_at_ns`` (>= now)."""
        if len(currents) != 9:
            raise ValueError("command: expected 9 finite phase currents")
        cur = floats(currents)
        if not all(map(math.isfinite, cur)):
            raise ValueError("command: expected 9 finite phase currents")
        self._pending = (max(int(apply_at_ns), self.t_ns), np.array(self._dac_values(cur)))

    def safe_state(self) -> None:
        """Drop the currents to zero now: the platen settles on its air bearings."""
        self._pending = None
        self.currents = np.zeros(9)

    # -- sensing ------------------------------------------------------------------------
    def sample(self) -> Sample:
        q = floats(self.q, 6)
        return Sample(self.t, np.array(self.hall.read_values(q)),
                      np.array(self.laser.read_values(q)), self.q.copy(), self.dq.copy())

    def _wrench_values(self, pose: list[float], currents: list[float]) -> list[float]:
        """``wrench`` on floats."""
        return [w + b + d for w, b, d in zip(self.armatures.wrench_values(pose, currents),
                                             self._bias, self._dist)]

    def wrench(self, pose: np.ndarray | None = None) -> np.ndarray:
        """Total wrench on the platen (now, or at ``pose``): motors + bias + airflow."""
        q = self.q if pose is None else pose
        return np.array(self._wrench_values(floats(q, 6), floats(self.currents)))

    def _hard_stops(self, q: list[float], dq: list[float]) -> None:
        """The platen cannot go through the magnet matrix or tilt past its bearing pads:
        assumed stops at 0.2 mm of air gap and 5 mrad of tilt keep a runaway bounded.
        Acts on the state lists in place."""
        z_min = self._z_min
        if q[2] < z_min:
            q[2], dq[2] = z_min, max(0.0, dq[2])
        for i in (3, 4):
            if abs(q[i]) > 5e-3:
                q[i] = math.copysign(5e-3, q[i])
                dq[i] = 0.0

    # -- time ---------------------------------------------------------------------------
    def step(self, t_end_ns: int) -> None:
        """Integrate to t_end_ns, applying a pending command at its arrival time."""
        t_end_ns = int(t_end_ns)
        if self.t_ns < t_end_ns:
            q, dq = floats(self.q), floats(self.dq)
            cur = floats(self.currents)
            while self.t_ns < t_end_ns:
                if self._pending is not None and self._pending[0] <= self.t_ns:
                    self.currents = self._pending[1]
                    cur = floats(self.currents)
                    self._pending = None
                t_next = t_end_ns
                if self._pending is not None and self._pending[0] < t_next:
                    t_next = self._pending[0]
                t_next = min(t_next, self.t_ns + self.max_substep)
                dt = (t_next - self.t_ns) * 1e-9
                # the wrench is held over the step, evaluated at the step's predicted midpoint
                # (commutation and gap move with the platen: second order in the step length)
                half = 0.5 * dt
                mid = [x + half * v for x, v in zip(q, dq)]
                q, dq = self.body.step_values(q, dq, self._wrench_values(mid, cur), dt)
                self._hard_stops(q, dq)
                self.t_ns = t_next
            self.q, self.dq = np.array(q), np.array(dq)
        # airflow noise: first-order band-limited, one new value per sample period
        ar = self._ar
        self._dist = [ar * d + s * n for d, s, n in
                      zip(self._dist, self._dist_drive, self.noise.normals("airflow", 6))]
