"""Reference-free calibration of the Hall sensors from a recorded scan (DESIGN.md section 6).

Everything here works from what a real rig records while the platen scans: the six Hall
voltages and the three laser distances. No reference position is used (``truth/pose`` is only
ever read by ``report`` to score a fit in the simulator). Three stages:

1. **Heydemann.** The Lissajous curve of each quadrature pair (A_x/B_x, C_x/B_x, A_y/C_y,
   B_y/C_y: sensors eq. 1's quarter pitch apart) is an ellipse; a conic fitted through it gives
   each channel's offset and amplitude and the pair's phase. These start the next stage.
2. **The rich model.** Every channel is ``V = offset + S gain b1 e^(-gamma1 gap) f(pose)``
   with ``f`` the field series of ``stage.field.sensor_field`` at the sensor's own place,
   rotation and height (its height sets its 5th and 9th harmonic content). The platen is rigid,
   so the three sensors must agree on one pose per sample: the fit solves every sample's
   (x, y, psi) by the quadrature decoder's Gauss-Newton step and fits the 21 sensor
   parameters to what is left (variable projection; scipy ``least_squares``). Three
   directions are not observable without a reference and are fixed by convention: the mean
   placement error of the three sensors is zero (a shift of the platen frame) and so is their
   mean rotation (a turn of it, with psi).
3. **The paper's model** on that geometry: omega and offset per channel (eqs. 2-5), fitted
   as the pure sinusoid the paper's decoder assumes, and the alpha/beta factors of the eight
   sections (eqs. 6-7), fitted so the paper's decoder reads the rich model's angles as well as
   a per-section weighting of its two sensors can.

Every parameter carries its standard uncertainty (the least-squares covariance scaled by the
residual variance), every stage its residuals.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from positioner.sensing.common import Normaliser, wrap
from positioner.sensing.decoder import PaperDecoder, QuadratureDecoder
from positioner.sensing.paper import section_angles
from positioner.sensing.params import DecoderParams, datasheet
from positioner.sensing.quadrature import gauss_newton_many
from positioner.stage.field import sensor_field_many
from positioner.stage.harmonics import harmonic_amplitudes
from positioner.stage.params import PITCH_M, RigParams
from positioner.stage.sensors import HALL_CHANNELS

# A pair's first channel, its partner (a quarter pitch on along the same axis).
PAIRS = (("A_x", "B_x"), ("C_x", "B_x"), ("A_y", "C_y"), ("B_y", "C_y"))
MAX_SAMPLES = 4000  # samples the rich fit uses, spread evenly over the scan
INNER_ITERATIONS = 3  # Gauss-Newton steps per sample and evaluation (quadratic: converged)
SIGMA0_V = 30e-6  # residual scale (the order of the sensor noise; only a scale)
ELLIPSE_BINS = 64


class CalibrationError(ValueError):
    """A scan that cannot be calibrated from; the message is one line."""


# -- the scan ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Scan:
    """The samples of one calibration scan: Hall voltages and laser distances paired by seq."""

    seq: np.ndarray  # (N,)
    stamp_ns: np.ndarray  # (N,)
    hall_v: np.ndarray  # (N, 6)
    laser_m: np.ndarray  # (N, 3)
    start: np.ndarray  # (6,) the homed pose the scan began from (decoders start there)
    source: str = ""

    @property
    def t0_ns(self) -> int:
        return int(self.stamp_ns[0])

    @property
    def t1_ns(self) -> int:
        return int(self.stamp_ns[-1])

    def digest(self) -> str:
        """sha256 of the data (seq, stamps, voltages, distances, little-endian): the same
        samples give the same digest however they were collected."""
        h = hashlib.sha256()
        for a, dt in ((self.seq, "<u8"), (self.stamp_ns, "<i8"), (self.hall_v, "<f8"),
                      (self.laser_m, "<f8")):
            h.update(np.ascontiguousarray(a, dtype=dt).tobytes())
        return h.hexdigest()


def scan_from_channels(hall: dict[str, np.ndarray], laser: dict[str, np.ndarray],
                       t0_ns: int, t1_ns: int, start: np.ndarray, source: str = "") -> Scan:
    """The scan between two stamps (inclusive) from decoded ``sensors/hall`` and
    ``sensors/laser`` columns; samples are paired by seq."""
    hs = (hall["stamp_ns"] >= t0_ns) & (hall["stamp_ns"] <= t1_ns)
    ls = (laser["stamp_ns"] >= t0_ns) & (laser["stamp_ns"] <= t1_ns)
    common, hi, li = np.intersect1d(hall["seq"][hs], laser["seq"][ls], return_indices=True)
    if common.size == 0:
        raise CalibrationError("no paired Hall and laser samples in the scan's time range")
    h_idx, l_idx = np.flatnonzero(hs)[hi], np.flatnonzero(ls)[li]
    return Scan(common.astype(np.uint64), hall["stamp_ns"][h_idx].astype(np.int64),
                np.asarray(hall["volts"][h_idx], dtype=float),
                np.asarray(laser["distances"][l_idx], dtype=float),
                np.asarray(start, dtype=float), source)


# -- stage 1: Heydemann ellipses ------------------------------------------------------------

@dataclass(frozen=True)
class Ellipse:
    """u = cu + au sin(t), v = cv + av sin(t + phase): a pair's Lissajous curve."""

    pair: tuple[str, str]
    center_v: tuple[float, float]
    amplitude_v: tuple[float, float]
    phase_rad: float
    residual_v: float  # rms distance of the binned curve from the ellipse, along v


