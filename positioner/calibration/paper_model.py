"""Stage 3 of the calibration (``fit``): the paper's model on the rich model's geometry.

Eqs. 2-5: each channel is the pure sinusoid the paper's decoder assumes, the field's
fundamental alone (``stage.field.sensor_field`` without harmonics) scaled by 1/omega at the
reference gap and by the fundamental's decay from there (``stage.harmonics.fundamental_t``),
plus an offset; eqs. 6-7: the alpha/beta factors of the eight sections, fitted so the paper's
decoder reads the rich model's angles as well as a per-section weighting of its two sensors
can.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from positioner.sensing.common import wrap
from positioner.sensing.decoder import PaperDecoder
from positioner.sensing.paper import section_angles
from positioner.sensing.params import DecoderParams
from positioner.stage.field import sensor_field_many
from positioner.stage.geometry import point_gaps_many
from positioner.stage.harmonics import fundamental_t

from .rich_model import RichFit, floats
from .samples import Scan

FUNDAMENTAL = np.ones(1)  # the field series cut to n = 1 (ratio 1): eqs. 2-5's sinusoid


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
        return rich.with_(omega=floats(self.omega), offset_v=floats(self.offsets_v),
                          alpha=floats(self.alpha), beta=floats(1.0 - self.alpha),
                          harmonic_ratio=(0.0,) * len(rich.harmonic_ratio), source=name)


def fit_paper(scan: Scan, rich: RichFit, rich_params: DecoderParams) -> PaperFit:
    """Stage 3: eqs. 2-5 and 6-7 on the rich model's geometry, against its solved poses."""
    p = rich_params
    g = p.gamma1
    ox, oy = p.field_origin_m
    poses = np.ascontiguousarray(rich.poses, dtype=float)
    psi = np.ascontiguousarray(poses[:, 2])
    z, th, ph = rich.vertical.T
    v = scan.hall_v[rich.index]
    points = np.ascontiguousarray(rich.points_m, dtype=float)
    gaps = point_gaps_many(p.z0_m + rich.heights_m, np.ascontiguousarray(rich.vertical),
                           psi, points)
    waves, _ = sensor_field_many(poses, gaps, points,
                                 np.ascontiguousarray(rich.rotations_rad, dtype=float),
                                 FUNDAMENTAL, FUNDAMENTAL, g, ox, oy)
    decay = fundamental_t(1.0, g, gaps - p.gap_ref_m)
    omega, offsets = np.empty(6), np.empty(6)
    s_omega, s_off, resid = np.empty(6), np.empty(6), np.empty(6)
    for j in range(6):
        reading = waves[:, j]
        cols = np.column_stack([np.ones_like(reading), decay[:, j // 2] * reading])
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
    params = p.with_(omega=floats(omega), offset_v=floats(offsets))
    dec = PaperDecoder(params, start_pose=scan.start)
    refs = dec.tracked_angles(poses)[:, 0:2]  # the pairs' angles at the rich model's poses
    prim, other, sect, axis_of = [], [], [], []
    ones, zeros = np.ones(8), np.zeros(8)
    for i in range(rich.index.size):
        zthph = (float(z[i]), float(th[i]), float(ph[i]))
        n, _ = dec.norm.normalise(v[i], zthph, float(psi[i]))
        _, _, pairs = dec.pair_inputs(n, float(psi[i]))
        for pair, ((s1, q), ref) in enumerate(zip(pairs, refs[i])):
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
