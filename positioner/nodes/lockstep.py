"""The source's watchdog, and the lockstep schedule closed in one compiled call: samples,
controller, command at t_k + d, the D/A hold and the watchdog, for a block of samples of one
experiment on the simulated rig.

It is the Zenoh run's schedule with the bus taken out: per sample the readings at t_k (read
at the end of the previous period, as ``sim_rig.SimRig`` does), ``control_step``, the command
to the armatures at t_k + d (``stage.simulator.command``), the watchdog (``watchdog_due``, the
rule the source applies sample by sample), the plant and the airflow to t_k+1
(``stage.simulator.step``), then the next readings. The same functions, called in the same
order on the same noise, give the same bits as a Zenoh lockstep run. What the nodes would
publish comes back as arrays, one row per sample; events (a fault, the watchdog, a command
after the safe state) as per-sample flags. It runs without the GIL, so the recording of one
block goes on in another thread while the next one runs.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from positioner.control.controller import (
    COMMAND,
    CONTROL_OUT,
    O_CUR,
    control_step,
    unpack_controller,
)
from positioner.stage.packing import borrowed
from positioner.stage.simulator import (
    T_NS,
    command,
    read,
    safe_state,
    step,
    unpack_state,
    unpack_terms,
)

# per-sample flags
RESUMED = 1  # a command after the safe state: the stage is driven again
SAFE_ENTERED = 2  # the watchdog dropped the currents
BAD_COMMAND = 4  # the controller's currents were not finite: not applied

# the source's loop state (int64 array): whether the safe state holds (the watchdog dropped
# the currents, no command since), the arrival of the last command applied (-1: none yet)
L_SAFE, L_LAST_COMMAND = 0, 1
LOOP_STATE = 2

__all__ = ["BAD_COMMAND", "CONTROL_OUT", "LOOP_STATE", "L_LAST_COMMAND", "L_SAFE", "RESUMED",
           "SAFE_ENTERED", "closed_loop", "new_loop_state", "watchdog_due"]


def new_loop_state() -> np.ndarray:
    """The loop state of a run before its first sample: driven, no command yet."""
    loop = np.zeros(LOOP_STATE, dtype=np.int64)
    loop[L_LAST_COMMAND] = -1
    return loop


@njit(cache=True, error_model="numpy", nogil=True)
def watchdog_due(safe: int, answered: bool, t_next_ns: int, last_command_ns: int,
                 watchdog_ns: int) -> bool:
    """Whether the watchdog drops the currents after a sample: it went unanswered, the stage
    is not in its safe state already, and by the next sample no command will have been
    applied for ``watchdog_ns`` (counted from stamp 0 before the first one)."""
    return safe == 0 and not answered and t_next_ns - max(last_command_ns, 0) >= watchdog_ns


@njit(cache=True, error_model="numpy", nogil=True)
def closed_loop(n: int, sf: np.ndarray, si: np.ndarray, tf: np.ndarray, ti: np.ndarray,
                loop: np.ndarray, ctf: np.ndarray, cti: np.ndarray, cs: np.ndarray, knots: np.ndarray,
                table: np.ndarray, t0_s: float, period_ns: int, delay_ns: int,
                watchdog_ns: int, hall: np.ndarray, laser: np.ndarray,
                noise_read: np.ndarray, noise_air: np.ndarray, o_stamp: np.ndarray,
                o_hall: np.ndarray, o_laser: np.ndarray, o_pose: np.ndarray,
                o_twist: np.ndarray, o_ctl: np.ndarray, o_status: np.ndarray,
                o_flags: np.ndarray) -> None:
    """``n`` samples. ``loop``: the source's loop state (updated); ``hall``, ``laser``: the
    readings of the first sample (on return, of the next one); ``noise_read`` (n, 15) and ``noise_air`` (n, 6): the standard normals the
    periods draw. Rows out: stamp, readings, true pose and twist, the controller's output
    (``control.controller``'s layout), its status, the flags."""
    b = borrowed  # every argument outlives the call
    sf, si, tf, ti, ctf, cti, cs = b(sf), b(si), b(tf), b(ti), b(ctf), b(cti), b(cs)
    loop = b(loop)
    knots, table, hall, laser = b(knots), b(table), b(hall), b(laser)
    noise_read, noise_air, o_stamp, o_hall = b(noise_read), b(noise_air), b(o_stamp), b(o_hall)
    o_laser, o_pose, o_twist, o_ctl = b(o_laser), b(o_pose), b(o_twist), b(o_ctl)
    o_status, o_flags = b(o_status), b(o_flags)
    st, t = unpack_state(sf, si), unpack_terms(tf, ti)
    ct = unpack_controller(ctf, cti)
    for i in range(n):
        t_k = si[T_NS]
        o_stamp[i] = t_k
        o_hall[i] = hall
        o_laser[i] = laser
        o_pose[i] = st.q
        o_twist[i] = st.dq
        out = o_ctl[i]
        status = control_step(ct, cs, knots, table, t0_s, t_k * 1e-9, hall, laser, out)
        o_status[i] = status
        flags = 0
        answered = False
        if status == COMMAND:
            at = t_k + delay_ns
            if command(st, t, out[O_CUR:O_CUR + 9], at):
                answered = True
                loop[L_LAST_COMMAND] = at
                if loop[L_SAFE] != 0:
                    loop[L_SAFE] = 0
                    flags |= RESUMED
            else:
                flags |= BAD_COMMAND
        t_next = t_k + period_ns
        if watchdog_due(loop[L_SAFE], answered, t_next, loop[L_LAST_COMMAND], watchdog_ns):
            safe_state(st)
            loop[L_SAFE] = 1
            flags |= SAFE_ENTERED
        step(st, t, t_next, noise_air[i])
        read(st, t, noise_read[i, 0:6], noise_read[i, 6:12], noise_read[i, 12:15], hall,
             laser)
        o_flags[i] = flags
