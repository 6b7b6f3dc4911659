"""Where a point of the platen is: the one platen-point transform (compiled).

Pose convention everywhere: (x, y, z, theta, phi, psi) with x, y the platen centre over the
matrix (m), z the deviation of the air gap from its nominal z0 (m), theta/phi the small tilts
about x/y and psi the rotation about z (rad). A platen-frame point (px, py) sits at
(x, y) + R(psi) (px, py) in the world, and its gap above the armature plane's nominal level
moves by z + r_y theta - r_x phi (small tilts), with (r_x, r_y) = R(psi) (px, py).
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, error_model="numpy")
def lever(c: float, s: float, px: float, py: float) -> tuple[float, float]:
    """A platen-frame point (px, py) turned by the platen's rotation (c = cos psi,
    s = sin psi): its offset from the platen centre in world axes."""
    return c * px - s * py, s * px + c * py


@njit(cache=True, error_model="numpy")
def lift(z: float, theta: float, phi: float, rx: float, ry: float) -> float:
    """How far a point at world offset (rx, ry) from the centre rises for a platen at height
    z and tilts theta (about x), phi (about y)."""
    return z + ry * theta - rx * phi
