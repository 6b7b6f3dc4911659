"""The recording side of ``positioner view FILE.mcap``: a play clock over a recording, the
status of the page at the clock's time, and the whole file in a Rerun relay for the viewer.

The status at time t is the monitor's snapshot (``nodes.monitor.MonitorState``, the same schema
as live) of the newest sample at or before t of each channel, so a recording and a run look
alike in the page. The clock runs on the recording's source time (``stamp_ns``): playing at
speed s advances it s seconds per wall second; a seek moves it (and pauses at the end).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from positioner.analysis.reading import stamp_of
from positioner.datasets import channels as ch
from positioner.datasets.events import Json
from positioner.nodes.monitor import AXES, HALL_FIELDS, POSE_CHANNELS, MonitorState

from .live import SCHEMA

if TYPE_CHECKING:
    from positioner.analysis.reading import Columns

    from .rerun_feed import RerunFeed

_LOOP_FIELDS = ("samples", "misses", "latency_p50_ns", "latency_p99_ns", "latency_max_ns")


def _at(stamps: np.ndarray, t_ns: int) -> int:
    """Index of the newest row at or before ``t_ns`` (-1: none yet)."""
    return int(np.searchsorted(stamps, t_ns, side="right")) - 1


class RecordingView:
    """A recording opened for the page: ``status()`` at the clock's time, ``seek``, ``play``.
    With ``rerun_url`` (a relay) the whole recording is sent there for the viewer."""

    mode = "recording"

    def __init__(self, path: str | os.PathLike[str], *, rerun_url: str | None = None,
                 rig: str | None = None) -> None:
        from positioner.analysis.reading import Channels
        from positioner.datasets.reader import Recording
        from positioner.datasets.segments import find_rig

        self.path = Path(path)
        with Recording(self.path) as rec:
            self.rig = find_rig(rec) if rig is None else ch.check_rig(rig)
            chans = Channels(rec, self.rig)
            self.poses: dict[str, Columns] = {
                c.suffix: d for c in POSE_CHANNELS if (d := chans.read(c)) is not None}
            self.loop = chans.read(ch.LOOP)
            self.events = sorted(chans.events(), key=stamp_of)
        if not self.poses:
            raise ValueError(f"{self.path}: no pose channel (truth/pose, estimate/pose, "
                             f"setpoint/pose) of rig {self.rig!r} to show")
        starts = [int(d["stamp_ns"][0]) for d in self.poses.values()]
        ends = [int(d["stamp_ns"][-1]) for d in self.poses.values()]
        self.start_ns, self.end_ns = min(starts), max(ends)
        self._event_stamps = np.array([stamp_of(e) for e in self.events], dtype=np.int64)
        self._lock = threading.Lock()
        self._t_ns = self.start_ns  # the clock, when paused; when playing, at _since
        self._since: float | None = None  # monotonic time the clock started playing
        self.speed = 1.0
        self.sink: RerunFeed | None = None
        self.rerun_url = rerun_url
        if rerun_url is not None:
            from .rerun_feed import RerunFeed

            stem = self.path.name.removesuffix(".part").removesuffix(".mcap")
            self.sink = RerunFeed(rerun_url, stem, name=stem)
            self.sink.recording(self.path, self.rig)

    # -- the clock ---------------------------------------------------------------------------
    def now_ns(self) -> int:
        with self._lock:
            return self._now_locked()

    def _now_locked(self) -> int:
        if self._since is None:
            return self._t_ns
        t = self._t_ns + round((time.monotonic() - self._since) * self.speed * 1e9)
        if t >= self.end_ns:  # the end: stop there
            self._t_ns, self._since = self.end_ns, None
            return self.end_ns
        return t

    def seek(self, t_s: float) -> int:
        """Move the clock to ``t_s`` seconds after the recording's first sample (clamped)."""
        if not np.isfinite(t_s):
            raise ValueError(f"seek: t = {t_s} is not a number of seconds")
        with self._lock:
            playing = self._since is not None
            self._t_ns = int(np.clip(self.start_ns + round(t_s * 1e9), self.start_ns,
                                     self.end_ns))
            self._since = time.monotonic() if playing else None
            return self._t_ns

    def play(self, on: bool, speed: float | None = None) -> None:
        if speed is not None:
            if not 0.01 <= speed <= 100:
                raise ValueError(f"speed {speed:g}: allowed 0.01 to 100")
            with self._lock:  # keep the clock where it is, then change its rate
                self._t_ns, self._since = self._now_locked(), (
                    time.monotonic() if self._since is not None else None)
                self.speed = speed
        with self._lock:
            t = self._now_locked()
            if on and t >= self.end_ns:
                t = self.start_ns  # play again from the start
            self._t_ns, self._since = t, (time.monotonic() if on else None)

    # -- what the page shows ----------------------------------------------------------------
    def status(self) -> Json:
        with self._lock:  # one read of the clock: the time shown and the numbers at it
            t_ns = self._now_locked()
            playing, speed = self._since is not None, self.speed
        st = MonitorState(self.rig, history=1)
        for suffix, d in self.poses.items():
            i = _at(d["stamp_ns"], t_ns)
            if i >= 0:
                st.set_latest(suffix, int(d["stamp_ns"][i]), int(d["seq"][i]),
                              np.array([float(d[a][i]) for a in AXES]))
                if suffix == ch.ESTIMATE.suffix and all(k in d for k in HALL_FIELDS):
                    st.hall = {k: float(d[k][i]) if k == "residual" else int(d[k][i])
                               for k in HALL_FIELDS}
        if self.loop is not None and (i := _at(self.loop["stamp_ns"], t_ns)) >= 0:
            st.loop = {"stamp_ns": int(self.loop["stamp_ns"][i]),
                       **{k: int(self.loop[k][i]) for k in _LOOP_FIELDS}}
        n = _at(self._event_stamps, t_ns) + 1
        for e in self.events[:n]:
            st.event(e)
        # a recording holds no liveliness: the nodes are those heard from up to t
        st.node({str(e.get("node")) for e in self.events[:n] if e.get("node")})
        st.received[ch.EVENTS.suffix] = n
        snap = st.snapshot()
        snap["view"] = {"schema": SCHEMA, "mode": self.mode, "served_unix_ns": time.time_ns(),
                        "file": self.path.name}
        snap["player"] = {"t_s": (t_ns - self.start_ns) * 1e-9,
                          "duration_s": (self.end_ns - self.start_ns) * 1e-9,
                          "start_ns": self.start_ns, "playing": playing, "speed": speed}
        return snap

    def close(self) -> None:
        if self.sink is not None:
            self.sink.close()
