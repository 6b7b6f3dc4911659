"""The Rerun side of the view in a process of its own: a child (``spawn``) that holds the
``RerunSink`` streaming to the relay (``rerun_server``), fed over a pipe.

Why a process: the numbers are served by a process that holds the bus and nothing of Rerun
(its SDK's threads, batching and encoding run in the child), so a viewer that falls behind or a
child that dies costs the plots, never the numbers. Why a bounded queue in front of the pipe:
``samples`` and ``event`` never wait. A thread of the feed's own writes to the pipe; when the
child does not read (busy, stopped, gone) the pipe fills, that thread waits, the queue fills
and what comes next is dropped and counted (``dropped``), so nothing Rerun does can hold up the
thread that calls the feed, nor through it the monitor (tests/unit/view/test_live.py stops
the child and watches the view's numbers keep up).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import threading
import time
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from positioner.analysis.rerun_view import RerunSink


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


def _send_recording(sink: RerunSink, path: str, rig: str) -> None:
    """A recording's plots (``send_file``: a long one a few chunks at a time, enveloped)."""
    from positioner.analysis.rerun_view import send_file
    from positioner.datasets.reader import Recording

    with Recording(path) as rec:
        send_file(sink, rec, rig)


QUEUE = 64
"""Messages waiting for the pipe: at the view's 10 batches a second, 6 s of plots."""
STUCK_S = 1.0
"""On close, a child that took nothing from the pipe for this long is not waited for."""


class RerunFeed:
    """The parent's end: ``samples`` and ``event`` as a ``RerunSink`` takes them (so
    ``nodes.monitor.stream_to_rerun`` feeds either), ``recording`` sends a whole file. Neither
    waits for the child: past ``queue`` messages waiting they are dropped (``dropped``)."""

    def __init__(self, url: str, recording_id: str, *, name: str = "", batch_s: float = 0.1,
                 queue_size: int | None = None) -> None:
        ctx = mp.get_context("spawn")  # sessions and runtimes do not survive a fork
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child, args=(child, url, recording_id, name, batch_s),
                                 name="positioner-view-rerun", daemon=True)
        self._proc.start()
        child.close()
        self._queue: queue.Queue[tuple[object, ...] | None] = queue.Queue(
            QUEUE if queue_size is None else queue_size)
        self.dropped = 0
        self.sent = 0
        self._writer = threading.Thread(target=self._write, name="view-rerun-pipe",
                                        daemon=True)
        self._writer.start()

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def _write(self) -> None:  # the only thread that may wait for the child
        while (msg := self._queue.get()) is not None:
            try:
                self._conn.send(msg)
                self.sent += 1
            except (BrokenPipeError, OSError):  # the child is gone: only the plots stop
                self.dropped += 1

    def _send(self, *msg: object) -> None:
        try:
            self._queue.put_nowait(msg)
        except queue.Full:  # the child is behind: these plots are lost, the numbers are not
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

    def close(self, timeout_s: float = 15.0) -> None:
        """Lets the child send what is queued while it reads (within ``timeout_s``), then ends
        it: a child that reads nothing for ``STUCK_S`` is not waited for."""
        end = time.monotonic() + timeout_s
        self._send("close")
        last = -1
        while time.monotonic() < end and last != self.sent:  # stops when the child does
            last = self.sent
            try:
                self._queue.put(None, timeout=STUCK_S)
                break
            except queue.Full:
                continue
        last = -1
        while self._writer.is_alive() and time.monotonic() < end and last != self.sent:
            last = self.sent
            self._writer.join(STUCK_S)
        if not self._writer.is_alive():
            self._proc.join(max(0.1, end - time.monotonic()))
        if self._proc.is_alive():
            self._proc.kill()  # a stopped child takes no SIGTERM until continued
            self._proc.join(5)
        if self._writer.is_alive():  # it waited on the child's pipe, which is broken now
            with contextlib.suppress(queue.Full):
                self._queue.put(None, timeout=5)
            self._writer.join(5)
        self._conn.close()
