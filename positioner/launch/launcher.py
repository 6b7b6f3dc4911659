"""The launcher: a Zenoh router and every node each its own OS process, one run.

It starts the router (loopback unless ``--listen`` says otherwise) or connects to an
existing one (``--connect``), writes the run's config (``config.RunConfig``, with what it
resolved: the endpoint, the recording, the loop's socket, the nodes' login) once into the
run's scratch directory, spawns calibrator, logger, controller and source as fresh
interpreters that each read it, waits until each has declared its liveliness token, lets the
run go, and watches the processes. On success it waits for the logger to finalise the MCAP.
On a node crash or Ctrl-C it puts a ``node_lost`` event on the bus, stops every process it
started (SIGTERM: the source drops the currents, ``safe_state``; then SIGKILL after a grace
period) and reports what happened; the logger gets its SIGTERM last so it closes the file.

The router it starts (``run_router``, a process of its own) keeps a slow subscriber from
stalling the run: a lowlatency transport has no congestion control at all (a subscriber that
stops reading blocks the router's forwarding to everyone, the logger included), so this
router runs zenoh's queued transport, its nodes reach it on a unix socket in the run's
directory, where puts stay BLOCK (lossless to the logger and the calibrator), and what it
forwards over the network (monitors, anyone else on the endpoint) is DROP. A router that
goes away (``--connect``) is waited for: zenoh reconnects by itself, the loop goes on over
its direct link (lockstep holds the run meanwhile; in realtime the recording has a gap);
after ``ROUTER_WAIT_S`` the run stops.
"""

from __future__ import annotations

import contextlib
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

from positioner.bus.liveliness import ROUTER_WAIT_S
from positioner.bus.protocol import LIVELINESS_DELETE, LIVELINESS_PUT, BusError
from positioner.bus.security import Credentials, RouterConfig
from positioner.calibration.record import datasheet_record, load_record
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec, decode_json
from positioner.launch import warm
from positioner.launch.metadata import run_metadata
from positioner.nodes import realtime as rt
from positioner.run.config import RunConfig
from positioner.run.schedule import Schedule
from positioner.stage.params import NOMINAL

