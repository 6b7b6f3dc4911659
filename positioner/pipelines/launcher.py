"""The launcher: a Zenoh router in this process, every node its own OS process, one run.

It starts the router (loopback unless ``--listen`` says otherwise) or connects to an
existing one (``--connect``), writes the run's config (``config.RunConfig``, with what it
resolved: the endpoint, the recording, the loop's socket, the nodes' login) once into the
run's scratch directory, spawns calibrator, logger, controller and source as fresh
interpreters that each read it, waits until each has declared its liveliness token, lets the
run go, and watches the processes. On success it waits for the logger to finalise the MCAP.
On a node crash or Ctrl-C it stops every process it started (SIGTERM, then SIGKILL after a
grace period) and reports what happened; the logger gets its SIGTERM last so it closes the
file.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from positioner.calibration.record import datasheet_record, load_record
from positioner.datasets import channels as ch
from positioner.datasets.codec import decode_json
from positioner.stage.params import NOMINAL

from .bus import LIVELINESS_DELETE, LIVELINESS_PUT
from .config import RunConfig
from .realtime import OTHER_CPU
from .runner import run_metadata
from .schedule import Schedule
from .security import Credentials, RouterConfig

START_TIMEOUT_S = 30.0
GRACE_S = 5.0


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


@dataclass
class LaunchResult:
    path: Path
    ok: bool
    sim_s: float
    wall_s: float
    problems: list[str] = field(default_factory=list)
    loop: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)
    # calibration_fitted / calibration_failed events of the run (the calibrator's fits)
    calibrations: list[dict[str, Any]] = field(default_factory=list)

    @property
    def speed(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


CONFIG_FILE = "run.toml"  # the run's config in its scratch directory, read by every node


def _node_cmd(name: str, config: Path) -> list[str]:
    return [sys.executable, "-m", "positioner.cli.main", "node", name, "--config", str(config)]


def login(cfg: RunConfig) -> tuple[RouterConfig | None, str | None, Path | None]:
    """The router config the run names (checked here, before anything starts) and the login
    of the nodes (and of the launcher): the config's user, else the router's first node user."""
    net = cfg.network
    rcfg = RouterConfig.load(net.router_config) if net.router_config is not None else None
    if net.user is not None:
        return rcfg, net.user, net.password_file
    login = rcfg.node_user() if rcfg is not None else None
    if login is not None:
        return rcfg, login.name, login.password_file
    if rcfg is not None and rcfg.users:
        raise ValueError(f"router config {net.router_config}: no user with role node and a "
                         "password_file, as which the run's nodes would log in")
    return rcfg, None, None


def node_config(cfg: RunConfig, *, endpoint: str, recording: Path, workdir: Path,
                start_ns: int, metadata: Path,
                login: tuple[str, Path | None] | None = None) -> RunConfig:
    """The one config of a launched run's nodes: the run's, with what the launcher resolved
    (the router's endpoint, the recording, the loop's socket in the scratch ``workdir``, the
    tilt gain of the mode, the nodes' ``login``: a user and its password file, never the
    password)."""
    net = cfg.network
    network: dict[str, Any] = {"connect": endpoint} if net.connect else {"listen": endpoint}
    if login is not None:
        network |= {"user": login[0], "password_file": login[1]}
    if cfg.launch.direct and net.loop is None:
        network["loop"] = f"unixsock-stream/{workdir / 'loop.sock'}"
    return cfg.updated({
        "run": {"out": recording},
        "source": {"wait_for": ["calibrator", "logger", "controller"]},
        "controller": {"tilt_gain": cfg.tilt_gain},
        "logger": {"epoch_ns": start_ns, "metadata": metadata},
        "network": network,
        "launch": {"parent": "launcher"},
    })


def launch(cfg: RunConfig, *, log_dir: Path | None = None,
           progress: Callable[[float, float], None] | None = None,
           on_event: Callable[[dict[str, Any]], None] | None = None,
           status: Callable[[str], None] | None = None) -> LaunchResult:
    """Run ``cfg`` over Zenoh: its router (or the one at ``network.connect``), and every node
    a process of its own reading the one config this writes into the run's scratch directory.
    The node logs go to ``log_dir`` (default: the scratch directory, kept beside the recording
    after a failure)."""
    from . import warm
    from .zenoh_bus import BusError, ZenohBus, free_port, start_router, tune_process

    cfg.require_pipeline()
    rcfg, user, password_file = login(cfg)  # a bad router config: one line, nothing started
    creds = Credentials.from_file(user, password_file) \
        if user is not None and password_file is not None else None
    if not warm.warmed():  # the first run after an install: compile once, not in every node
        if status is not None:
            status("compiling the 1 kHz kernels (first run after an install, about a minute)")
        warm.warm()
    tune_process()
    spec = cfg.run
    name, exps = spec.experiments()
    schedule = Schedule(exps, int(round(NOMINAL.sample_period_s * 1e9)))
    record_path = cfg.calibration.record
    calibration = load_record(record_path, spec.rig) if record_path else \
        datasheet_record(spec.rig, NOMINAL)
    path = spec.output_path(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    realtime = spec.mode == "realtime"
    if cfg.launch.pin and realtime and hasattr(os, "sched_setaffinity"):
        try:  # before the router starts: its threads inherit the CPU, and so do the nodes
            os.sched_setaffinity(0, {OTHER_CPU})
        except OSError:
            pass
    net = cfg.network
    endpoint = net.connect or net.listen or (
        rcfg.listen[0] if rcfg is not None and rcfg.source else f"tcp/127.0.0.1:{free_port()}")
    procs: dict[str, NodeProcess] = {}
    workdir = Path(tempfile.mkdtemp(prefix="positioner-run-"))
    log_dir = log_dir or workdir
    start_ns = time.time_ns()
    nodes = ["calibrator", "logger", "controller", "source"]
    try:
        meta_file = workdir / "metadata.json"
        meta_file.write_text(json.dumps(run_metadata(spec, name, exps, calibration, nodes,
                                                     start_ns)))
        config_file = node_config(cfg, endpoint=endpoint, recording=path, workdir=workdir,
                                  start_ns=start_ns, metadata=meta_file,
                                  login=(user, password_file) if creds else None,
                                  ).write(workdir / CONFIG_FILE)
        router = None if net.connect else start_router([endpoint], config=rcfg)
    except BaseException as e:
        shutil.rmtree(workdir, ignore_errors=True)
        if isinstance(e, BusError):
            raise LaunchError(str(e)) from None
        raise
    wall0 = time.monotonic()
    problems: list[str] = []
    loop: dict[str, Any] = {}
    calibrations: list[dict[str, Any]] = []
    bus = None
    started = False
    try:
        try:
            bus = ZenohBus(spec.rig, connect=[endpoint],
                           config_overrides=creds.overrides() if creds else None)
        except BusError as e:
            raise LaunchError(str(e)) from None
        _own_signals()
        watch = bus.watch_nodes()
        evs = bus.subscribe(ch.EVENTS, capacity=4096, lossy=True)
        token = bus.token("launcher")
        for node in nodes:
            log = log_dir / f"{node}.log"
            fh = open(log, "wb")  # noqa: SIM115 - handed to the child
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            p = subprocess.Popen(_node_cmd(node, config_file),
                                 stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                 env=env, start_new_session=True)
            fh.close()
            procs[node] = NodeProcess(node, p, log)
        _wait_started(procs, watch)
        started = True
        done = False
        sim_done = 0.0
        while not done:
            for node, np_ in procs.items():
                rc = np_.proc.poll()
                if rc is None:
                    continue
                if rc != 0:
                    raise LaunchError(f"node {node} {_exit_text(rc)}: {np_.last_line()}")
                # a clean exit: the controller and the logger end by themselves on run_end,
                # possibly before the source process has finished exiting
                if node == "source":
                    done = True
            for m in evs.drain():
                try:
                    e = decode_json(m.payload)
                except ValueError:
                    continue
                if on_event is not None:
                    on_event(e)
                if e.get("type") in ("calibration_fitted", "calibration_failed"):
                    calibrations.append(e)
                if e.get("type") == "experiment_end":
                    sim_done += float(e.get("detail", {}).get("duration_s", 0.0))
                if e.get("type") == "run_end":
                    loop = dict(e.get("detail", {}))
            if progress is not None:
                progress(sim_done, schedule.simulated_s)
            time.sleep(0.05)
        # the run is over: the controller and the logger finish by themselves on run_end
        for node in ("controller", "logger"):
            rc = _wait(procs[node].proc, 30.0 if node == "logger" else GRACE_S)
            if rc is None:
                problems.append(f"node {node} did not finish after the run; stopped it")
            elif rc != 0:
                problems.append(f"node {node} {_exit_text(rc)}: {procs[node].last_line()}")
        for m in evs.drain():
            try:
                e = decode_json(m.payload)
            except ValueError:
                continue
            if e.get("type") == "run_end":
                loop = dict(e.get("detail", {}))
        token.close()
    except KeyboardInterrupt:
        problems.append("interrupted (Ctrl-C): stopped every node")
    except LaunchError as e:
        problems.append(str(e))
        # let the source's watchdog act and the logger record it before stopping them
        time.sleep(0.5)
    finally:
        _stop_all(procs)
        if bus is not None:
            bus.close()
        if router is not None:
            router.close()
    wall = time.monotonic() - wall0
    if not started:  # nothing ran: leave nothing behind
        for p in (path, Path(f"{path}.part")):
            p.unlink(missing_ok=True)
    final = path if path.exists() else Path(f"{path}.part")
    ok = not problems and path.exists()
    if log_dir == workdir:
        problems = _keep_logs(workdir, path, problems, keep=not ok)
    else:  # the logs are where the caller asked; the scratch holds the metadata and socket
        shutil.rmtree(workdir, ignore_errors=True)
    return LaunchResult(final, ok, schedule.simulated_s, wall, problems, loop,
                        calibrations=calibrations)


def _keep_logs(workdir: Path, path: Path, problems: list[str], keep: bool) -> list[str]:
    """The run's scratch directory (node logs, the config, metadata, the loop's socket) goes
    when the run went well; after a failure the node logs and the config move beside the
    recording, where one looks, and the first problem names them."""
    try:
        if keep and any(workdir.glob("*.log")):
            logs = path.with_name(path.name.removesuffix(".mcap") + ".logs")
            shutil.rmtree(logs, ignore_errors=True)
            logs.mkdir(parents=True)
            for f in [*workdir.glob("*.log"), workdir / CONFIG_FILE]:
                if f.exists():
                    shutil.move(str(f), logs / f.name)
            if problems:
                problems = [f"{problems[0]} (node logs: {logs})", *problems[1:]]
    except OSError:
        pass  # the logs stay in the scratch directory, which then stays too
    else:
        shutil.rmtree(workdir, ignore_errors=True)
    return problems


def _own_signals() -> None:
    """Zenoh's runtime installs its own SIGINT handler at the OS level, which swallows
    Ctrl-C; take SIGINT back for Python, and treat SIGTERM the same way, so that either stops
    the run cleanly (every node stopped, the logger last)."""
    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)


def _wait_started(procs: dict[str, NodeProcess], watch: Any) -> None:
    want = set(procs)
    seen: set[str] = set()
    deadline = time.monotonic() + START_TIMEOUT_S
    while not want <= seen:
        for node, np_ in procs.items():
            rc = np_.proc.poll()
            if rc is not None and node not in seen:
                raise LaunchError(f"node {node} failed to start ({_exit_text(rc)}): "
                                  f"{np_.last_line()}")
        if time.monotonic() > deadline:
            raise LaunchError(f"nodes {', '.join(sorted(want - seen))} did not start within "
                              f"{START_TIMEOUT_S:g} s")
        m = watch.recv(timeout=0.1)
        if m is not None:
            node = m.key.rsplit("/", 1)[-1]
            if m.encoding == LIVELINESS_PUT:
                seen.add(node)
            elif m.encoding == LIVELINESS_DELETE:
                seen.discard(node)


def _exit_text(rc: int) -> str:
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return f"exited with code {rc}"


def _wait(p: subprocess.Popen[bytes], timeout: float) -> int | None:
    try:
        return p.wait(timeout)
    except subprocess.TimeoutExpired:
        return None


def _stop_all(procs: dict[str, NodeProcess]) -> None:
    """SIGTERM everything still running (logger last, so it closes the file after the rest),
    then SIGKILL what did not exit within the grace period."""
    order = [n for n in ("source", "controller", "calibrator", "logger") if n in procs]
    for n in order:
        p = procs[n].proc
        if p.poll() is None:
            try:
                p.terminate()
            except ProcessLookupError:
                pass
            if n != "logger":
                _wait(p, 2.0)
    deadline = time.monotonic() + GRACE_S
    for n in order:
        p = procs[n].proc
        left = max(0.1, deadline - time.monotonic())
        if _wait(p, left) is None:
            p.kill()
            _wait(p, 2.0)
