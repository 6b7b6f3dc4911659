"""The units a report shows (SI inside; um, urad, mm and deg only at this edge, STYLE.md habit
4), once for the paper table, the JSON report, the noise report and the figures."""

from __future__ import annotations

import math
from typing import SupportsFloat

from positioner.stage.limits import AXES

LINEAR = AXES[:3]  # x, y, z in m; theta, phi, psi in rad


def unit(axis: str) -> tuple[float, str]:
    """(scale, unit) of small displacements: um for x, y, z, urad for the angles."""
    return (1e6, "um") if axis in LINEAR else (1e6, "urad")


def motion_units(axis: str) -> tuple[float, dict[str, str]]:
    """(scale of ranges, units) of a move: mm and m/s, or deg and deg/s."""
    if axis in LINEAR:
        return 1e3, {"range": "mm", "velocity": "m/s", "acceleration": "m/s^2",
                     "cyclic_error": "um"}
    return math.degrees(1.0), {"range": "deg", "velocity": "deg/s",
                               "acceleration": "deg/s^2", "cyclic_error": "urad"}


def speed_scale(axis: str) -> float:
    """Scale of a move's speeds and accelerations: m/s as they are, rad/s to deg/s."""
    return 1.0 if axis in LINEAR else math.degrees(1.0)


def num(v: SupportsFloat) -> float | None:
    """A figure for JSON: the float, or None where it is NaN or infinite."""
    f = float(v)
    return f if math.isfinite(f) else None


__all__ = ["AXES", "LINEAR", "motion_units", "num", "speed_scale", "unit"]
