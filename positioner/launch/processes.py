"""The processes of a launched run: starting the router and the nodes as processes of their
own, waiting for them, stopping them (the logger last), and the scratch directory's logs."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

from positioner.bus.liveliness import Liveliness

START_TIMEOUT_S = 30.0
GRACE_S = 5.0
CONFIG_FILE = "run.toml"  # the run's config in its scratch directory, read by every node
# the run's router: its nodes' puts stay BLOCK on its unix socket, what it sends over the
# network is DROP (a subscriber that stops reading must not stall it; see launcher's doc)
ROUTER_SOCKET = "router.sock"
class LaunchError(RuntimeError):
    """A run could not be started or did not finish; the message is one line."""


@dataclass
class NodeProcess:
    name: str
    proc: subprocess.Popen[bytes]
    log: Path

    def last_line(self) -> str:
        try:
            lines = [ln for ln in self.log.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return lines[-1] if lines else ""


# The run's nodes reach its router on a unix socket, everyone else over the network: what goes
# out over the network is DROP, so a slow reader there holds up nobody. (A standalone router,
# whose nodes come over the network too, tells them by their zids: ``lossless_egress``.)
_NETWORK_EGRESS_DROP = [{"id": "network-egress-drop", "flows": ["egress"],
                         "messages": ["put", "delete"],
                         "link_protocols": ["tcp", "udp", "tls", "quic", "ws"],
                         "overwrite": {"congestion_control": "drop"}}]


def start_router(listen: list[str], config: Path | None, log: Path) -> subprocess.Popen[bytes]:
    """The run's router in a process of its own (``python -m positioner.bus.router``), once it
    listens."""
    spec = {"listen": listen, "config": str(config) if config else None,
            "overrides": {"qos/network": _NETWORK_EGRESS_DROP}}
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    with open(log, "wb") as fh:
        p = subprocess.Popen([sys.executable, "-m", "positioner.bus.router",
                              json.dumps(spec)], stdin=subprocess.DEVNULL, stdout=fh,
                             stderr=subprocess.STDOUT, env=env, start_new_session=True)
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
        if "ready" in lines:
            return p
        if p.poll() is not None or any(ln.startswith("error: ") for ln in lines):
            stop_router(p)
            why = next((ln for ln in lines if ln.startswith("error: ")),
                       f"error: the router {exit_text(p.returncode)}")
            raise LaunchError(why.removeprefix("error: "))
        if time.monotonic() > deadline:
            stop_router(p)
            raise LaunchError(f"the router did not start within {START_TIMEOUT_S:g} s")
        time.sleep(0.02)


def stop_router(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is None:
        p.terminate()
        if wait_exit(p, GRACE_S) is None:
            p.kill()
            wait_exit(p, 2.0)


def keep_logs(workdir: Path, path: Path, problems: list[str], keep: bool) -> list[str]:
    """The run's scratch directory (node logs, the config, metadata, the sockets) goes when
    the run went well; after a failure the node logs and the config move beside the
    recording, where one looks, and the first problem names them (with them a chunk the logger
    rescued from a full disk). Where they cannot go (the recording's disk is full) they stay in
    the scratch directory, and the problem names it."""
    if not (keep and any(workdir.glob("*.log"))):
        shutil.rmtree(workdir, ignore_errors=True)
        return problems
    logs = path.with_name(path.name.removesuffix(".mcap") + ".logs")
    try:
        shutil.rmtree(logs, ignore_errors=True)
        logs.mkdir(parents=True)
        for f in [*workdir.glob("*.log"), *workdir.glob("*.rescued.mcap"),
                  workdir / CONFIG_FILE]:
            if f.exists():
                shutil.copy2(f, logs / f.name)
    except OSError:
        shutil.rmtree(logs, ignore_errors=True)
        logs = workdir
    else:
        shutil.rmtree(workdir, ignore_errors=True)
    if problems:
        problems = [f"{problems[0]} (node logs: {logs})", *problems[1:]]
    return problems


def own_signals() -> None:
    """Zenoh's runtime installs its own SIGINT handler at the OS level, which swallows
    Ctrl-C; take SIGINT back for Python, and treat SIGTERM the same way, so that either stops
    the run cleanly (every node stopped, the logger last)."""
    def interrupt(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)


def wait_started(procs: dict[str, NodeProcess], live: Liveliness) -> None:
    """Until every node has its token up; a node that exits first, or the start-up timeout,
    is a LaunchError that says which."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while not set(procs) <= live.alive:
        for node, np_ in procs.items():
            rc = np_.proc.poll()
            if rc is not None and node not in live.alive:
                raise LaunchError(f"node {node} failed to start ({exit_text(rc)}): "
                                  f"{np_.last_line()}")
        if time.monotonic() > deadline:
            raise LaunchError(f"nodes {', '.join(sorted(set(procs) - live.alive))} did not "
                              f"start within {START_TIMEOUT_S:g} s")
        live.poll(0.1)


def exit_text(rc: int) -> str:
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return f"exited with code {rc}"


def wait_exit(p: subprocess.Popen[bytes], timeout: float) -> int | None:
    try:
        return p.wait(timeout)
    except subprocess.TimeoutExpired:
        return None


def stop_all(procs: dict[str, NodeProcess]) -> None:
    """SIGTERM everything still running: the source (the stage to its safe state) and the
    calibrator together, then the controller, the logger last (it closes the file after the
    rest); then SIGKILL what did not exit within the grace period. Each exit takes ~0.4-0.6 s
    (the session's close): one after another they took 1.5 s after a kill (2026-12-20)."""
    groups = (("source", "calibrator"), ("controller",), ("logger",))
    order = [n for group in groups for n in group if n in procs]
    for group in groups:
        signalled = []
        for n in group:
            p = procs[n].proc if n in procs else None
            if p is not None and p.poll() is None:
                try:
                    p.terminate()
                except ProcessLookupError:
                    pass
                signalled.append(p)
        if group is not groups[-1]:  # the logger: the grace period below
            give_up = time.monotonic() + 2.0
            for p in signalled:
                wait_exit(p, max(0.0, give_up - time.monotonic()))
    deadline = time.monotonic() + GRACE_S
    for n in order:
        p = procs[n].proc
        left = max(0.1, deadline - time.monotonic())
        if wait_exit(p, left) is None:
            p.kill()
            wait_exit(p, 2.0)
