"""The simulated stage: plant, sensors, D/A path and disturbances, stepped by the caller.

Time is passed in. The caller asks for a sample at t_k, hands over the command computed from
it with the time it reaches the armatures (t_k + d), and advances the plant to t_k+1. Between
t_k and the arrival the D/A holds the previous command (DESIGN.md 4).

The state lives in arrays (``SimState``) that compiled functions step: ``integrate`` (the
plant, eqs. 10-12, with the command applied at its arrival), ``read`` (the sensors),
``step`` (the plant and the airflow to the next sample). The Zenoh source calls them one
sample at a time (through ``nodes.sim_rig``), the in-process runner inside its compiled loop;
both run the same code. ``StageSimulator`` wraps them for callers that hold arrays. The
watchdog is the source's, not the stage's (``nodes.lockstep.watchdog_due``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from .dynamics import axis_coefficients, zoh
from .motor import ARMATURE_MEMBERS, ArmatureTerms, armature_terms, unpack_armatures, wrench
from .noise import NoiseSource, convert
from .packing import borrowed, member, pack, scalar
from .params import RigParams
from .sensors import (
    HALL_MEMBERS,
    LASER_MEMBERS,
    HallTerms,
    LaserTerms,
    hall_read,
    hall_terms,
    laser_read,
    laser_terms,
    unpack_hall,
    unpack_lasers,
)

# clock fields of SimState.clock (int64)
T_NS, PENDING_AT = 0, 1
CLOCK = 2
ZOH_SLOTS = 8  # step lengths whose ZOH coefficients are kept (lockstep needs two)
TILT_STOP_RAD = 5e-3  # assumed: the bearing pads stop a tilt past 5 mrad
GAP_STOP_M = 0.2e-3  # assumed: the platen cannot close the air gap below 0.2 mm


class SimTerms(NamedTuple):
    """The rig as built, as the compiled simulator needs it (its truth)."""

    hall: HallTerms
    laser: LaserTerms
    arm: ArmatureTerms
    inertia: np.ndarray  # (6,)
    stiffness: np.ndarray  # (6,)
    damping: np.ndarray  # (6,)
    bias: np.ndarray  # (6,) steady air-bearing and cable wrench
    dist_ar: float  # airflow noise: first-order band-limited, per sample
    dist_drive: np.ndarray  # (6,) its innovation rms
    amp_a_per_v: float
    max_current: float
    dac_range_v: float
    dac_bits: int
    z_min: float  # the gap stop, as a deviation of z from z0
    max_substep_ns: int


class SimState(NamedTuple):
    q: np.ndarray  # (6,) pose
    dq: np.ndarray  # (6,) twist
    currents: np.ndarray  # (9,) what the D/A and amplifiers drive now
    pending: np.ndarray  # (9,) the command on its way
    dist: np.ndarray  # (6,) airflow wrench
    zoh_c: np.ndarray  # (ZOH_SLOTS, 6, 6) per axis: phi00, phi01, phi10, phi11, gam0, gam1
    clock: np.ndarray  # int64: t_ns, pending_at_ns (-1: none)
    zoh_dt: np.ndarray  # (ZOH_SLOTS,) int64 step lengths of the cached coefficients
    scratch: np.ndarray  # (SCRATCH,) working space of the per-sample functions (no allocation)


SCRATCH = 40
# The packed state: floats q 6, dq 6, currents 9, pending 9, dist 6, zoh_c, scratch; ints
# clock CLOCK, zoh_dt ZOH_SLOTS
_ZOH_END = 36 + ZOH_SLOTS * 36
STATE_FLOATS = _ZOH_END + SCRATCH
STATE_INTS = CLOCK + ZOH_SLOTS


def sim_terms(rig: RigParams, max_substep_ns: int = 1_000_000) -> tuple[np.ndarray, np.ndarray]:
    """The packed ``SimTerms`` of a rig (``packing.pack``)."""
    d, a = rig.disturbance, rig.armature
    inertia, stiffness, damping = axis_coefficients(rig)
    ar = math.exp(-2.0 * math.pi * d.noise_corner_hz * rig.sample_period_s)
    sig = np.array([d.force_noise_n] * 3 + [d.torque_noise_nm] * 3, dtype=float)
    return pack([*hall_terms(rig), *laser_terms(rig), *armature_terms(rig), inertia,
                 stiffness, damping, np.asarray(d.bias_wrench, dtype=float), ar,
                 sig * math.sqrt(1.0 - ar * ar), float(a.amp_a_per_v),
                 float(a.max_current_a), float(a.dac_range_v), int(a.dac_bits),
                 GAP_STOP_M - rig.z0_m, int(max_substep_ns)])


@njit(cache=True, error_model="numpy")
def unpack_terms(buf: np.ndarray, index: np.ndarray) -> SimTerms:
    k = HALL_MEMBERS + LASER_MEMBERS + ARMATURE_MEMBERS
    return SimTerms(unpack_hall(buf, index, 0), unpack_lasers(buf, index, HALL_MEMBERS),
                    unpack_armatures(buf, index, HALL_MEMBERS + LASER_MEMBERS),
                    member(buf, index, k), member(buf, index, k + 1),
                    member(buf, index, k + 2), member(buf, index, k + 3),
                    scalar(buf, index, k + 4), member(buf, index, k + 5),
                    scalar(buf, index, k + 6), scalar(buf, index, k + 7),
                    scalar(buf, index, k + 8), int(scalar(buf, index, k + 9)),
                    scalar(buf, index, k + 10), int(scalar(buf, index, k + 11)))


def new_state(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The packed state of a platen at rest at ``pose``, no command, time 0."""
    sf = np.zeros(STATE_FLOATS)
    sf[0:6] = np.asarray(pose, dtype=float).reshape(6)
    si = np.full(STATE_INTS, -1, dtype=np.int64)
    si[T_NS] = 0
    return sf, si


