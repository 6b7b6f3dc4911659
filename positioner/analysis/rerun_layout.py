"""What a Rerun file of a run holds and how it looks: the entity paths, the display units, the
platen's transform, the blueprint and the events' lines (``rerun_view`` sends them).

Entity paths and display units (SI inside, display units only here, at the edge):

- ``truth/<axis>``, ``estimate/<axis>``, ``setpoint/<axis>`` -- ``Scalars`` series, one per
  axis of x, y, z (µm) and theta, phi, psi (mrad). ``truth`` is the simulator's platen pose
  (``truth/pose``; the ``pose=`` argument), ``estimate`` the decoded pose.
- ``error/<axis>`` -- setpoint - truth, or setpoint - estimate where there is no truth (a real
  rig), same units.
- ``world`` (static, right-handed, z up, metres): ``world/magnet_matrix`` (the 304.8 mm matrix
  as a flat box, with ``world/magnet_matrix/pitch_grid`` lines one field pitch apart through
  the field origin), ``world/travel`` (the centre's travel, Section V), and the platen:
  ``world/platen`` carries a ``Transform3D`` at most ``frame_rate_hz`` times a second, under it
  the static ``world/platen/body`` box (170.18 x 152.40 x 53.34 mm) and
  ``world/platen/hall_sensors`` (A, B, C).
- ``events`` -- ``TextLog`` lines.

The platen's transform: translation (x, y, z0 + z), rotation R = Rx(theta) Ry(phi) Rz(psi)
about the platen centre on the armature plane: psi turns the platen in its plane, then the
tilts act about the world's x and y axes. To first order this is ``stage.geometry``'s
convention (a platen point at world offset r from the centre rises by z + r_y theta - r_x phi).
Rerun keeps transforms in float32 (~7 nm at 0.1 m); the series are float64.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from positioner.datasets.events import Kind

from .units import AXES

if TYPE_CHECKING:
    import rerun.blueprint as rrb

TIMELINE = "time"  # duration timeline, seconds of the source clock (stamp_ns)
# display scale and unit per axis: SI -> µm, rad -> mrad
SCALE = {"x": 1e6, "y": 1e6, "z": 1e6, "theta": 1e3, "phi": 1e3, "psi": 1e3}
UNIT = {"x": "µm", "y": "µm", "z": "µm", "theta": "mrad", "phi": "mrad", "psi": "mrad"}
TRUTH, ESTIMATE, SETPOINT, ERROR = "truth", "estimate", "setpoint", "error"
GROUPS = (TRUTH, ESTIMATE, SETPOINT, ERROR)
EVENTS = "events"
PLATEN = "world/platen"
COLORS = {TRUTH: (46, 160, 67), ESTIMATE: (31, 119, 180), SETPOINT: (255, 127, 14),
          ERROR: (214, 39, 40)}
# the TextLog level of an event; any other is INFO
EVENT_LEVELS: dict[str, str] = {Kind.FAULT: "ERROR", Kind.SAFE_STATE: "WARN", Kind.SENSOR_TIMEOUT: "WARN",
                                 Kind.NODE_LOST: "WARN", Kind.CALIBRATION_FAILED: "WARN"}


def entity(group: str, axis: str) -> str:
    """The entity path of one series, e.g. ``entity("error", "x") == "error/x"``."""
    return f"{group}/{axis}"


def platen_quaternion(theta: np.ndarray, phi: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions (x, y, z, w: Rerun's order) of R = Rx(theta) Ry(phi) Rz(psi)."""
    def axis_q(angle: np.ndarray, k: int) -> np.ndarray:
        q = np.zeros((np.size(angle), 4))
        q[:, k] = np.sin(0.5 * np.asarray(angle, dtype=float))
        q[:, 3] = np.cos(0.5 * np.asarray(angle, dtype=float))
        return q

    return _qmul(_qmul(axis_q(theta, 0), axis_q(phi, 1)), axis_q(psi, 2))


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (n, 4) xyzw quaternions."""
    ax, ay, az, aw = a.T
    bx, by, bz, bw = b.T
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=1)


def frame_rows(t_ns: np.ndarray, period_ns: int, last_bucket: int) -> tuple[np.ndarray, int]:
    """Indices of the samples that start a new ``period_ns`` bucket after ``last_bucket``: the
    decimation of the platen's transform, the same however a stream is cut into batches."""
    if t_ns.size == 0:
        return np.zeros(0, np.int64), last_bucket
    bucket = t_ns // period_ns  # integer ns: no float rounding at the bucket edges
    new = np.r_[True, bucket[1:] != bucket[:-1]] & (bucket > last_bucket)
    idx = np.flatnonzero(new)
    return idx, (int(bucket[idx].max()) if idx.size else last_bucket)


def as_duration(t: np.ndarray) -> np.ndarray:
    """Times as timedelta64[ns]: float seconds rounded to the ns, as Rerun does."""
    if np.issubdtype(t.dtype, np.timedelta64):
        return t.astype("timedelta64[ns]")
    if np.issubdtype(t.dtype, np.integer):
        raise ValueError("samples: t_s must be seconds (float) or numpy timedelta64, not int")
    return np.round(t.astype(np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def duration_ns(t: np.ndarray) -> np.ndarray:
    return t.astype("timedelta64[ns]").astype(np.int64)


def default_blueprint() -> rrb.Blueprint:
    """The layout: the platen over the matrix and the events on the left; per axis, truth,
    estimate and setpoint in one plot (tab ``pose``) and the error (tab ``error``)."""
    import rerun.blueprint as rrb

    def series(groups: tuple[str, ...], axis: str) -> rrb.TimeSeriesView:
        title = (f"{axis} [{UNIT[axis]}]" if len(groups) > 1
                 else f"{groups[0]} {axis} [{UNIT[axis]}]")
        return rrb.TimeSeriesView(name=title, origin="/",
                                  contents=[f"/{entity(g, axis)}" for g in groups])

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(name="platen over the magnet matrix", origin="/world"),
                         rrb.TextLogView(name="events", origin=f"/{EVENTS}"),
                         row_shares=[3, 1]),
            rrb.Tabs(rrb.Grid(*(series((TRUTH, ESTIMATE, SETPOINT), a) for a in AXES),
                              name="pose", grid_columns=2),
                     rrb.Grid(*(series((ERROR,), a) for a in AXES), name="error",
                              grid_columns=2)),
            column_shares=[2, 3]),
        collapse_panels=True)


def event_text(ev: Mapping[str, object]) -> tuple[str, str]:
    """(text, level) of an event message {stamp_ns, node, type, detail}."""
    detail = ev.get("detail")
    text = f"{ev.get('node', '?')}: {ev.get('type', '?')}"
    if isinstance(detail, dict) and "name" in detail:  # experiment_start/end
        text += f" {detail['name']}"
        detail = {k: v for k, v in detail.items() if k not in ("name", "description")}
    if detail:
        extra = json.dumps(detail, sort_keys=True, separators=(",", ":"), default=str)
        text += f" {extra[:300]}{'...' if len(extra) > 300 else ''}"
    return text, EVENT_LEVELS.get(str(ev.get("type")), "INFO")


__all__ = ["AXES", "COLORS", "ERROR", "ESTIMATE", "EVENTS", "EVENT_LEVELS", "GROUPS", "PLATEN",
           "SCALE", "SETPOINT", "TIMELINE", "TRUTH", "UNIT", "as_duration", "default_blueprint",
           "duration_ns", "entity", "event_text", "frame_rows", "platen_quaternion"]
