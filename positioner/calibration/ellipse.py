"""Stage 1 of the calibration (``fit``): Heydemann's ellipse through the Lissajous curve of
each quadrature pair, which gives each channel's offset and amplitude and the pair's phase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .samples import CalibrationError

# A pair's first channel, its partner (a quarter pitch on along the same axis).
PAIRS = (("A_x", "B_x"), ("C_x", "B_x"), ("A_y", "C_y"), ("B_y", "C_y"))
ELLIPSE_BINS = 64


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