def fit_ellipse(u: np.ndarray, v: np.ndarray, pair: tuple[str, str] = ("u", "v")) -> Ellipse:
    """Heydemann's correction parameters of one quadrature pair from its Lissajous curve.

    The curve is first binned by its angle about its rough centre (the median point per bin),
    so that where the platen dwelt does not outweigh where it moved; a general conic
    a u^2 + b v^2 + c uv + d u + e v + f = 0 is fitted through the bins (smallest singular
    vector on centred, scaled data) and turned into centre, amplitudes and phase: for
    U = sin t, V = sin(t + p) the curve is U^2 + V^2 - 2 cos(p) U V = sin^2 p."""
    u0, v0 = 0.5 * (u.max() + u.min()), 0.5 * (v.max() + v.min())
    su, sv = 0.5 * np.ptp(u) or 1.0, 0.5 * np.ptp(v) or 1.0
    x, y = (u - u0) / su, (v - v0) / sv
    ang = np.arctan2(y, x)
    bins = np.floor((ang + math.pi) / (2 * math.pi) * ELLIPSE_BINS).astype(int) % ELLIPSE_BINS
    pts = [(np.median(x[bins == b]), np.median(y[bins == b])) for b in range(ELLIPSE_BINS)
           if np.any(bins == b)]
    if len(pts) < ELLIPSE_BINS // 2:
        raise CalibrationError(f"pair {pair[0]}/{pair[1]}: the scan does not sweep its "
                               f"Lissajous curve through a full period ({len(pts)} of "
                               f"{ELLIPSE_BINS} angle bins)")
    px, py = np.array(pts).T
    m = np.column_stack([px * px, py * py, px * py, px, py, np.ones_like(px)])
    a, b, c, d, e, f = np.linalg.svd(m)[2][-1]
    if a < 0:
        a, b, c, d, e, f = -a, -b, -c, -d, -e, -f
    det = 4 * a * b - c * c
    if a <= 0 or b <= 0 or det <= 0:
        raise CalibrationError(f"pair {pair[0]}/{pair[1]}: its Lissajous curve is not an "
                               "ellipse (the scan does not move this pair in quadrature)")
    xc = (c * e - 2 * b * d) / det
    yc = (c * d - 2 * a * e) / det
    f0 = a * xc * xc + b * yc * yc + c * xc * yc + d * xc + e * yc + f
    cos_p = -c / (2 * math.sqrt(a * b))
    sin_p = math.sqrt(max(1e-12, 1.0 - cos_p * cos_p))
    ax, ay = sin_p * math.sqrt(-f0 / a), sin_p * math.sqrt(-f0 / b)
    # the bins' radial distance from the curve: on it U^2 + V^2 - 2 cos(p) U V = sin^2 p
    uu, vv = (px - xc) / ax, (py - yc) / ay
    radial = np.sqrt(np.maximum(uu * uu + vv * vv - 2 * cos_p * uu * vv, 0.0)) / sin_p - 1.0
    resid = float(np.sqrt(np.mean(radial ** 2))) * 0.5 * (ax * su + ay * sv)
    return Ellipse(pair, (u0 + xc * su, v0 + yc * sv), (ax * su, ay * sv),
                   math.acos(cos_p), resid)


