"""The Rerun side of the view in a process of its own: a child (``spawn``) that holds the
``RerunSink`` streaming to the relay (``rerun_server``), fed over a pipe.

Why a process: the numbers are served by a process that holds the bus and nothing of Rerun
(its SDK's threads, batching and encoding run in the child), so a viewer that falls behind or a
child that dies costs the plots, never the numbers. (It did not cure the stall that
benchmarks/bench_view.py shows with a software-rendered viewer following live data on this
2-core machine, 2026-12-19, whatever process the relay and the SDK were in: README, Watching
in a browser.)
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
from multiprocessing.connection import Connection
from typing import Any

import numpy as np


def _child(conn: Connection, url: str, recording_id: str, name: str, batch_s: float) -> None:
    from positioner.analysis.rerun_view import RerunSink
    from positioner.stage.params import NOMINAL

    sink = RerunSink(recording_id, connect=url, batch_s=batch_s, name=name)
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                break
            kind = msg[0]
            if kind == "scene":
                sink.scene(NOMINAL)
            elif kind == "samples":
                sink.samples(msg[1], pose=msg[2], setpoint=msg[3], estimate=msg[4])
            elif kind == "event":
                sink.event(msg[1], msg[2], msg[3])
            elif kind == "recording":
                _send_recording(sink, msg[1], msg[2])
            elif kind == "close":
                break
    finally:
        sink.close()


def _send_recording(sink: Any, path: str, rig: str) -> None:
    from positioner.analysis.reading import Channels
    from positioner.analysis.rerun_view import read_poses, send_recording
    from positioner.datasets.reader import Recording

    with Recording(path) as rec:
        chans = Channels(rec, rig)
        send_recording(sink, read_poses(chans), chans.events())


class RerunFeed:
    """The parent's end: ``samples`` and ``event`` as a ``RerunSink`` takes them (so
    ``nodes.monitor.stream_to_rerun`` feeds either), ``recording`` sends a whole file."""

    def __init__(self, url: str, recording_id: str, *, name: str = "", batch_s: float = 0.1
                 ) -> None:
        ctx = mp.get_context("spawn")  # sessions and runtimes do not survive a fork
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child, args=(child, url, recording_id, name, batch_s),
                                 name="positioner-view-rerun", daemon=True)
        self._proc.start()
        child.close()
        self._lock = threading.Lock()
        self.dropped = 0

    def _send(self, *msg: object) -> None:
        with self._lock:
            try:
                self._conn.send(msg)
            except (BrokenPipeError, OSError):  # the child is gone: only the plots stop
                self.dropped += 1

    def scene(self) -> None:
        self._send("scene")

    def samples(self, t_s: np.ndarray, pose: np.ndarray | None = None,
                setpoint: np.ndarray | None = None, estimate: np.ndarray | None = None
                ) -> None:
        self._send("samples", t_s, pose, setpoint, estimate)

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        self._send("event", t_s, text, level)

    def recording(self, path: str | os.PathLike[str], rig: str) -> None:
        self._send("recording", os.fspath(path), rig)

    def close(self) -> None:
        self._send("close")
        self._conn.close()
        self._proc.join(15)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5)