START_TIMEOUT_S = 30.0
GRACE_S = 5.0
# the run's router: its nodes' puts stay BLOCK on its unix socket, what it sends over the
# network is DROP (a subscriber that stops reading must not stall it; see the module doc)
ROUTER_SOCKET = "router.sock"
_NETWORK_EGRESS_DROP = [{"id": "network-egress-drop", "flows": ["egress"],
                         "messages": ["put", "delete"],
                         "link_protocols": ["tcp", "udp", "tls", "quic", "ws"],
                         "overwrite": {"congestion_control": "drop"}}]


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
    warnings: list[str] = field(default_factory=list)  # the run finished, but lost something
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
        "controller": {"tilt_gain": cfg.tilt_gain, "wait_for": ["logger"]},
        "calibration": {"wait_for": ["logger"]},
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
    from positioner.bus.protocol import BusError
    from positioner.bus.zenoh_session import ZenohBus, free_port, tune_process

    cfg.require_pipeline()
    rcfg, user, password_file = login(cfg)  # a bad router config: one line, nothing started
    creds = Credentials.from_file(user, password_file) \
        if user is not None and password_file is not None else None
    try:  # the first run after an install: compile once, not in every node
        warm.ensure(status)
    except warm.WarmError as e:
        raise LaunchError(str(e)) from None
    tune_process(runtime=False)  # it may run the router: see tune_process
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
            os.sched_setaffinity(0, {rt.OTHER_CPU})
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
        # the nodes reach a router of the run's own on its unix socket (see the module doc)
        inner = endpoint if net.connect else f"unixsock-stream/{workdir / ROUTER_SOCKET}"
        config_file = node_config(cfg, endpoint=inner, recording=path, workdir=workdir,
                                  start_ns=start_ns, metadata=meta_file,
                                  login=(user, password_file) if creds else None,
                                  ).write(workdir / CONFIG_FILE)
        router = None if net.connect else _start_router(
            [endpoint, inner], net.router_config, workdir / "router.log")
    except BaseException as e:
        shutil.rmtree(workdir, ignore_errors=True)
        if isinstance(e, BusError):
            raise LaunchError(str(e)) from None
        raise
    wall0 = time.monotonic()
    problems: list[str] = []
    warnings: list[str] = []
    loop: dict[str, Any] = {}
    calibrations: list[dict[str, Any]] = []
    bus = None
    started = False
    clock = _RunClock()
    try:
        try:
            bus = ZenohBus(spec.rig, connect=[inner],
                           config_overrides=creds.overrides() if creds else None)
        except BusError as e:
            raise LaunchError(str(e)) from None
        _own_signals()
        watch = bus.watch_nodes()
        evs = bus.subscribe(ch.EVENTS, capacity=4096, lossy=True)
        status_sub = bus.subscribe(ch.LOOP, capacity=1, lossy=True)
        token = bus.token("launcher")
        outage = _RouterWatch(bus, endpoint)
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
                    what = f"node {node} {_exit_text(rc)}"
                    _node_lost(bus, clock, node, what)
                    raise LaunchError(f"{what}{clock.during()}: {np_.last_line()}")
                # a clean exit: the controller and the logger end by themselves on run_end,
                # possibly before the source process has finished exiting
                if node == "source":
                    stopped = _stopped(np_.last_line())
                    if stopped is not None:
                        raise LaunchError(f"node source stopped before the end of the run"
                                          f"{clock.during()}: {stopped}")
                    done = True
            for m in evs.drain():
                try:
                    e = decode_json(m.payload)
                except ValueError:
                    continue
                clock.on_event(e)
                if on_event is not None:
                    on_event(e)
                if e.get("type") == events.Kind.REALTIME and isinstance(e.get("detail"), dict) \
                        and (slow := rt.wakeup_warning(e["detail"])) is not None:
                    warnings.append(slow)  # beside the run's misses, which it explains
                if e.get("type") in ("calibration_fitted", "calibration_failed"):
                    calibrations.append(e)
                if e.get("type") == "experiment_end":
                    sim_done += float(e.get("detail", {}).get("duration_s", 0.0))
                if e.get("type") == "run_end":
                    loop = dict(e.get("detail", {}))
            for m in status_sub.drain():
                clock.on_status(m.payload)
            outage.look(warnings, clock)
            if progress is not None:
                progress(sim_done, schedule.simulated_s)
            time.sleep(0.05)
        # the run is over: the controller, calibrator and logger finish by themselves on
        # run_end
        for node in ("controller", "calibrator", "logger"):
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
            _stop_router(router)
    wall = time.monotonic() - wall0
    if not started:  # nothing ran: leave nothing behind
        for f in (path, Path(f"{path}.part")):
            f.unlink(missing_ok=True)
    final = path if path.exists() else Path(f"{path}.part")
    ok = not problems and path.exists()
    if log_dir == workdir:
        problems = _keep_logs(workdir, path, problems, keep=not ok)
    else:  # the logs are where the caller asked; the scratch holds the metadata and socket
        shutil.rmtree(workdir, ignore_errors=True)
    return LaunchResult(final, ok, schedule.simulated_s, wall, problems, warnings, loop,
                        calibrations=calibrations)


class _RunClock:
    """Where the run is, as the launcher hears it: the experiment running and the source
    clock (from ``status/loop``, 10 Hz), to stamp and name what it reports."""

    def __init__(self) -> None:
        self.stamp_ns = 0
        self.experiment = ""
        self._status = codec("LoopStatus").values

    def on_event(self, e: dict[str, Any]) -> None:
        self.stamp_ns = max(self.stamp_ns, int(e.get("stamp_ns", 0) or 0))
        if e.get("type") == events.Kind.EXPERIMENT_START:
            d = e.get("detail")
            self.experiment = str(d.get("name", "")) if isinstance(d, dict) else ""
        elif e.get("type") == events.Kind.EXPERIMENT_END:
            self.experiment = ""

    def on_status(self, payload: bytes) -> None:
        try:
            self.stamp_ns = max(self.stamp_ns, int(self._status(payload)[0]))
        except ValueError:
            pass

    def during(self) -> str:
        at = f" at {self.stamp_ns * 1e-9:.1f} s" if self.stamp_ns else ""
        return f"{at} of {self.experiment}" if self.experiment and at else at