# -- stage 2: the rich model ----------------------------------------------------------------

# Order of the physical parameters (SI): gains 6, offsets 6 (V), heights 3 (m), placement
# errors 6 (A_x, A_y, B_x, B_y, C_x, C_y; m), rotations 3 (rad).
N_PHYS = 24
# Free parameters: gains 6, offsets 6 (mV), heights 3 (mm), placement errors of B and C 4
# (mm), rotations of B and C 2 (mrad); A's placement error and rotation are minus the sum of
# B's and C's (the gauge: zero mean).
N_FREE = 21


def _gauge_map() -> np.ndarray:
    """T (24 x 21): physical = T @ free (SI from the free vector's units)."""
    t = np.zeros((N_PHYS, N_FREE))
    t[0:6, 0:6] = np.eye(6)
    t[6:12, 6:12] = np.eye(6) * 1e-3
    t[12:15, 12:15] = np.eye(3) * 1e-3
    for axis in range(2):  # B and C placement; A = -(B + C)
        for j, k in enumerate((1, 2)):
            t[15 + 2 * k + axis, 15 + 2 * j + axis] = 1e-3
            t[15 + axis, 15 + 2 * j + axis] = -1e-3
    for j, k in enumerate((1, 2)):
        t[21 + k, 19 + j] = 1e-3
        t[21, 19 + j] = -1e-3
    return t


GAUGE = _gauge_map()


@dataclass
class RichFit:
    """The rich model's values and standard uncertainties (SI), and its residuals."""

    gains: np.ndarray  # (6,)
    offsets_v: np.ndarray  # (6,)
    heights_m: np.ndarray  # (3,) above the armature plane
    points_m: np.ndarray  # (3, 2) platen-frame places (the design's plus the fitted errors)
    rotations_rad: np.ndarray  # (3,)
    sigma: dict[str, np.ndarray]  # name -> standard uncertainty of the same shape
    harmonics: np.ndarray  # (3, H-1): each sensor's bn/b1 at its own height (5th, 9th)
    residual_rms_v: np.ndarray  # (6,)
    noise_v: float  # the residual's standard deviation, dof-corrected
    samples: int
    evaluations: int
    poses: np.ndarray = field(repr=False)  # (N, 3) each fit sample's solved x, y, psi
    vertical: np.ndarray = field(repr=False)  # (N, 3) z, theta, phi from the lasers
    index: np.ndarray = field(repr=False)  # (N,) which scan samples were used

    def params(self, design: RigParams, name: str) -> DecoderParams:
        """The quadrature decoder's record: omega, offset, the measured geometry, harmonics
        from the field model (their size at each sensor follows from its height)."""
        base = datasheet(design)
        gap_ref = design.z0_m + float(np.mean(self.heights_m))
        b1 = harmonic_amplitudes(design.mu0_ms_t, design.harmonics)[0]
        amp = design.hall.sensitivity_v_per_t * self.gains * b1 * math.exp(
            -design.gamma1 * gap_ref)
        return base.with_(
            omega=tuple(float(1.0 / a) for a in amp), offset_v=_tuple(self.offsets_v),
            gap_ref_m=gap_ref, sensor_points_m=tuple(_tuple(p) for p in self.points_m),
            sensor_rotation_rad=_tuple(self.rotations_rad),
            sensor_height_offset_m=_tuple(self.heights_m), source=name)


