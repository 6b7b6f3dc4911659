"""The harmonics of the superimposed Halbach matrix's field (DESIGN.md section 5):

    bn = sn mu0Ms (2 sqrt(2)/pi) (1/n) (1 - e^(-n pi/2)),  s1 = +1, s5 = -1, s9 = +1

and the fundamental at a height z above the magnet surface, b1 e^(-gamma1 z).

Plain Python (no numba): what a calibration record or a parameter set needs of the field
without loading the compiled field itself (``stage.field``); ``stage.sensors`` compiles
``fundamental_t`` for the simulator.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np

FloatOrArray = TypeVar("FloatOrArray", float, np.ndarray)


def harmonic_amplitudes(mu0_ms_t: float, harmonics: tuple[int, ...] = (1, 5, 9)) -> np.ndarray:
    """Surface amplitudes bn (T) of the listed odd harmonics n = 1, 5, 9, ... (n = 4k+1)."""
    out = []
    for n in harmonics:
        if n % 4 != 1:
            raise ValueError(f"harmonic {n}: the matrix field has only n = 1, 5, 9, ...")
        sign = 1.0 if (n // 4) % 2 == 0 else -1.0
        out.append(sign * mu0_ms_t * (2.0 * math.sqrt(2.0) / math.pi) / n
                   * (1.0 - math.exp(-n * math.pi / 2.0)))
    return np.array(out)


def harmonic_ratios(harmonics: tuple[int, ...]) -> np.ndarray:
    """bn / b1 at the magnet surface (independent of the remanence); 1 for n = 1."""
    bn = harmonic_amplitudes(1.0, harmonics)
    return bn / bn[0]


def fundamental_t(b1_t: float, gamma1: float, gap_m: FloatOrArray) -> FloatOrArray:
    """The field's fundamental b1 e^(-gamma1 gap) (T) at a gap (m, or an array of gaps)
    above the magnet surface: what ``field.sensor_field`` is relative to. Times a channel's
    sensitivity and gain it is the channel's amplitude (``sensing.params.channel_amplitude_v``);
    with b1 = 1 and the gap less a reference gap, how that amplitude changes from there."""
    return b1_t * np.exp(-gamma1 * gap_m)  # np.exp for arrays; compiled on a float: math.exp
