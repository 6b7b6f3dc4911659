"""The live side of ``positioner view``: a read-only monitor on the bus, the status the page
polls, and the same samples streamed into a Rerun relay for the viewer's plots.

Decimation: the monitor keeps the newest samples of each 1 kHz pose channel in small rings; the
page reads one snapshot per poll (10-20 Hz); the relay gets every sample the monitor buffered,
sent in batches every ``batch_s`` (a browser is never sent 1 kHz message by message).
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

from positioner.datasets.events import Json
from positioner.nodes.monitor import Monitor, stream_to_rerun

from .rerun_feed import RerunFeed

if TYPE_CHECKING:
    from positioner.bus.protocol import Bus

SCHEMA = "positioner.view/1"


class LiveView:
    """A monitor on ``bus``; ``status()`` is what the page shows; with ``rerun_url`` (a relay,
    ``RerunServer.url``) its samples are streamed there for the viewer."""

    mode = "live"
    rerun_close_s = 3.0
    """On close, how long the Rerun child may take to send the few seconds of plots queued."""

    def __init__(self, bus: Bus, *, rerun_url: str | None = None, rate_hz: float = 20.0,
                 batch_s: float = 0.1) -> None:
        # without Rerun nothing needs every sample: the newest of each read is decoded
        self.monitor = Monitor(bus, history=rerun_url is not None)
        self.sink: RerunFeed | None = None
        if rerun_url is not None:
            self.sink = RerunFeed(rerun_url, f"view-{bus.rig}-{time.strftime('%Y%m%dT%H%M%S')}",
                                  batch_s=batch_s, name=f"live: rig {bus.rig}")
            self.sink.scene()
        self.rerun_url = rerun_url
        self.period_s = 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="view-rerun", daemon=True)
        self.errors = 0

    def start(self) -> LiveView:
        self.monitor.start()
        if self.sink is not None:
            self._thread.start()
        return self

    def status(self) -> Json:
        """The monitor's snapshot (``positioner.monitor/1``) with the view's own fields."""
        snap = self.monitor.snapshot()
        snap["view"] = {"schema": SCHEMA, "mode": self.mode, "served_unix_ns": time.time_ns()}
        return snap

    def _run(self) -> None:
        seen = 0
        sink = self.sink
        assert sink is not None
        while not self._stop.wait(self.period_s):
            try:
                seen = stream_to_rerun(self.monitor, sink, self.monitor.snapshot(), seen)
            except (ValueError, OSError):  # the plots must not end the numbers: counted
                self.errors += 1

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.monitor.close()
        if self.sink is not None:
            self.sink.close(self.rerun_close_s)
