"""What a controller is asked to be: its decoder, estimator, loop designs and gains.

Plain Python (no numba), so that a run's configuration is checked without loading the
compiled controller (``control.controller``).
"""

from __future__ import annotations

from dataclasses import dataclass

from .designs import PAPER_DESIGNS, LeadLagDesign

# the decoders a controller can run (``sensing.decoder.DECODERS`` maps each to its class)
DECODER_NAMES = ("paper", "quadrature")
# allowed scale of the tilt loops' gains (ControllerConfig.tilt_gain, the run config's
# controller.tilt_gain); assumed bounds: far from 1 the loops are no longer the paper's design
TILT_GAIN_RANGE = (0.05, 2.0)
ESTIMATORS = ("none", "kalman")


@dataclass(frozen=True)
class ControllerConfig:
    decoder: str = "quadrature"
    # "auto": the paper's system has no estimator; the better decoder runs with the filter
    estimator: str = "auto"
    feedforward: bool = False  # M * a_ref on x, y (not in the paper)
    designs: tuple[LeadLagDesign, ...] = PAPER_DESIGNS
    # scale of the tilt loops' gains (eqs. 15-16). 1 is the paper. On the stated inertias
    # eq. 16 has 9 deg of phase margin at the modelled 0.2 ms delay and none beyond ~0.45 ms
    tilt_gain: float = 1.0
    # observer tuning (m, m, rad noise; N, N, N m force walk per sample)
    meas_sigma: tuple[float, float, float] = (4e-6, 4e-6, 8e-5)
    force_walk: tuple[float, float, float] = (2e-3, 2e-3, 2e-5)

    def __post_init__(self) -> None:
        if self.decoder not in DECODER_NAMES:
            raise ValueError(f"decoder {self.decoder!r}: choose one of {', '.join(DECODER_NAMES)}")
        if self.estimator not in (*ESTIMATORS, "auto"):
            raise ValueError(f"estimator {self.estimator!r}: choose one of none, kalman, auto")
        lo, hi = TILT_GAIN_RANGE
        if not lo <= self.tilt_gain <= hi:
            raise ValueError(f"tilt gain {self.tilt_gain:g}: allowed {lo:g} to {hi:g}")

    @property
    def uses_observer(self) -> bool:
        if self.estimator == "auto":
            return self.decoder == "quadrature"
        return self.estimator == "kalman"
