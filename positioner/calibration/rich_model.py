"""Stage 2 of the calibration (``fit``): the rich model, every channel
``V = offset + amplitude(gap) f(pose)`` with the simulator's own formulas: the Hall amplitude
model (``sensing.params.channel_amplitude_v``), the field series relative to its fundamental
(``stage.field.sensor_field``) at each sensor's place, rotation and height, and the sensors'
gaps (``stage.geometry.point_gaps``). Every sample's (x, y, psi) is solved by the quadrature
decoder's Gauss-Newton step; the 21 sensor parameters are fitted to what is left.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from positioner.sensing.common import Normaliser
from positioner.sensing.decoder import QuadratureDecoder
from positioner.sensing.params import DecoderParams, channel_amplitude_v, datasheet
from positioner.sensing.quadrature import gauss_newton_many
from positioner.stage.field import sensor_field_many
from positioner.stage.geometry import point_gaps_many
from positioner.stage.harmonics import harmonic_ratios
from positioner.stage.params import PITCH_M, RigParams
from positioner.stage.sensors import HALL_CHANNELS

from .ellipse import Ellipse
from .samples import CalibrationError, Scan

MAX_SAMPLES = 4000  # samples the rich fit uses, spread evenly over the scan
INNER_ITERATIONS = 3  # Gauss-Newton steps per sample and evaluation (quadratic: converged)
SIGMA0_V = 30e-6  # residual scale (the order of the sensor noise; only a scale)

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


def floats(a: npt.ArrayLike) -> tuple[float, ...]:
    """An array's values as a record's tuple of floats."""
    return tuple(float(v) for v in np.asarray(a).ravel())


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
        amp = channel_amplitude_v(design, gap_ref, self.gains)
        return base.with_(
            omega=tuple(float(1.0 / a) for a in amp), offset_v=floats(self.offsets_v),
            gap_ref_m=gap_ref, sensor_points_m=tuple(floats(p) for p in self.points_m),
            sensor_rotation_rad=floats(self.rotations_rad),
            sensor_height_offset_m=floats(self.heights_m), source=name)


class _RichModel:
    """The rich model's residuals for a free parameter vector, every sample's pose solved."""

    def __init__(self, scan: Scan, index: np.ndarray, design: RigParams,
                 start_poses: np.ndarray, vertical: np.ndarray) -> None:
        self.v = scan.hall_v[index]
        self.vertical = np.ascontiguousarray(vertical)
        self.design = design
        self.start = np.ascontiguousarray(start_poses)
        self.points0 = np.asarray(design.sensor_points_m, dtype=float)
        self.orders = np.asarray(design.harmonics, dtype=float)
        self.ratios = harmonic_ratios(design.harmonics)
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
        points, rotations = np.ascontiguousarray(points), np.ascontiguousarray(rotations)
        start = self.start if start is None else start
        gaps = point_gaps_many(d.z0_m + heights, self.vertical,
                               np.ascontiguousarray(start[:, 2]), points)
        amp = channel_amplitude_v(d, np.repeat(gaps, 2, axis=1), gains)
        ox, oy = (float(v) for v in d.field_origin_m)
        poses = gauss_newton_many(
            np.ascontiguousarray((self.v - offsets) / amp), np.ascontiguousarray(amp * amp),
            start, gaps, points, rotations, self.ratios, self.orders, d.gamma1, ox, oy,
            INNER_ITERATIONS)
        rel, _ = sensor_field_many(poses, gaps, points, rotations, self.ratios, self.orders,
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
    sample's pose, from the voltages alone (see ``fit``'s docstring)."""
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
    heights0 = np.asarray(base.sensor_height_offset_m)
    gains0 = amps / channel_amplitude_v(design, base.gap_ref_m)
    start_params = base.with_(omega=tuple(float(1 / a) for a in amps),
                              offset_v=floats(offsets))
    if progress:
        progress("tracking the scan on the ellipses' parameters")
    poses = _track(scan, index, start_params)
    vertical = _vertical(scan, index, poses[:, 2], base)
    free0 = np.concatenate([gains0, offsets * 1e3, heights0 * 1e3, np.zeros(6)])
    model = _RichModel(scan, index, design, poses, vertical)
    # here: importing scipy.optimize costs ~1-2 s, paid by every calibrator node at start-up
    from scipy.optimize import least_squares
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
