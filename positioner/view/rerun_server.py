"""Rerun's relay and web viewer in a process of their own: rerun-sdk's ``rerun`` binary with
``--serve-web`` on two free loopback ports.

A process of its own rather than ``RecordingStream.serve_relay`` in the view: the relay then
lives as long as the view, not as long as one recording stream, buffers for late viewers up to
its own memory limit, and its threads and memory stay out of the process serving the numbers.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from importlib.util import find_spec
from pathlib import Path

_PR_SET_PDEATHSIG = 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rerun_binary() -> str | None:
    """The viewer binary the rerun-sdk wheel ships (``rerun_cli``), else the one on PATH: the
    ``rerun`` on PATH may be a Python wrapper that starts the binary as its child."""
    from positioner.analysis.rerun_view import viewer_executable

    spec = find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        exe = Path(spec.origin).parent / "rerun"
        if exe.is_file():
            return str(exe)
    return viewer_executable()


def _die_with_parent() -> None:  # the relay must not outlive a view that was killed
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


class RerunServer:
    """``rerun --serve-web`` on loopback: ``url`` for the SDK (a ``RerunSink(connect=url)``) and
    the viewer's data, ``web_port`` for the viewer's files. A context manager."""

    def __init__(self, memory_limit: str = "512MiB", timeout_s: float = 20.0) -> None:
        exe = _rerun_binary()
        if exe is None:
            raise OSError("no `rerun` executable on PATH or in the rerun-sdk package; "
                          "run with --no-rerun")
        self.grpc_port, self.web_port = _free_port(), _free_port()
        self.url = f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"
        self.proc = subprocess.Popen(
            [exe, "--serve-web", "--bind", "127.0.0.1", "--port", str(self.grpc_port),
             "--web-viewer-port", str(self.web_port), "--server-memory-limit", memory_limit,
             "--hide-welcome-screen"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            start_new_session=True,  # its own group: close() ends whatever it started
            preexec_fn=_die_with_parent)  # noqa: PLW1509 (no threads yet that fork could copy)
        deadline = time.monotonic() + timeout_s
        while not (_listening(self.grpc_port) and _listening(self.web_port)):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                err = self.proc.communicate(timeout=5)[1] if self.proc.poll() is not None \
                    else b""
                self.close()
                first = (err or b"").decode(errors="replace").strip().splitlines()
                raise OSError("Rerun's web viewer did not start"
                              + (f": {first[-1]}" if first else f" within {timeout_s:g} s"))
            time.sleep(0.1)

    def close(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.proc.pid, sig)  # the group: a wrapper's child too
            except ProcessLookupError:
                break
            try:
                self.proc.wait(5)
                break
            except subprocess.TimeoutExpired:
                continue
        if self.proc.stderr is not None:
            self.proc.stderr.close()

    def __enter__(self) -> RerunServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