class _RichModel:
    """The rich model's residuals for a free parameter vector, every sample's pose solved."""

    def __init__(self, scan: Scan, index: np.ndarray, design: RigParams,
                 start_poses: np.ndarray, vertical: np.ndarray) -> None:
        self.v = scan.hall_v[index]
        self.vertical = vertical
        self.design = design
        self.start = np.ascontiguousarray(start_poses)
        self.points0 = np.asarray(design.sensor_points_m, dtype=float)
        self.orders = np.asarray(design.harmonics, dtype=float)
        bn = harmonic_amplitudes(design.mu0_ms_t, design.harmonics)
        self.ratios = bn / bn[0]
        self.k_v = design.hall.sensitivity_v_per_t * bn[0]  # V per unit gain at zero gap
        self.evaluations = 0

    def physical(self, free: np.ndarray) -> tuple[np.ndarray, ...]:
        p = GAUGE @ free
        gains, offsets, heights = p[0:6], p[6:12], p[12:15]
        points = self.points0 + p[15:21].reshape(3, 2)
        return gains, offsets, heights, points, p[21:24]

    def evaluate(self, free: np.ndarray, start: np.ndarray | None = None) -> tuple[
            np.ndarray, np.ndarray]:
        """Scaled residuals (6N,) and the solved poses (N, 3)."""
        self.evaluations += 1
        d = self.design
        gains, offsets, heights, points, rotations = self.physical(free)
        start = self.start if start is None else start
        psi = start[:, 2]
        c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
        rx = c * points[:, 0] - s * points[:, 1]
        ry = s * points[:, 0] + c * points[:, 1]
        z, th, ph = (self.vertical[:, i:i + 1] for i in range(3))
        gaps = np.ascontiguousarray(d.z0_m + heights + z + ry * th - rx * ph)
        amp = self.k_v * np.repeat(np.exp(-d.gamma1 * gaps), 2, axis=1) * gains
        ox, oy = (float(v) for v in d.field_origin_m)
        poses = gauss_newton_many(
            np.ascontiguousarray((self.v - offsets) / amp), np.ascontiguousarray(amp * amp),
            start, gaps, np.ascontiguousarray(points), np.ascontiguousarray(rotations),
            self.ratios, self.orders, d.gamma1, ox, oy, INNER_ITERATIONS)
        rel, _ = sensor_field_many(poses, gaps, np.ascontiguousarray(points),
                                   np.ascontiguousarray(rotations), self.ratios, self.orders,
                                   d.gamma1, ox, oy)
        r = (self.v - offsets - amp * rel) / SIGMA0_V
        return np.nan_to_num(r, nan=1e6).ravel(), poses


def _vertical(scan: Scan, index: np.ndarray, psi: np.ndarray, params: DecoderParams
              ) -> np.ndarray:
    """(z, theta, phi) of the used samples from the lasers (the design's laser geometry)."""
    norm = Normaliser(params)
    return np.array([norm.vertical(scan.laser_m[i], float(p)) for i, p in zip(index, psi)])


def _track(scan: Scan, index: np.ndarray, params: DecoderParams) -> np.ndarray:
    """Each used sample's (x, y, psi) by the quadrature decoder on ``params``, tracked from
    the scan's homed start through every pitch (the starting poses of the rich fit)."""
    dec = QuadratureDecoder(params, start_pose=scan.start, iterations=2)
    out = np.empty((index.size, 3))
    for j, i in enumerate(index):
        p = dec.decode(scan.hall_v[i], scan.laser_m[i]).pose
        out[j] = p[0], p[1], p[5]
    return out


