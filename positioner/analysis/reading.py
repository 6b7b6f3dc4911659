"""A recording's channels as the analysis reads them: each sample channel once, sorted by its
stamps, sliced per experiment; its events and calibration records as parsed JSON."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, slice_channel

# a sample channel's fields as columns (``Recording.read``): stamp_ns, seq, then its own
Columns = dict[str, np.ndarray]
# a parsed JSON message (an event, a calibration record): its values are checked where read
Doc = dict[str, object]


def by_stamp(data: Columns) -> Columns:
    """The rows in the order of ``stamp_ns`` (stable; the columns as they are when sorted)."""
    if not data["stamp_ns"].size:
        return data
    order = np.argsort(data["stamp_ns"], kind="stable")
    if (np.diff(order) != 1).any():
        return {f: np.asarray(v)[order] for f, v in data.items()}
    return data


def stamp_of(doc: Mapping[str, object]) -> int:
    """A JSON message's ``stamp_ns`` (0 where it has none, or not a number)."""
    s = doc.get("stamp_ns", 0)
    return int(s) if isinstance(s, int | float) else 0


@dataclass(frozen=True)
class ChannelCount:
    messages: int
    seq_gaps: int  # sequence numbers missing between the first and the last
    first_ns: int | None = None
    last_ns: int | None = None


def count_channel(data: Columns | None) -> ChannelCount:
    if data is None or data["stamp_ns"].size == 0:
        return ChannelCount(0, 0)
    gaps = 0
    if "seq" in data and data["seq"].size:
        seq = np.asarray(data["seq"], dtype=np.int64)
        d = np.diff(seq)
        if not (d > 0).all():  # out of order or repeated: count the distinct ones
            seq = np.unique(seq)
            d = np.diff(seq)
        gaps = int(np.sum(d - 1))
    return ChannelCount(int(data["stamp_ns"].size), gaps, int(data["stamp_ns"][0]),
                        int(data["stamp_ns"][-1]))


class Channels:
    """The channels of one recording, each read once (sorted by stamp), sliced per
    experiment."""

    def __init__(self, rec: Recording, rig: str) -> None:
        self.rec, self.rig = rec, rig
        self.topics = rec.topics()
        self._cache: dict[str, Columns | None] = {}
        self._stamps: dict[str, Columns | None] = {}

    def read(self, c: ch.Channel) -> Columns | None:
        """Every message of a channel, None where it has none."""
        k = ch.key(self.rig, c)
        if k not in self._cache:
            data = by_stamp(self.rec.read(k)) if k in self.topics else None
            self._cache[k] = data if data is not None and data["stamp_ns"].size else None
        return self._cache[k]

    def seg(self, c: ch.Channel, s: Segment) -> Columns | None:
        """The messages of a channel in an experiment, None where it has none there."""
        data = self.read(c)
        if data is None:
            return None
        out = slice_channel(data, s)
        return out if out["stamp_ns"].size else None

    def stamps(self, c: ch.Channel, s: Segment) -> Columns | None:
        """``stamp_ns`` and ``seq`` of a channel's messages in an experiment: from the columns
        already read, else from ``Recording.stamps`` (the other fields left undecoded)."""
        k = ch.key(self.rig, c)
        if k not in self._cache:
            if k not in self._stamps:
                got = by_stamp(self.rec.stamps(k)) if k in self.topics else None
                self._stamps[k] = got if got is not None and got["stamp_ns"].size else None
            data = self._stamps[k]
        else:
            data = self._cache[k]
        if data is None:
            return None
        out = slice_channel({f: data[f] for f in ("stamp_ns", "seq")}, s)
        return out if out["stamp_ns"].size else None

    def count(self, c: ch.Channel, s: Segment) -> ChannelCount:
        """A channel's messages and ``seq`` gaps in an experiment."""
        return count_channel(self.stamps(c, s))

    def _json(self, c: ch.Channel) -> list[Doc]:
        k = ch.key(self.rig, c)
        return self.rec.json(k) if k in self.topics else []

    def events(self) -> list[Doc]:
        return self._json(ch.EVENTS)

    def calibrations(self) -> list[Doc]:
        return self._json(ch.CALIBRATION)


__all__ = ["ChannelCount", "Channels", "Columns", "Doc", "by_stamp", "count_channel", "stamp_of"]
