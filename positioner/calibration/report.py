"""The fit report of a calibration record, as tables for the terminal.

Everything shown comes from the record itself (its ``fit`` table): the Heydemann ellipses,
the rich model's values with their standard uncertainties, the paper model's, the residuals.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from rich.table import Table

from positioner.stage.sensors import HALL_CHANNELS

from .record import CalibrationRecord

SENSORS = ("A", "B", "C")


class ErrorRow(Protocol):
    """One cyclic decoding error, as ``analysis.cyclic.DecodingError`` holds it (calibration
    and analysis are independent layers: neither imports the other)."""

    @property
    def label(self) -> str: ...
    @property
    def decoder(self) -> str: ...
    @property
    def x_um(self) -> float: ...
    @property
    def y_um(self) -> float: ...
    @property
    def psi_urad(self) -> float: ...


def _pm(v: float, s: float, scale: float = 1.0, digits: int = 3) -> str:
    """``value +- sigma`` in a fixed number of decimals."""
    if not math.isfinite(v):
        return "-"
    return f"{v * scale:.{digits}f} ± {s * scale:.{digits}f}"


def fit_tables(record: CalibrationRecord) -> list[Table]:
    """The report's tables; [] for a record without a fit (datasheet, version 1)."""
    fit = record.fit
    if not fit or "rich" not in fit:
        return []
    out: list[Table] = []
    e = fit.get("ellipse", {})
    if e:
        t = Table("pair", "centre (mV)", "amplitude (mV)", "phase (deg)", "residual (uV)",
                  title="Stage 1 - Heydemann ellipses of the quadrature pairs")
        for pair, d in e.items():
            t.add_row(pair, ", ".join(f"{v * 1e3:.3f}" for v in d["center_v"]),
                      ", ".join(f"{v * 1e3:.3f}" for v in d["amplitude_v"]),
                      f"{d['phase_deg']:.2f}", f"{d['residual_v'] * 1e6:.1f}")
        out.append(t)
    r = fit["rich"]
    t = Table("channel", "gain", "offset (mV)", "residual rms (uV)",
              title=f"Stage 2 - rich model, per channel ({r['samples']} samples, "
                    f"noise {r['noise_v'] * 1e6:.1f} uV)")
    for j, name in enumerate(HALL_CHANNELS):
        t.add_row(name, _pm(r["gains"][j], r["gains_sigma"][j], digits=5),
                  _pm(r["offsets_v"][j], r["offsets_v_sigma"][j], 1e3, 4),
                  f"{r['residual_rms_v'][j] * 1e6:.1f}")
    out.append(t)
    t = Table("sensor", "x (mm)", "y (mm)", "rotation (deg)", "height (mm)", "b5/b1", "b9/b1",
              title="Stage 2 - rich model, per sensor (placement and rotation with zero "
                    "mean error over A, B, C: the platen frame)")
    pts, pts_s = np.asarray(r["points_m"]), np.asarray(r["points_m_sigma"])
    harm, harm_s = np.asarray(r["harmonics"]), np.asarray(r["harmonics_sigma"])
    for k, name in enumerate(SENSORS):
        t.add_row(name, _pm(pts[k, 0], pts_s[k, 0], 1e3, 4), _pm(pts[k, 1], pts_s[k, 1], 1e3, 4),
                  _pm(r["rotations_rad"][k], r["rotations_rad_sigma"][k], 180 / math.pi, 4),
                  _pm(r["heights_m"][k], r["heights_m_sigma"][k], 1e3, 4),
                  _pm(harm[k, 0], harm_s[k, 0], digits=5), _pm(harm[k, 1], harm_s[k, 1],
                                                               digits=6))
    out.append(t)
    p = fit.get("paper")
    if p:
        t = Table("channel", "omega (1/V)", "offset (mV)", "residual rms (uV)",
                  title="Stage 3 - the paper's model, eqs. 2-5 (pure sinusoids: the residual "
                        "is the field's harmonics)")
        for j, name in enumerate(HALL_CHANNELS):
            t.add_row(name, _pm(p["omega"][j], p["omega_sigma"][j], digits=3),
                      _pm(p["offsets_v"][j], p["offsets_v_sigma"][j], 1e3, 4),
                      f"{p['residual_rms_v'][j] * 1e6:.0f}")
        out.append(t)
        t = Table("section", "alpha", "beta", "samples",
                  title="Stage 3 - eqs. 6-7 section factors (angle error left: "
                        f"x {p['angle_error_um'][0]:.0f} um, y {p['angle_error_um'][1]:.0f} "
                        "um rms against the rich model)")
        for k in range(8):
            a, s = p["alpha"][k], p["alpha_sigma"][k]
            t.add_row(str(k), _pm(a, s, digits=4), f"{1 - a:.4f}", str(p["section_samples"][k]))
        out.append(t)
    return out


def error_table(errors: Sequence[ErrorRow], title: str) -> Table:
    """Cyclic decoding errors (``analysis.cyclic.DecodingError``) side by side."""
    t = Table("record", "decoder", "x (um rms)", "y (um rms)", "psi (urad rms)", title=title)
    for e in errors:
        t.add_row(e.label, e.decoder, f"{e.x_um:.2f}", f"{e.y_um:.2f}", f"{e.psi_urad:.1f}")
    return t
