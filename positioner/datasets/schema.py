"""Message specifications: the single source of the wire format (DESIGN.md section 3).

Every numeric sample message is a protobuf message whose fields are all fixed-width
(``sfixed64``, ``fixed64``, ``double``, ``sfixed32`` or packed ``repeated double`` of a fixed
count), always written, in field-number order. Every message of one type therefore has one
byte layout, which the fast reader decodes for a whole channel with one numpy pass.
The protobuf descriptors (for the MCAP schema record and generic decoding) are built from
these specs, so the specs, the codec and the ``.proto`` file cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

PACKAGE = "positioner.v1"
Kind = Literal["sfixed64", "fixed64", "double", "sfixed32", "doubles"]


@dataclass(frozen=True)
class Field:
    name: str
    kind: Kind
    count: int = 1  # for "doubles": the fixed number of elements
    doc: str = ""


@dataclass(frozen=True)
class MessageSpec:
    name: str  # short name, e.g. "HallSample"
    fields: tuple[Field, ...]
    doc: str = ""

    @property
    def full_name(self) -> str:
        return f"{PACKAGE}.{self.name}"


_STAMP = Field("stamp_ns", "sfixed64", doc="source clock, ns")
_SEQ = Field("seq", "fixed64", doc="sample sequence number")
_POSE = tuple(
    Field(n, "double", doc=u)
    for n, u in (("x", "m"), ("y", "m"), ("z", "m"), ("theta", "rad about x"),
                 ("phi", "rad about y"), ("psi", "rad about z"))
)

SPECS: dict[str, MessageSpec] = {
    s.name: s
    for s in (
        MessageSpec("HallSample", (_STAMP, _SEQ, Field("volts", "doubles", 6,
                    "A_x, A_y, B_x, B_y, C_x, C_y as read by the A/D, V")),
                    "Two-axis Hall sensor voltages of sensors A, B, C"),
        MessageSpec("LaserSample", (_STAMP, _SEQ, Field("distances", "doubles", 3,
                    "laser 1..3 gap readings, m")), "Laser distance sensors"),
        MessageSpec("TruthPose", (_STAMP, _SEQ, *_POSE, Field("twist", "doubles", 6,
                    "vx, vy, vz (m/s), wx, wy, wz (rad/s)")), "Simulator ground truth"),
        MessageSpec("EstimatePose", (_STAMP, _SEQ, *_POSE,
                    Field("section_x", "sfixed32", doc="decoder section 0..7 in x (-1 n/a)"),
                    Field("section_y", "sfixed32", doc="decoder section 0..7 in y (-1 n/a)"),
                    Field("pitch_x", "sfixed32", doc="whole pitches counted in x"),
                    Field("pitch_y", "sfixed32", doc="whole pitches counted in y"),
                    Field("residual", "double", doc="decoder fit residual, normalised units")),
                    "Decoded pose from sensor voltages through the calibration"),
        MessageSpec("SetpointPose", (_STAMP, _SEQ, *_POSE), "Reference pose"),
        MessageSpec("Wrench", (_STAMP, _SEQ, Field("values", "doubles", 6,
                    "controller outputs Fx, Fy, Fz (N), Tx, Ty, Tz (N m)")),
                    "Six controller outputs"),
        MessageSpec("PhaseCurrents", (_STAMP, _SEQ, Field("currents", "doubles", 9,
                    "armature 1 A,B,C, armature 2 A,B,C, armature 3 A,B,C phase currents, A")),
                    "Commanded phase currents; seq is the sample answered"),
        MessageSpec("LoopStatus", (_STAMP, _SEQ,
                    Field("samples", "fixed64", doc="samples since start"),
                    Field("misses", "fixed64", doc="deadline misses since start"),
                    Field("latency_p50_ns", "fixed64"), Field("latency_p99_ns", "fixed64"),
                    Field("latency_max_ns", "fixed64")),
                    "Loop timing over the last window"),
    )
}