@njit(cache=True, error_model="numpy")
def unpack_state(sf: np.ndarray, si: np.ndarray) -> SimState:
    return SimState(sf[0:6], sf[6:12], sf[12:21], sf[21:30], sf[30:36],
                    sf[36:_ZOH_END].reshape((ZOH_SLOTS, 6, 6)), si[0:CLOCK], si[CLOCK:],
                    sf[_ZOH_END:])


@njit(cache=True, error_model="numpy")
def dac(command: np.ndarray, t: SimTerms, out: np.ndarray) -> None:
    """The currents the amplifiers drive for a commanded set: D/A code of current /
    transconductance (+-10 V, 16 bit), back to amps, clipped at the amplifier limit."""
    for j in range(9):
        i = convert(command[j] / t.amp_a_per_v, t.dac_range_v, t.dac_bits) * t.amp_a_per_v
        out[j] = -t.max_current if i < -t.max_current else min(i, t.max_current)


@njit(cache=True, error_model="numpy")
def command(st: SimState, t: SimTerms, currents: np.ndarray, apply_at_ns: int) -> bool:
    """Schedule a command to reach the armatures at ``apply_at_ns`` (not before now);
    False (and nothing scheduled) unless it is nine finite currents."""
    for j in range(9):
        if not math.isfinite(currents[j]):
            return False
    dac(currents, t, st.pending)
    st.clock[PENDING_AT] = max(apply_at_ns, st.clock[T_NS])
    return True


@njit(cache=True, error_model="numpy")
def safe_state(st: SimState) -> None:
    """Drop the currents to zero now: the platen settles on its air bearings."""
    st.clock[PENDING_AT] = -1
    st.currents[:] = 0.0


@njit(cache=True, error_model="numpy")
def _coefficients(st: SimState, t: SimTerms, dt_ns: int) -> int:
    """The slot of ``st.zoh_c`` that holds the ZOH coefficients of all six axes for one step
    length (computed into a free slot, or a reused one, the first time)."""
    for i in range(ZOH_SLOTS):
        if st.zoh_dt[i] == dt_ns:
            return i
    slot = 0
    for i in range(ZOH_SLOTS):
        if st.zoh_dt[i] < 0:
            slot = i
            break
    else:
        slot = dt_ns % ZOH_SLOTS  # full: replace one
    dt = dt_ns * 1e-9
    for axis in range(6):
        c = zoh(t.inertia[axis], t.stiffness[axis], t.damping[axis], dt)
        for k in range(6):
            st.zoh_c[slot, axis, k] = c[k]
    st.zoh_dt[slot] = dt_ns
    return slot


