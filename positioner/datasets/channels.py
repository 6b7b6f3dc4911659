"""The key space ``positioner/<rig>/<group>/<name>`` (DESIGN.md section 3).

This is the one module that knows the keys. The bus builds Zenoh key expressions from it, the
logger uses the key as the MCAP topic, and analysis finds channels in a recording by it.
It lives in ``datasets`` (not ``nodes``) because analysis and calibration read recordings
and may not import the bus layer.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "positioner"
DEFAULT_RIG = "sim0"
_RIG_RE = re.compile(r"[A-Za-z0-9_\-]{1,64}")


@dataclass(frozen=True)
class Channel:
    """One keyed channel: its key suffix below the rig, its message type and nominal rate."""

    suffix: str  # e.g. "sensors/hall"
    message: str  # short message name in schema.SPECS, or "json:<schema>" for JSON channels
    rate_hz: float  # nominal rate, 0 for sparse / on-change channels

    def __hash__(self) -> int:
        # the suffix's (a str caches its hash): the generated hash of the three fields is
        # computed afresh each time, and the nodes look channels up per message
        return hash(self.suffix)


HALL = Channel("sensors/hall", "HallSample", 1000.0)
LASER = Channel("sensors/laser", "LaserSample", 1000.0)
TRUTH = Channel("truth/pose", "TruthPose", 1000.0)
ESTIMATE = Channel("estimate/pose", "EstimatePose", 1000.0)
SETPOINT = Channel("setpoint/pose", "SetpointPose", 1000.0)
WRENCH = Channel("command/wrench", "Wrench", 1000.0)
CURRENTS = Channel("command/currents", "PhaseCurrents", 1000.0)
LOOP = Channel("status/loop", "LoopStatus", 10.0)
CALIBRATION = Channel("calibration", "json:calibration", 0.0)
EVENTS = Channel("events", "json:event", 0.0)

# internal: a node wakes its own blocking receive with these (not logged, not channels of
# the table below, so channel_of() does not know them)
WAKE = Channel("sensors/wake", "json:wake", 0.0)
COMMAND_WAKE = Channel("command/wake", "json:wake", 0.0)
# query-only: the source answers with the experiment_start event of the experiment it runs, so
# a monitor that joins mid-experiment can name it (not published, so not logged)
EXPERIMENT = Channel("status/experiment", "json:event", 0.0)

CHANNELS: tuple[Channel, ...] = (
    HALL, LASER, TRUTH, ESTIMATE, SETPOINT, WRENCH, CURRENTS, LOOP, CALIBRATION, EVENTS,
)
BY_SUFFIX: dict[str, Channel] = {c.suffix: c for c in CHANNELS}
NODE_NAMES = ("source", "controller", "calibrator", "logger", "monitor", "launcher", "replay")


def check_rig(rig: str) -> str:
    if not isinstance(rig, str) or not _RIG_RE.fullmatch(rig):
        raise ValueError(f"rig name {rig!r} must be 1-64 characters of letters, digits, '_' or '-'")
    return rig


def key(rig: str, channel: Channel | str) -> str:
    """The full key of a channel on a rig, e.g. ``positioner/sim0/sensors/hall``."""
    suffix = channel.suffix if isinstance(channel, Channel) else channel
    return f"{ROOT}/{check_rig(rig)}/{suffix}"


def all_keys(rig: str) -> str:
    """Key expression matching everything of a rig (what the logger subscribes)."""
    return f"{ROOT}/{check_rig(rig)}/**"


def node_token(rig: str, node: str) -> str:
    """Liveliness token key of a running node."""
    return f"{ROOT}/{check_rig(rig)}/nodes/{node}"


def nodes_expr(rig: str) -> str:
    return f"{ROOT}/{check_rig(rig)}/nodes/*"


def split_key(full_key: str) -> tuple[str, str]:
    """``positioner/sim0/sensors/hall`` -> (``sim0``, ``sensors/hall``)."""
    parts = full_key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"key {full_key!r} is not under {ROOT}/<rig>/")
    return parts[1], parts[2]


def channel_of(full_key: str) -> Channel | None:
    """The channel a full key names, or None for keys outside the table (e.g. nodes/*)."""
    return BY_SUFFIX.get(split_key(full_key)[1])


# Batches on the bus: a node may put several samples of a 1 kHz channel in one message
# (codec.pack_batch) on the key below the channel's, ``<channel key>/batch``; the bus
# unpacks it for every subscriber, so receivers, recordings and analysis see one message per
# sample on the channel's own key, as if each had come alone.
BATCH = "batch"
BATCHED: frozenset[Channel] = frozenset((HALL, LASER, TRUTH, ESTIMATE, SETPOINT, WRENCH,
                                          CURRENTS))


def batch_of(channel: Channel) -> Channel:
    """The batch channel below a sample channel (``sensors/hall`` -> ``sensors/hall/batch``)."""
    return Channel(f"{channel.suffix}/{BATCH}", f"batch:{channel.message}", channel.rate_hz)


def batched(full_key: str) -> str | None:
    """For a batch's key, its channel's key; None for any other key."""
    if full_key.endswith("/" + BATCH):
        return full_key[:-len(BATCH) - 1]
    return None


# what a node's step returns: messages to publish, in order
Out = list[tuple[Channel, bytes]]