def fit_rich(scan: Scan, design: RigParams, ellipses: list[Ellipse],
             progress: Callable[[str], None] | None = None) -> RichFit:
    """Stage 2: the sensors' gains, offsets, heights, places and rotations, and every used
    sample's pose, from the voltages alone (see the module docstring)."""
    n = scan.hall_v.shape[0]
    index = np.unique(np.linspace(0, n - 1, min(n, MAX_SAMPLES)).round().astype(np.int64))
    base = datasheet(design)
    # start: the ellipses' offsets and amplitudes, the drawing's geometry
    offsets, amps = np.zeros(6), np.zeros(6)
    counts = np.zeros(6)
    for e in ellipses:
        for name, c, a in zip(e.pair, e.center_v, e.amplitude_v):
            j = HALL_CHANNELS.index(name)
            offsets[j] += c
            amps[j] += a
            counts[j] += 1
    offsets, amps = offsets / counts, amps / counts
    b1 = harmonic_amplitudes(design.mu0_ms_t, design.harmonics)[0]
    heights0 = np.asarray(base.sensor_height_offset_m)
    unit = design.hall.sensitivity_v_per_t * b1 * math.exp(-design.gamma1 * base.gap_ref_m)
    gains0 = amps / unit
    start_params = base.with_(omega=tuple(float(1 / a) for a in amps),
                              offset_v=_tuple(offsets))
    if progress:
        progress("tracking the scan on the ellipses' parameters")
    poses = _track(scan, index, start_params)
    vertical = _vertical(scan, index, poses[:, 2], base)
    free0 = np.concatenate([gains0, offsets * 1e3, heights0 * 1e3, np.zeros(6)])
    model = _RichModel(scan, index, design, poses, vertical)
    res = None
    for rnd in range(2):  # the second round starts every sample's solve from the first's
        if progress:
            progress(f"fitting the rich model (round {rnd + 1} of 2, {index.size} samples)")
        res = least_squares(lambda f: model.evaluate(f)[0], free0, method="trf",
                            x_scale="jac", diff_step=1e-7, xtol=1e-12, ftol=1e-12,
                            gtol=1e-12, max_nfev=200)
        free0 = res.x
        model.start = np.ascontiguousarray(model.evaluate(res.x)[1])
    assert res is not None
    r, poses = model.evaluate(res.x)
    _check_coverage(poses)
    m, p = r.size, N_FREE
    dof = m - 3 * index.size - p
    s2 = float(np.sum(r * r)) / dof
    try:
        cov_free = np.linalg.inv(res.jac.T @ res.jac) * s2
    except np.linalg.LinAlgError:
        raise CalibrationError("the scan does not determine every sensor parameter (singular "
                               "fit): scan at least one pitch in x and in y") from None
    cov = GAUGE @ cov_free @ GAUGE.T
    # (the residuals' scale SIGMA0_V cancels: J and s2 carry it both ways)
    sig_v = np.sqrt(np.maximum(np.diag(cov), 0.0))  # SI, as the physical vector
    gains, offs, heights, points, rotations = model.physical(res.x)
    orders = np.asarray(design.harmonics[1:], dtype=float)
    ratios = model.ratios[1:]
    gap0 = design.z0_m + heights
    harm = ratios[None, :] * np.exp(-(orders[None, :] - 1) * design.gamma1 * gap0[:, None])
    harm_sig = np.abs(harm * (orders[None, :] - 1) * design.gamma1) * sig_v[12:15, None]
    resid_v = (r.reshape(-1, 6) * SIGMA0_V)
    return RichFit(
        gains=gains, offsets_v=offs, heights_m=heights, points_m=points,
        rotations_rad=rotations,
        sigma={"gains": sig_v[0:6], "offsets_v": sig_v[6:12], "heights_m": sig_v[12:15],
               "points_m": sig_v[15:21].reshape(3, 2), "rotations_rad": sig_v[21:24],
               "harmonics": harm_sig},
        harmonics=harm, residual_rms_v=np.sqrt(np.mean(resid_v ** 2, axis=0)),
        noise_v=math.sqrt(s2) * SIGMA0_V, samples=int(index.size),
        evaluations=model.evaluations, poses=poses, vertical=vertical, index=index)


def _check_coverage(poses: np.ndarray) -> None:
    for i, axis in enumerate("xy"):
        span = float(np.ptp(poses[:, i]))
        if span < PITCH_M:
            raise CalibrationError(f"the scan moves {span * 1e3:.1f} mm in {axis}: a "
                                   f"calibration needs at least one pitch "
                                   f"({PITCH_M * 1e3:.1f} mm), and the shipped scan two")


# -- stage 3: the paper's model -------------------------------------------------------------

@dataclass
class PaperFit:
    omega: np.ndarray  # (6,) 1/V
    offsets_v: np.ndarray  # (6,)
    alpha: np.ndarray  # (8,) beta = 1 - alpha
    sigma: dict[str, np.ndarray]
    residual_rms_v: np.ndarray  # (6,) of the pure-sinusoid model of eqs. 2-5
    section_samples: np.ndarray  # (8,)
    angle_error_um: tuple[float, float]  # rms of the paper's angle less the rich model's, x, y

    def params(self, rich: DecoderParams, name: str) -> DecoderParams:
        return rich.with_(omega=_tuple(self.omega), offset_v=_tuple(self.offsets_v),
                          alpha=_tuple(self.alpha), beta=_tuple(1.0 - self.alpha),
                          harmonic_ratio=(0.0,) * len(rich.harmonic_ratio), source=name)