@njit(cache=True, error_model="numpy")
def integrate(st: SimState, t: SimTerms, t_end_ns: int) -> None:
    """Integrate the plant to ``t_end_ns``, applying a pending command at its arrival. The
    wrench (armatures, bias, airflow) is held over each step, evaluated at the step's
    predicted midpoint (commutation and gap move with the platen: second order in the step
    length); the stops keep a runaway bounded."""
    w = st.scratch[0:6]
    mid = st.scratch[6:12]
    zc = st.zoh_c
    while st.clock[T_NS] < t_end_ns:
        now = st.clock[T_NS]
        if st.clock[PENDING_AT] >= 0 and st.clock[PENDING_AT] <= now:
            st.currents[:] = st.pending
            st.clock[PENDING_AT] = -1
        t_next = t_end_ns
        if 0 <= st.clock[PENDING_AT] < t_next:
            t_next = st.clock[PENDING_AT]
        t_next = min(t_next, now + t.max_substep_ns)
        dt_ns = t_next - now
        half = 0.5 * dt_ns * 1e-9
        for i in range(6):
            mid[i] = st.q[i] + half * st.dq[i]
        wrench(mid, st.currents, t.arm, w)
        c = _coefficients(st, t, dt_ns)
        for i in range(6):
            f = w[i] + t.bias[i] + st.dist[i]
            q, v = st.q[i], st.dq[i]
            st.q[i] = zc[c, i, 0] * q + zc[c, i, 1] * v + zc[c, i, 4] * f
            st.dq[i] = zc[c, i, 2] * q + zc[c, i, 3] * v + zc[c, i, 5] * f
        if st.q[2] < t.z_min:
            st.q[2] = t.z_min
            st.dq[2] = max(0.0, st.dq[2])
        for i in (3, 4):
            if abs(st.q[i]) > TILT_STOP_RAD:
                st.q[i] = math.copysign(TILT_STOP_RAD, st.q[i])
                st.dq[i] = 0.0
        st.clock[T_NS] = t_next


@njit(cache=True, error_model="numpy")
def airflow(st: SimState, t: SimTerms, noise: np.ndarray) -> None:
    """The airflow wrench's next value (one per sample period)."""
    for i in range(6):
        st.dist[i] = t.dist_ar * st.dist[i] + t.dist_drive[i] * noise[i]


@njit(cache=True, error_model="numpy")
def read(st: SimState, t: SimTerms, field_noise: np.ndarray, electronics_noise: np.ndarray,
         laser_noise: np.ndarray, hall_out: np.ndarray, laser_out: np.ndarray) -> None:
    hall_read(st.q, field_noise, electronics_noise, t.hall, hall_out, st.scratch[12:33])
    laser_read(st.q, laser_noise, t.laser, laser_out)


@njit(cache=True, error_model="numpy")
def step(st: SimState, t: SimTerms, t_end_ns: int, airflow_noise: np.ndarray) -> None:
    """To the next sample: the plant to ``t_end_ns``, then the airflow's next value."""
    integrate(st, t, t_end_ns)
    airflow(st, t, airflow_noise)


# -- entry points: packed state (sf, si) and terms (tf, ti) -----------------------------------

@njit(cache=True, error_model="numpy")
def sim_read(sf: np.ndarray, si: np.ndarray, tf: np.ndarray, ti: np.ndarray,
             noise: np.ndarray, hall_out: np.ndarray, laser_out: np.ndarray) -> None:
    """The sensors now; ``noise``: 6 field, 6 electronics, 3 laser standard normals."""
    b = borrowed
    noise = b(noise)
    read(unpack_state(b(sf), b(si)), unpack_terms(b(tf), b(ti)), noise[0:6], noise[6:12],
         noise[12:15], b(hall_out), b(laser_out))


@njit(cache=True, error_model="numpy")
def sim_command(sf: np.ndarray, si: np.ndarray, tf: np.ndarray, ti: np.ndarray,
                currents: np.ndarray, apply_at_ns: int) -> bool:
    b = borrowed
    return command(unpack_state(b(sf), b(si)), unpack_terms(b(tf), b(ti)), b(currents),
                   apply_at_ns)


@njit(cache=True, error_model="numpy")
def sim_safe_state(sf: np.ndarray, si: np.ndarray) -> None:
    safe_state(unpack_state(sf, si))


@njit(cache=True, error_model="numpy")
def sim_step(sf: np.ndarray, si: np.ndarray, tf: np.ndarray, ti: np.ndarray, t_end_ns: int,
             airflow_noise: np.ndarray) -> None:
    b = borrowed
    step(unpack_state(b(sf), b(si)), unpack_terms(b(tf), b(ti)), t_end_ns, b(airflow_noise))


