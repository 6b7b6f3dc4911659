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

from .common import DecodedPose, Normaliser, readings, wrap
from .params import DecoderParams

# (first sensor, second sensor, axis) of the two quadrature pairs: x at A, y at A
_PAIRS = ((0, 1, 0), (0, 2, 1))
_PSI_PRIOR = 0.005  # weight of the last psi, as a fraction of a fully sensitive triangle
_PEAK_ZONE = 0.32  # rad: the reach of a 5th harmonic of a few % around a wave's peak
_PEAK_SIN2 = math.sin(_PEAK_ZONE) ** 2
_SWITCH_HYSTERESIS = 0.1  # |s| vs |c| margin before the sensitive sensor of a pair changes
_OFFSET_DECAY = math.exp(-1e-3 / 0.2)  # a switching offset fades with a 0.2 s time constant


def _clip(v: float) -> float:
    return -1.0 if v < -1.0 else (1.0 if v > 1.0 else v)


def section_angles(s: float, c: float, alpha: tuple[float, ...],
                   beta: tuple[float, ...]) -> tuple[float, float, int]:
    """The pair's angle from each sensor (arcsin of s, arccos of c) combined by the section's
    alpha/beta with the other, and the section 0..7 (by the plain |s| <= |c| rule)."""
    from_s = math.asin(_clip(s)) if c >= 0.0 else math.copysign(math.pi, s) - math.asin(_clip(s))
    from_c = math.copysign(math.acos(_clip(c)), s if s != 0.0 else 1.0)
    primary = from_s if abs(s) <= abs(c) else from_c
    section = int(((primary % (2.0 * math.pi)) // (math.pi / 4.0))) % 8
    a, b = alpha[section], beta[section]
    one = from_s + wrap(from_c - from_s)
    two = from_c + wrap(from_s - from_c)
    return wrap(a * from_s + b * one), wrap(a * from_c + b * two), section


def section_angle(s: float, c: float, alpha: tuple[float, ...],
                  beta: tuple[float, ...]) -> tuple[float, int]:
    """Electrical angle in (-pi, pi] and section 0..7 of a quadrature pair (s, c), from the
    sensor in its sensitive interval by the plain |s| <= |c| rule (no hysteresis)."""
    a_s, a_c, section = section_angles(s, c, alpha, beta)
    return (a_s if abs(s) <= abs(c) else a_c), section


class PaperDecoder:
    name = "paper"

    def __init__(self, params: DecoderParams, start_pose: np.ndarray | None = None) -> None:
        self.p = params
        self.norm = Normaliser(params)
        self.g = float(params.gamma1)
        self._pts = [(float(x), float(y)) for x, y in self.norm.points]
        (ax, ay), (bx, by), (cx, cy) = self._pts
        self.ab = math.hypot(bx - ax, by - ay)  # eq. 8's AB
        self.ac = math.hypot(cx - ax, cy - ay)
        self._alpha = tuple(float(v) for v in params.alpha)
        ox, oy = (float(v) for v in params.field_origin_m)
        self._origin = (ox, oy, oy, ox)  # of the coordinates of _coords
        self._beta = tuple(float(v) for v in params.beta)
        self._rotations = tuple(float(r) for r in params.sensor_rotation_rad)
        self.reset(np.zeros(6) if start_pose is None else start_pose)

    def reset(self, pose: np.ndarray) -> None:
        """Start tracking from a known pose (homing): the pitch count is not observable."""
        self.pose = np.array(pose, dtype=float)
        self.angles = [self.g * (w - o) for w, o in zip(self._coords(self.pose), self._origin)]
        # per quadrature pair: which sensor is primary, and the carried switching offset
        self.primary = [-1, -1]
        self.offsets = [0.0, 0.0]

    def _coords(self, pose: np.ndarray) -> tuple[float, float, float, float]:
        """World x of A, y of A, y of B, x of C."""
        x, y, psi = float(pose[0]), float(pose[1]), float(pose[5])
        c, s = math.cos(psi), math.sin(psi)
        (ax, ay), (bx, by), (cx, cy) = self._pts
        return (x + c * ax - s * ay, y + s * ax + c * ay, y + s * bx + c * by,
                x + c * cx - s * cy)

    def decode(self, hall_v: np.ndarray, laser_m: np.ndarray) -> DecodedPose:
        hall, laser = readings(hall_v, laser_m)
        psi0 = float(self.pose[5])
        zthph = self.norm.vertical_f(laser, psi0)
        n, _ = self.norm.normalise_f(hall, zthph, psi0)
        # The sensors' axes turn with the platen, so the readings are turned back by psi
        # before decoding; psi comes out of the decoding, so refine once with the new psi
        # rather than lag the turn by a sample.
        psi1 = self._solve(n, psi0, psi0)[0]
        psi, x, y, angles, sections, state = self._solve(n, psi1, psi0)
        pose = np.array([x, y, zthph[0], zthph[1], zthph[2], psi])
        self.pose, self.angles = pose, angles
        self.primary, self.offsets = state
        two_pi = 2.0 * math.pi
        return DecodedPose(pose, sections[0], sections[1], int(angles[0] // two_pi),
                           int(angles[1] // two_pi))

    def pair_inputs(self, n: list[float], psi: float) -> tuple[
            list[float], list[float], list[tuple[float, float]]]:
        """The normalised channels turned back into the matrix axes (each sensor's axes
        turn with the platen's psi and its own rotation on it): wx, wy per sensor; and per
        quadrature pair the first sensor's reading s = sin(phi) and the quadrature c =
        cos(phi) that the second sensor, Delta further along, gives."""
        wx, wy = [], []
        for k, rho in enumerate(self._rotations):
            ca, sa = math.cos(psi + rho), math.sin(psi + rho)
            wx.append(ca * n[2 * k] - sa * n[2 * k + 1])
            wy.append(sa * n[2 * k] + ca * n[2 * k + 1])
        c, s = math.cos(psi), math.sin(psi)
        world = (wx, wy)
        pts = self._pts
        pairs = []
        for i, (first, second, axis) in enumerate(_PAIRS):
            dx = pts[second][0] - pts[first][0]
            dy = pts[second][1] - pts[first][1]
            delta = self.g * ((c * dx - s * dy) if axis == 0 else (s * dx + c * dy))
            s1, s2 = world[axis][first], world[axis][second]
            sd, cd = math.sin(delta), math.cos(delta)
            if abs(sd) > 0.2:
                q = (s2 - s1 * cd) / sd
            else:  # the pair is out of quadrature: take cos from the tracked angle's sign
                q = math.copysign(math.sqrt(max(0.0, 1.0 - s1 * s1)), math.cos(self.angles[i]))
            pairs.append((s1, q))
        return wx, wy, pairs

    def _solve(self, n: list[float], psi: float, prior: float) -> tuple[
            float, float, float, list[float], list[int], tuple[list[int], list[float]]]:
        """Decode the normalised channels turned back by ``psi``: psi, x, y, the tracked
        angles, the sections and the switching state; ``prior`` is the last sample's psi."""
        wx, wy, pairs = self.pair_inputs(n, psi)
        c, s = math.cos(psi), math.sin(psi)
        pts = self._pts
        g = self.g
        sections: list[int] = []
        angles: list[float] = []
        primaries: list[int] = []
        offsets: list[float] = []
        for i, (s1, q) in enumerate(pairs):
            prev = self.angles[i] - self.offsets[i]
            a_s, a_c, k = section_angles(s1, q, self._alpha, self._beta)
            # the sensor in its sensitive interval (Fig. 3): the one nearer its zero crossing,
            # switched with a little hysteresis so noise at a switching point cannot flip it
            p = self.primary[i]
            if p < 0 or (p == 0 and abs(s1) > abs(q) + _SWITCH_HYSTERESIS) or \
                    (p == 1 and abs(q) > abs(s1) + _SWITCH_HYSTERESIS):
                p = 0 if abs(s1) <= abs(q) else 1
            a_p, a_o = (a_s, a_c) if p == 0 else (a_c, a_s)
            a_p = prev + wrap(a_p - prev)  # multi-pitch tracking
            a_o = a_p + wrap(a_o - a_p)
            off = self.offsets[i] * _OFFSET_DECAY
            if 0 <= self.primary[i] != p:
                # where the two sensors' harmonic errors disagree, a switch would jump the
                # estimate by hundreds of micrometres: carry the difference and let it fade
                off += a_o - a_p
            angles.append(a_p + off)
            sections.append(k)
            primaries.append(p)
            offsets.append(off)
        (ax, ay), (bx, by), (cx, cy) = pts
        # eq. 8 along y: A and B sit at the same platen y, so their y channels read the same
        # wave a lever AB apart. Where A's own channel is sensitive its arcsin is used, so the
        # harmonic error both carry at the same electrical angle cancels in the difference;
        # towards its peak that arcsin is useless (the distorted wave never reaches 1), and A's
        # end of the triangle moves over to the tracked pair angle (always in a sensitive
        # interval). The difference is then as good as B's channel slope.
        ang_ay, sens_ay = _anchor(wy[0], angles[1])
        exp_b = ang_ay + g * (s * (bx - ax) + c * (by - ay))
        ang_b = _nearest_branch(wy[1], exp_b)
        psi_ab = math.atan(((ang_b - ang_ay) / g - (by - ay)) / self.ab)  # eq. 8
        # the same triangle read along x: C's x channel against A's, lever AC
        ang_ax, sens_ax = _anchor(wx[0], angles[0])
        exp_c = ang_ax + g * (c * (cx - ax) - s * (cy - ay))
        ang_c = _nearest_branch(wx[2], exp_c)
        psi_ac = math.atan(-((ang_c - ang_ax) / g - (cx - ax)) / self.ac)
        # weights by sensitivity (inverse variance of the difference of two angles, each as
        # noisy as 1/sensitivity, times lever^2): the alpha/beta of eqs. 6-7 for rotation;
        # where B (or C) is near its wave's peak that triangle does not see psi, and the other
        # one, or the last psi (weight _PSI_PRIOR), carries it through. B's and C's
        # sensitivity is judged at the angle the last psi predicts: their own arcsin cannot
        # tell a peak (a wave with harmonics peaks below 1, so its arcsin never reaches 90 deg)
        w_ab = self.ab ** 2 * _pair_weight(sens_ay, math.cos(exp_b) ** 2)
        w_ac = self.ac ** 2 * _pair_weight(sens_ax, math.cos(exp_c) ** 2)
        w_0 = _PSI_PRIOR * (self.ab ** 2 + self.ac ** 2)
        psi_new = (w_ab * psi_ab + w_ac * psi_ac + w_0 * prior) / (w_ab + w_ac + w_0)
        angles += [ang_b, ang_c]
        ox, oy = self._origin[0], self._origin[1]
        xa, ya = angles[0] / g + ox, angles[1] / g + oy
        c, s = math.cos(psi_new), math.sin(psi_new)
        return (psi_new, xa - (c * ax - s * ay), ya - (s * ax + c * ay), angles, sections,
                (primaries, offsets))


def _pair_weight(sa: float, sb: float) -> float:
    """1 / (1/sa + 1/sb): the inverse noise variance of the difference of two angles whose
    sensitivities (squared slopes, cos^2 of an arcsin angle) are sa and sb."""
    return sa * sb / (sa + sb + 1e-30)


def _anchor(sin_value: float, tracked: float) -> tuple[float, float]:
    """A's end of a psi triangle: its own channel's angle where that is sensitive, the
    tracked pair angle (sensitivity 1/2 at worst, the switching point) towards the peak, a
    smooth blend between; and the sensitivity of the result. Within _PEAK_ZONE of the peak
    only the tracked angle counts: there the two arcsin branches meet (a wave with harmonics
    peaks below 1, so its arcsin saturates short of pi/2) and the branch flips."""
    own = _nearest_branch(sin_value, tracked)
    w = max(0.0, math.cos(own) ** 2 - _PEAK_SIN2) / (1.0 - _PEAK_SIN2)
    return own + (1.0 - w) * wrap(tracked - own), max(w, 0.5)


def _nearest_branch(sin_value: float, expected: float) -> float:
    """The angle with this sine nearest the expected angle (arcsin has two per turn)."""
    a = math.asin(_clip(sin_value))
    b = math.pi - a
    da, db = wrap(a - expected), wrap(b - expected)
    return expected + (da if abs(da) <= abs(db) else db)
