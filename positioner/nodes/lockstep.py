"""The lockstep schedule closed in one compiled call: samples, controller, command at
t_k + d, the D/A hold and the watchdog, for a block of samples of one experiment.

It is the Zenoh run's schedule with the bus taken out: per sample the readings at t_k (read
at the end of the previous period, as ``source.SimSource`` does), ``control_step``, the
command to the armatures at t_k + d (``stage.simulator.command``), and
``stage.simulator.advance`` (watchdog, plant, airflow), then the next readings. The same
functions, called in the same order on the same noise, give the same bits as a Zenoh lockstep
run. What the nodes would publish comes back as arrays, one row per sample; events (a fault,
the watchdog, a command after the safe state) as per-sample flags. It runs without the GIL,
so the recording of one block goes on in another thread while the next one runs.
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
    SAFE,
    T_NS,
    advance,
    command,
    read,
    unpack_state,
    unpack_terms,
)

# per-sample flags
RESUMED = 1  # a command after the safe state: the stage is driven again
SAFE_ENTERED = 2  # the watchdog dropped the currents
BAD_COMMAND = 4  # the controller's currents were not finite: not applied

__all__ = ["BAD_COMMAND", "CONTROL_OUT", "RESUMED", "SAFE_ENTERED", "closed_loop"]


@njit(cache=True, error_model="numpy", nogil=True)
def closed_loop(n: int, sf: np.ndarray, si: np.ndarray, tf: np.ndarray, ti: np.ndarray,
                ctf: np.ndarray, cti: np.ndarray, cs: np.ndarray, knots: np.ndarray,
                table: np.ndarray, t0_s: float, period_ns: int, delay_ns: int,
                watchdog_ns: int, hall: np.ndarray, laser: np.ndarray,
                noise_read: np.ndarray, noise_air: np.ndarray, o_stamp: np.ndarray,
                o_hall: np.ndarray, o_laser: np.ndarray, o_pose: np.ndarray,
                o_twist: np.ndarray, o_ctl: np.ndarray, o_status: np.ndarray,
                o_flags: np.ndarray) -> None:
    """``n`` samples. ``hall``, ``laser``: the readings of the first sample (on return, of
    the next one); ``noise_read`` (n, 15) and ``noise_air`` (n, 6): the standard normals the
    periods draw. Rows out: stamp, readings, true pose and twist, the controller's output
    (``control.controller``'s layout), its status, the flags."""
    b = borrowed  # every argument outlives the call
    sf, si, tf, ti, ctf, cti, cs = b(sf), b(si), b(tf), b(ti), b(ctf), b(cti), b(cs)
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
            if command(st, t, out[O_CUR:O_CUR + 9], t_k + delay_ns):
                answered = True
                if si[SAFE] != 0:
                    si[SAFE] = 0
                    flags |= RESUMED
            else:
                flags |= BAD_COMMAND
        if advance(st, t, t_k, period_ns, answered, watchdog_ns, noise_air[i]):
            flags |= SAFE_ENTERED
        read(st, t, noise_read[i, 0:6], noise_read[i, 6:12], noise_read[i, 12:15], hall,
             laser)
        o_flags[i] = flags
