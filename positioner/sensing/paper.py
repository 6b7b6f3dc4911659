"""The paper's decoder (Section III): eight sections per pitch, sensor switching every
quarter pitch, the alpha/beta combination of eqs. 6-7, multi-pitch tracking, psi by eq. 8.

Per axis two sensors whose spacing is eq. 1's (1/4 + n/2) pitch form a pair: x from A and B
(63.5 mm), y from A and C (88.9 mm). The normalised
reading of the first is s = sin(phi); the second, sin(phi + Delta), gives the quadrature
c = cos(phi) (for Delta = pi/2 it is the reading itself; for the rotated platen Delta follows
from the geometry and the last psi). Where |s| < |c| the first sensor is in its sensitive
interval (Fig. 3) and phi comes from arcsin(s); elsewhere from arccos(c) of the second: the
sensor switches every quarter pitch, and the signs of s and c with the switch split a pitch
into eight sections. In section k the angle is alpha_k * (primary) + beta_k * (secondary)
(eqs. 6-7 summed from the section's entry, so noise does not accumulate at switches), then
unwrapped against the last angle to count whole pitches.

Rotation (eq. 8): psi = atan((y_B - y_A) / AB). A and B sit at the same platen y, so B's y
channel has no quadrature partner; y_B - y_A is read from the arcsin of B's and of A's own
y channels, which carry the same harmonic error at the same angle, so it cancels (near A's
own wave peak, where that arcsin saturates, A's end moves over to the tracked pair angle).
Where B's channel is near its peak the triangle loses its sensitivity, so it is also read
along x, from C's x channel against A's (lever AC), and the two are combined with weights
by their sensitivity, as eqs. 6-7 combine the sensors of a pair. Where B and C both sit at a
peak (at home, near +9 deg) psi is unobservable to the triangles and the last psi carries it;
the shipped rotate-psi experiment turns where that does not happen.

The decoder knows nothing of field harmonics: that is the paper's method, and the source of
its cyclic error.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from positioner.stage.geometry import lever

from .common import (
    OK,
    S_ANGLES,
    S_GAPS,
    S_N,
    S_OFFSETS,
    S_POSE,
    S_PRIMARY,
    SINGULAR,
    DecoderTerms,
    normalise,
    vertical,
    wrap,
)

# (first sensor, second sensor, axis) of the two quadrature pairs: x at A, y at A
PAIRS = ((0, 1, 0), (0, 2, 1))
PSI_PRIOR = 0.005  # weight of the last psi, as a fraction of a fully sensitive triangle
PEAK_ZONE = 0.32  # rad: the reach of a 5th harmonic of a few % around a wave's peak
PEAK_SIN2 = math.sin(PEAK_ZONE) ** 2
SWITCH_HYSTERESIS = 0.1  # |s| vs |c| margin before the sensitive sensor of a pair changes
OFFSET_DECAY = math.exp(-1e-3 / 0.2)  # a switching offset fades with a 0.2 s time constant
TWO_PI = 2.0 * math.pi


@njit(cache=True, error_model="numpy")
def _clip(v: float) -> float:
    return -1.0 if v < -1.0 else (min(v, 1.0))


@njit(cache=True, error_model="numpy")
def section_angles(s: float, c: float, alpha: np.ndarray, beta: np.ndarray) -> tuple[
        float, float, int]:
    """The pair's angle from each sensor (arcsin of s, arccos of c) combined by the section's
    alpha/beta with the other, and the section 0..7 (by the plain |s| <= |c| rule)."""
    from_s = math.asin(_clip(s)) if c >= 0.0 else math.copysign(math.pi, s) - math.asin(_clip(s))
    from_c = math.copysign(math.acos(_clip(c)), s if s != 0.0 else 1.0)
    primary = from_s if abs(s) <= abs(c) else from_c
    section = int((primary % TWO_PI) // (math.pi / 4.0)) % 8
    a, b = alpha[section], beta[section]
    one = from_s + wrap(from_c - from_s)
    two = from_c + wrap(from_s - from_c)
    return wrap(a * from_s + b * one), wrap(a * from_c + b * two), section


@njit(cache=True, error_model="numpy")
def section_angle(s: float, c: float, alpha: np.ndarray, beta: np.ndarray) -> tuple[
        float, int]:
    """Electrical angle in (-pi, pi] and section 0..7 of a quadrature pair (s, c), from the
    sensor in its sensitive interval by the plain |s| <= |c| rule (no hysteresis)."""
    a_s, a_c, section = section_angles(s, c, alpha, beta)
    return (a_s if abs(s) <= abs(c) else a_c), section


@njit(cache=True, error_model="numpy")
def pair_inputs(t: DecoderTerms, n: np.ndarray, psi: float, tracked: np.ndarray,
                wx: np.ndarray, wy: np.ndarray, sc: np.ndarray) -> None:
    """The normalised channels turned back into the matrix axes (each sensor's axes turn
    with the platen's psi and its own rotation on it): wx, wy per sensor; and per quadrature
    pair the first sensor's reading s = sin(phi) and the quadrature c = cos(phi) that the
    second sensor, Delta further along, gives (sc = s0, c0, s1, c1); ``tracked`` holds the
    pairs' tracked angles (for a pair out of quadrature)."""
    for k in range(3):
        ca, sa = math.cos(psi + t.rotations[k]), math.sin(psi + t.rotations[k])
        wx[k] = ca * n[2 * k] - sa * n[2 * k + 1]
        wy[k] = sa * n[2 * k] + ca * n[2 * k + 1]
    c, s = math.cos(psi), math.sin(psi)
    for i in range(2):
        first, second, axis = PAIRS[i]
        dx, dy = lever(c, s, t.points[second, 0] - t.points[first, 0],
                       t.points[second, 1] - t.points[first, 1])
        delta = t.gamma1 * (dx if axis == 0 else dy)
        s1 = wx[first] if axis == 0 else wy[first]
        s2 = wx[second] if axis == 0 else wy[second]
        sd, cd = math.sin(delta), math.cos(delta)
        if abs(sd) > 0.2:
            q = (s2 - s1 * cd) / sd
        else:  # the pair is out of quadrature: take cos from the tracked angle's sign
            q = math.copysign(math.sqrt(max(0.0, 1.0 - s1 * s1)), math.cos(tracked[i]))
        sc[2 * i], sc[2 * i + 1] = s1, q


@njit(cache=True, error_model="numpy")
def _pair_weight(sa: float, sb: float) -> float:
    """1 / (1/sa + 1/sb): the inverse noise variance of the difference of two angles whose
    sensitivities (squared slopes, cos^2 of an arcsin angle) are sa and sb."""
    return sa * sb / (sa + sb + 1e-30)


@njit(cache=True, error_model="numpy")
def _nearest_branch(sin_value: float, expected: float) -> float:
    """The angle with this sine nearest the expected angle (arcsin has two per turn)."""
    a = math.asin(_clip(sin_value))
    b = math.pi - a
    da, db = wrap(a - expected), wrap(b - expected)
    return expected + (da if abs(da) <= abs(db) else db)


@njit(cache=True, error_model="numpy")
def _anchor(sin_value: float, tracked: float) -> tuple[float, float]:
    """A's end of a psi triangle: its own channel's angle where that is sensitive, the
    tracked pair angle (sensitivity 1/2 at worst, the switching point) towards the peak, a
    smooth blend between; and the sensitivity of the result. Within PEAK_ZONE of the peak
    only the tracked angle counts: there the two arcsin branches meet (a wave with harmonics
    peaks below 1, so its arcsin saturates short of pi/2) and the branch flips."""
    own = _nearest_branch(sin_value, tracked)
    w = max(0.0, math.cos(own) ** 2 - PEAK_SIN2) / (1.0 - PEAK_SIN2)
    return own + (1.0 - w) * wrap(tracked - own), max(w, 0.5)


@njit(cache=True, error_model="numpy")
def _solve(t: DecoderTerms, st: np.ndarray, n: np.ndarray, psi: float, prior: float,
           angles: np.ndarray, primaries: np.ndarray, offsets: np.ndarray,
           sections: np.ndarray) -> tuple[float, float, float]:
    """Decode the normalised channels turned back by ``psi``: returns (psi, x, y) and writes
    the tracked angles (4), the pairs' primary sensor and carried offset, the sections;
    ``prior`` is the last sample's psi. The state ``st`` is read, not written."""
    wx, wy, sc = np.empty(3), np.empty(3), np.empty(4)
    pair_inputs(t, n, psi, st[S_ANGLES:S_ANGLES + 2], wx, wy, sc)
    c, s = math.cos(psi), math.sin(psi)
    g = t.gamma1
    for i in range(2):
        s1, q = sc[2 * i], sc[2 * i + 1]
        prev = st[S_ANGLES + i] - st[S_OFFSETS + i]
        a_s, a_c, k = section_angles(s1, q, t.alpha, t.beta)
        # the sensor in its sensitive interval (Fig. 3): the one nearer its zero crossing,
        # switched with a little hysteresis so noise at a switching point cannot flip it
        last = int(st[S_PRIMARY + i])
        p = last
        if p < 0 or (p == 0 and abs(s1) > abs(q) + SWITCH_HYSTERESIS) or \
                (p == 1 and abs(q) > abs(s1) + SWITCH_HYSTERESIS):
            p = 0 if abs(s1) <= abs(q) else 1
        a_p, a_o = (a_s, a_c) if p == 0 else (a_c, a_s)
        a_p = prev + wrap(a_p - prev)  # multi-pitch tracking
        a_o = a_p + wrap(a_o - a_p)
        off = st[S_OFFSETS + i] * OFFSET_DECAY
        if 0 <= last != p:
            # where the two sensors' harmonic errors disagree, a switch would jump the
            # estimate by hundreds of micrometres: carry the difference and let it fade
            off += a_o - a_p
        angles[i] = a_p + off
        sections[i] = k
        primaries[i] = p
        offsets[i] = off
    ax, ay = t.points[0, 0], t.points[0, 1]
    bx, by = t.points[1, 0], t.points[1, 1]
    cx, cy = t.points[2, 0], t.points[2, 1]
    # eq. 8 along y: A and B sit at the same platen y, so their y channels read the same
    # wave a lever AB apart. Where A's own channel is sensitive its arcsin is used, so the
    # harmonic error both carry at the same electrical angle cancels in the difference;
    # towards its peak that arcsin is useless (the distorted wave never reaches 1), and A's
    # end of the triangle moves over to the tracked pair angle (always in a sensitive
    # interval). The difference is then as good as B's channel slope.
    ang_ay, sens_ay = _anchor(wy[0], angles[1])
    _, ab_y = lever(c, s, bx - ax, by - ay)
    exp_b = ang_ay + g * ab_y
    ang_b = _nearest_branch(wy[1], exp_b)
    psi_ab = math.atan(((ang_b - ang_ay) / g - (by - ay)) / t.ab)  # eq. 8
    # the same triangle read along x: C's x channel against A's, lever AC
    ang_ax, sens_ax = _anchor(wx[0], angles[0])
    ac_x, _ = lever(c, s, cx - ax, cy - ay)
    exp_c = ang_ax + g * ac_x
    ang_c = _nearest_branch(wx[2], exp_c)
    psi_ac = math.atan(-((ang_c - ang_ax) / g - (cx - ax)) / t.ac)
    # weights by sensitivity (inverse variance of the difference of two angles, each as
    # noisy as 1/sensitivity, times lever^2): the alpha/beta of eqs. 6-7 for rotation;
    # where B (or C) is near its wave's peak that triangle does not see psi, and the other
    # one, or the last psi (weight PSI_PRIOR), carries it through. B's and C's sensitivity is
    # judged at the angle the last psi predicts: their own arcsin cannot tell a peak (a wave
    # with harmonics peaks below 1, so its arcsin never reaches 90 deg)
    w_ab = t.ab ** 2 * _pair_weight(sens_ay, math.cos(exp_b) ** 2)
    w_ac = t.ac ** 2 * _pair_weight(sens_ax, math.cos(exp_c) ** 2)
    w_0 = PSI_PRIOR * (t.ab ** 2 + t.ac ** 2)
    psi_new = (w_ab * psi_ab + w_ac * psi_ac + w_0 * prior) / (w_ab + w_ac + w_0)
    angles[2], angles[3] = ang_b, ang_c
    xa, ya = angles[0] / g + t.origin_x, angles[1] / g + t.origin_y
    c, s = math.cos(psi_new), math.sin(psi_new)
    rx, ry = lever(c, s, ax, ay)
    return psi_new, xa - rx, ya - ry


@njit(cache=True, error_model="numpy")
def decode_paper(t: DecoderTerms, st: np.ndarray, hall: np.ndarray, laser: np.ndarray,
                 out: np.ndarray) -> int:
    """One sample of the paper's decoder."""
    psi0 = st[S_POSE + 5]
    z, th, ph, ok = vertical(t.laser_points, t.z0, laser, psi0)
    if not ok:
        return SINGULAR
    n, gaps = st[S_N:S_N + 6], st[S_GAPS:S_GAPS + 3]
    normalise(t, hall, z, th, ph, psi0, n, gaps)
    angles, prim, offs, sect = np.empty(4), np.empty(2), np.empty(2), np.empty(2)
    # The sensors' axes turn with the platen, so the readings are turned back by psi before
    # decoding; psi comes out of the decoding, so refine once with the new psi rather than
    # lag the turn by a sample.
    psi1, _, _ = _solve(t, st, n, psi0, psi0, angles, prim, offs, sect)
    psi, x, y = _solve(t, st, n, psi1, psi0, angles, prim, offs, sect)
    st[S_POSE], st[S_POSE + 1], st[S_POSE + 2] = x, y, z
    st[S_POSE + 3], st[S_POSE + 4], st[S_POSE + 5] = th, ph, psi
    st[S_ANGLES:S_ANGLES + 4] = angles
    st[S_PRIMARY:S_PRIMARY + 2] = prim
    st[S_OFFSETS:S_OFFSETS + 2] = offs
    out[0:6] = st[S_POSE:S_POSE + 6]
    out[6], out[7] = sect[0], sect[1]
    out[8], out[9], out[10] = angles[0] // TWO_PI, angles[1] // TWO_PI, 0.0
    return OK


@njit(cache=True, error_model="numpy")
def tracked_angles(t: DecoderTerms, x: float, y: float, psi: float, out: np.ndarray) -> None:
    """The electrical angles gamma1 (w - origin) of the four tracked sensor axes (x of A, y of
    A, y of B, x of C) at the platen pose (x, y, psi): what the decoder tracks there."""
    c, s = math.cos(psi), math.sin(psi)
    for i, (k, axis) in enumerate(((0, 0), (0, 1), (1, 1), (2, 0))):
        rx, ry = lever(c, s, t.points[k, 0], t.points[k, 1])
        w = x + rx - t.origin_x if axis == 0 else y + ry - t.origin_y
        out[i] = t.gamma1 * w


@njit(cache=True, error_model="numpy")
def reset_paper(t: DecoderTerms, st: np.ndarray, pose: np.ndarray) -> None:
    """Start tracking from a known pose (homing): the pitch count is not observable."""
    st[S_POSE:S_POSE + 6] = pose
    tracked_angles(t, pose[0], pose[1], pose[5], st[S_ANGLES:S_ANGLES + 4])
    st[S_PRIMARY:S_PRIMARY + 2] = -1.0
    st[S_OFFSETS:S_OFFSETS + 2] = 0.0