def fit_paper(scan: Scan, rich: RichFit, rich_params: DecoderParams) -> PaperFit:
    """Stage 3: eqs. 2-5 and 6-7 on the rich model's geometry, against its solved poses."""
    p = rich_params
    g = p.gamma1
    ox, oy = p.field_origin_m
    x, y, psi = rich.poses.T
    z, th, ph = rich.vertical.T
    v = scan.hall_v[rich.index]
    omega, offsets = np.empty(6), np.empty(6)
    s_omega, s_off, resid = np.empty(6), np.empty(6), np.empty(6)
    for k in range(3):
        px, py = rich.points_m[k]
        c, s = np.cos(psi), np.sin(psi)
        rx, ry = c * px - s * py, s * px + c * py
        sx, sy = np.sin(g * (x + rx - ox)), np.sin(g * (y + ry - oy))
        gap = p.z0_m + rich.heights_m[k] + z + ry * th - rx * ph
        decay = np.exp(-g * (gap - p.gap_ref_m))
        a = psi + rich.rotations_rad[k]
        readings = (np.cos(a) * sx + np.sin(a) * sy, -np.sin(a) * sx + np.cos(a) * sy)
        for axis, reading in enumerate(readings):
            j = 2 * k + axis
            cols = np.column_stack([np.ones_like(reading), decay * reading])
            sol, *_ = np.linalg.lstsq(cols, v[:, j], rcond=None)
            r = v[:, j] - cols @ sol
            s2 = float(r @ r) / (r.size - 2)
            cov = np.linalg.inv(cols.T @ cols) * s2
            offsets[j], amp = sol
            omega[j] = 1.0 / amp
            s_off[j] = math.sqrt(cov[0, 0])
            s_omega[j] = math.sqrt(cov[1, 1]) / amp ** 2
            resid[j] = math.sqrt(float(np.mean(r * r)))
    # eqs. 6-7: per section, alpha weights the sensitive sensor, beta = 1 - alpha the other
    params = p.with_(omega=_tuple(omega), offset_v=_tuple(offsets))
    dec = PaperDecoder(params, start_pose=scan.start)
    prim, other, sect, axis_of = [], [], [], []
    ones, zeros = np.ones(8), np.zeros(8)
    (ax_, ay_), _, _ = rich.points_m
    for i in range(rich.index.size):
        zthph = (float(z[i]), float(th[i]), float(ph[i]))
        n, _ = dec.norm.normalise(v[i], zthph, float(psi[i]))
        _, _, pairs = dec.pair_inputs(n, float(psi[i]))
        c, s = math.cos(psi[i]), math.sin(psi[i])
        refs = (g * (x[i] + c * ax_ - s * ay_ - ox), g * (y[i] + s * ax_ + c * ay_ - oy))
        for pair, ((s1, q), ref) in enumerate(zip(pairs, refs)):
            a_s, a_c, k = section_angles(s1, q, ones, zeros)
            e_s, e_c = wrap(a_s - ref), wrap(a_c - ref)
            sensitive_s = abs(s1) <= abs(q)
            prim.append(e_s if sensitive_s else e_c)
            other.append(e_c if sensitive_s else e_s)
            sect.append(k)
            axis_of.append(pair)
    e_p, e_o, sect_a = np.array(prim), np.array(other), np.array(sect)
    alpha, s_alpha, counts = np.ones(8), np.zeros(8), np.zeros(8, dtype=int)
    comb = e_p.copy()
    for k in range(8):
        sel = sect_a == k
        counts[k] = int(sel.sum())
        d = e_p[sel] - e_o[sel]
        if counts[k] < 10 or float(d @ d) == 0.0:
            continue
        alpha[k] = -float(e_o[sel] @ d) / float(d @ d)
        comb[sel] = alpha[k] * e_p[sel] + (1 - alpha[k]) * e_o[sel]
        r = comb[sel]
        s_alpha[k] = math.sqrt(float(r @ r) / max(1, counts[k] - 1) / float(d @ d))
    axis_a = np.array(axis_of)
    err = tuple(float(np.sqrt(np.mean(comb[axis_a == a] ** 2))) / g * 1e6 for a in (0, 1))
    return PaperFit(omega=omega, offsets_v=offsets, alpha=alpha,
                    sigma={"omega": s_omega, "offsets_v": s_off, "alpha": s_alpha},
                    residual_rms_v=resid, section_samples=counts,
                    angle_error_um=(err[0], err[1]))