class _RouterWatch:
    """The launcher's session and its router: a stretch without it is a warning of the run
    (the recording has a gap there); longer than ``ROUTER_WAIT_S`` it stops the run."""

    def __init__(self, bus: Any, endpoint: str) -> None:
        self.bus, self.endpoint = bus, endpoint
        self.since: float | None = None

    def look(self, warnings: list[str], clock: _RunClock) -> None:
        now = time.monotonic()
        if not self.bus.connected():
            if self.since is None:
                self.since = now
            elif now - self.since > ROUTER_WAIT_S:
                raise LaunchError(f"the router at {self.endpoint} went away{clock.during()} "
                                  f"and did not come back within {ROUTER_WAIT_S:g} s")
        elif self.since is not None:
            warnings.append(f"the router at {self.endpoint} was away for "
                            f"{now - self.since:.1f} s{clock.during()}: the recording's seq "
                            "gaps say what it missed")
            self.since = None


def _node_lost(bus: Any, clock: _RunClock, node: str, what: str) -> None:
    """Say on the bus that a node is lost (the logger records it, unless it is the one), and
    count it, as the nodes count what they publish."""
    detail = {"node": node, "what": what, "experiment": clock.experiment,
              "action": "stopping the run"}
    published = events.Counts()
    with contextlib.suppress(BusError):  # best effort: the run is being stopped anyway
        bus.put(ch.EVENTS, events.event(clock.stamp_ns, "launcher", events.Kind.NODE_LOST, detail))
        published.add(ch.EVENTS.suffix)
        bus.put(ch.EVENTS, events.node_counts(clock.stamp_ns, "launcher", published,
                                              events.Counts()))


def _stopped(line: str) -> str | None:
    """Why the source stopped before the end of the run, from its last line (None: it did
    not)."""
    try:
        result = json.loads(line).get("loop")
    except (ValueError, AttributeError):
        return None
    return str(result["stopped"]) if isinstance(result, dict) and "stopped" in result \
        else None


def _start_router(listen: list[str], config: Path | None, log: Path) -> subprocess.Popen[bytes]:
    """The run's router in a process of its own (``run_router``), once it listens."""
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
            _stop_router(p)
            why = next((ln for ln in lines if ln.startswith("error: ")),
                       f"error: the router {_exit_text(p.returncode)}")
            raise LaunchError(why.removeprefix("error: "))
        if time.monotonic() > deadline:
            _stop_router(p)
            raise LaunchError(f"the router did not start within {START_TIMEOUT_S:g} s")
        time.sleep(0.02)


def _stop_router(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is None:
        p.terminate()
        if _wait(p, GRACE_S) is None:
            p.kill()
            _wait(p, 2.0)


def _keep_logs(workdir: Path, path: Path, problems: list[str], keep: bool) -> list[str]:
    """The run's scratch directory (node logs, the config, metadata, the sockets) goes when
    the run went well; after a failure the node logs and the config move beside the
    recording, where one looks, and the first problem names them. Where they cannot go (the
    recording's disk is full) they stay in the scratch directory, and the problem names it."""
    if not (keep and any(workdir.glob("*.log"))):
        shutil.rmtree(workdir, ignore_errors=True)
        return problems
    logs = path.with_name(path.name.removesuffix(".mcap") + ".logs")
    try:
        shutil.rmtree(logs, ignore_errors=True)
        logs.mkdir(parents=True)
        for f in [*workdir.glob("*.log"), workdir / CONFIG_FILE]:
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
