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
residual variance), every stage its residuals. The stages are ``ellipse``, ``rich_model`` and
``paper_model``, fitted to a ``samples.Scan``; this module runs them in turn (``calibrate``).
Every formula they evaluate is the simulator's and the decoders' own (stage/, sensing/).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from positioner.sensing.params import DecoderParams
from positioner.stage.params import RigParams
from positioner.stage.sensors import HALL_CHANNELS

from .ellipse import PAIRS, Ellipse, fit_ellipse
from .paper_model import PaperFit, fit_paper
from .rich_model import RichFit, fit_rich
from .samples import CalibrationError, Scan


@dataclass
class Calibration:
    scan: Scan
    ellipses: list[Ellipse]
    rich: RichFit
    paper: PaperFit
    models: dict[str, DecoderParams]

    def report(self) -> dict[str, dict[str, object]]:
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