@njit(cache=True, error_model="numpy")
def sim_wrench(sf: np.ndarray, si: np.ndarray, tf: np.ndarray, ti: np.ndarray,
               pose: np.ndarray, out: np.ndarray) -> None:
    wrench(pose, unpack_state(sf, si).currents, unpack_terms(tf, ti).arm, out)


@njit(cache=True, error_model="numpy")
def sim_dac(tf: np.ndarray, ti: np.ndarray, command_: np.ndarray, out: np.ndarray) -> None:
    dac(command_, unpack_terms(tf, ti), out)


@dataclass(frozen=True)
class Sample:
    t: float
    hall_v: np.ndarray  # (6,) V as read by the A/D
    laser_m: np.ndarray  # (3,) m
    pose: np.ndarray  # (6,) truth
    twist: np.ndarray  # (6,) truth


class StageSimulator:
    """Simulated rig for callers that hold arrays: the packed state and the compiled steps,
    with the noise drawn from the seeded streams (``noise``)."""

    def __init__(self, rig: RigParams, seed: int, start_pose: np.ndarray | None = None,
                 max_substep_ns: int = 1_000_000) -> None:
        self.rig = rig
        self.noise = NoiseSource(seed)
        self.tf, self.ti = sim_terms(rig, max_substep_ns)
        self.sf, self.si = new_state(np.zeros(6) if start_pose is None else start_pose)
        d = rig.disturbance
        sig = np.array([d.force_noise_n] * 3 + [d.torque_noise_nm] * 3)
        self.sf[30:36] = self.noise.normal("airflow", 6) * sig
        self._hall, self._laser, self._noise = np.empty(6), np.empty(3), np.empty(15)

    # the state, as copies
    @property
    def q(self) -> np.ndarray:
        return self.sf[0:6].copy()

    @q.setter
    def q(self, value: np.ndarray) -> None:
        self.sf[0:6] = np.asarray(value, dtype=float)

    @property
    def dq(self) -> np.ndarray:
        return self.sf[6:12].copy()

    @dq.setter
    def dq(self, value: np.ndarray) -> None:
        self.sf[6:12] = np.asarray(value, dtype=float)

    @property
    def currents(self) -> np.ndarray:
        return self.sf[12:21].copy()

    @property
    def t_ns(self) -> int:
        return int(self.si[T_NS])

    @t_ns.setter
    def t_ns(self, value: int) -> None:
        self.si[T_NS] = int(value)

    @property
    def t(self) -> float:
        return self.t_ns * 1e-9

    def dac(self, currents: np.ndarray) -> np.ndarray:
        out = np.empty(9)
        sim_dac(self.tf, self.ti, np.asarray(currents, dtype=float), out)
        return out

    def command(self, currents: np.ndarray, apply_at_ns: int) -> None:
        """Schedule a command to reach the armatures at ``apply_at_ns`` (>= now)."""
        cur = np.asarray(currents, dtype=float)
        if cur.shape != (9,) or not sim_command(self.sf, self.si, self.tf, self.ti, cur,
                                                int(apply_at_ns)):
            raise ValueError("command: expected 9 finite phase currents")

    def safe_state(self) -> None:
        sim_safe_state(self.sf, self.si)

    def wrench(self, pose: np.ndarray | None = None) -> np.ndarray:
        """The armatures' wrench on the platen now (or at ``pose``), without bias and
        airflow."""
        out = np.empty(6)
        q = self.sf[0:6] if pose is None else np.asarray(pose, dtype=float)
        sim_wrench(self.sf, self.si, self.tf, self.ti, q, out)
        return out

    def sample_noise(self) -> np.ndarray:
        """The 15 standard normals a sample draws (field, electronics, laser)."""
        n, out = self.noise, self._noise
        out[0:6] = n.normal("hall.field", 6)
        out[6:12] = n.normal("hall.electronics", 6)
        out[12:15] = n.normal("laser", 3)
        return out

    def sample(self) -> Sample:
        sim_read(self.sf, self.si, self.tf, self.ti, self.sample_noise(), self._hall,
                 self._laser)
        return Sample(self.t, self._hall.copy(), self._laser.copy(), self.q, self.dq)

    def step(self, t_end_ns: int) -> None:
        """Integrate to t_end_ns (a pending command applied at its arrival), then the
        airflow's next value."""
        sim_step(self.sf, self.si, self.tf, self.ti, int(t_end_ns),
                 self.noise.normal("airflow", 6))