# -- the whole calibration ------------------------------------------------------------------

@dataclass
class Calibration:
    scan: Scan
    ellipses: list[Ellipse]
    rich: RichFit
    paper: PaperFit
    models: dict[str, DecoderParams]

    def report(self) -> dict[str, Any]:
        """The fit report a record stores (plain values; SI units)."""
        r, p = self.rich, self.paper
        return {
            "ellipse": {f"{a}/{b}": {"center_v": list(e.center_v),
                                     "amplitude_v": list(e.amplitude_v),
                                     "phase_deg": math.degrees(e.phase_rad),
                                     "residual_v": e.residual_v}
                        for e in self.ellipses for a, b in [e.pair]},
            "rich": {"gains": r.gains, "gains_sigma": r.sigma["gains"],
                     "offsets_v": r.offsets_v, "offsets_v_sigma": r.sigma["offsets_v"],
                     "heights_m": r.heights_m, "heights_m_sigma": r.sigma["heights_m"],
                     "points_m": r.points_m, "points_m_sigma": r.sigma["points_m"],
                     "rotations_rad": r.rotations_rad,
                     "rotations_rad_sigma": r.sigma["rotations_rad"],
                     "harmonics": r.harmonics, "harmonics_sigma": r.sigma["harmonics"],
                     "residual_rms_v": r.residual_rms_v, "noise_v": r.noise_v,
                     "samples": r.samples, "evaluations": r.evaluations,
                     "gauge": "mean placement error and mean rotation of A, B, C are zero"},
            "paper": {"omega": p.omega, "omega_sigma": p.sigma["omega"],
                      "offsets_v": p.offsets_v, "offsets_v_sigma": p.sigma["offsets_v"],
                      "alpha": p.alpha, "alpha_sigma": p.sigma["alpha"],
                      "section_samples": p.section_samples,
                      "residual_rms_v": p.residual_rms_v,
                      "angle_error_um": list(p.angle_error_um)},
        }


FIT_MODEL = ("rich: gain and offset per channel, place, rotation and height per sensor, "
             "field harmonics 5 and 9 (stage.field), one rigid pose per sample; paper: omega "
             "and offset per channel (eqs. 2-5), alpha/beta per section (eqs. 6-7)")


def calibrate(scan: Scan, design: RigParams, name: str,
              progress: Callable[[str], None] | None = None) -> Calibration:
    """All three stages on one scan; ``name`` becomes each model's source."""
    if scan.hall_v.shape[0] < 500:
        raise CalibrationError(f"the scan has {scan.hall_v.shape[0]} samples; a calibration "
                               "needs a scan over at least one pitch in x and in y")
    if not np.isfinite(scan.hall_v).all() or not np.isfinite(scan.laser_m).all():
        raise CalibrationError("the scan holds NaN or infinite sensor readings")
    if progress:
        progress("fitting the Lissajous ellipses")
    ellipses = []
    for a, b in PAIRS:
        i, j = HALL_CHANNELS.index(a), HALL_CHANNELS.index(b)
        ellipses.append(fit_ellipse(scan.hall_v[:, i], scan.hall_v[:, j], (a, b)))
    rich = fit_rich(scan, design, ellipses, progress)
    quad = rich.params(design, name)
    if progress:
        progress("fitting the paper's model")
    paper = fit_paper(scan, rich, quad)
    return Calibration(scan, ellipses, rich, paper,
                       {"quadrature": quad, "paper": paper.params(quad, name)})


def _tuple(a: Any) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(a).ravel())
