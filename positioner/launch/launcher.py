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

The router it starts (``bus.router``, a process of its own) keeps a slow subscriber from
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
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from positioner.bus.liveliness import Liveliness
from positioner.bus.protocol import Bus, BusError, Subscription
from positioner.bus.security import Credentials, RouterConfig
from positioner.calibration.record import CalibrationRecord, datasheet_record, load_record
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.seq_stats import SeqCounts
from positioner.launch import warm
from positioner.launch.hearing import Hearing, RouterWatch, node_lost
from positioner.launch.metadata import run_metadata
from positioner.launch.processes import (
    CONFIG_FILE,
    GRACE_S,
    ROUTER_SOCKET,
    LaunchError,
    NodeProcess,
    exit_text,
    keep_logs,
    own_signals,
    start_router,
    stop_all,
    stop_router,
    wait_exit,
    wait_started,
)
from positioner.nodes import realtime as rt
from positioner.run.config import RunConfig
from positioner.run.experiments import Experiment
from positioner.run.schedule import Schedule
from positioner.stage.params import NOMINAL

if TYPE_CHECKING:
    from positioner.analysis.report import Report


@dataclass
class LaunchResult:
    path: Path
    ok: bool
    sim_s: float
    wall_s: float
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # the run finished, but lost something
    loop: events.Json = field(default_factory=dict)
    stats: dict[str, SeqCounts] = field(default_factory=dict)  # RunWriter.stats()
    # calibration_fitted / calibration_failed events of the run (the calibrator's fits)
    calibrations: list[events.Json] = field(default_factory=list)
    # the logger's report of the recording (what its metrics record holds), for the summary
    report: Report | None = None

    @property
    def speed(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")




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
    network: dict[str, object] = {"connect": endpoint} if net.connect else {"listen": endpoint}
    if login is not None:
        network |= {"user": login[0], "password_file": login[1]}
    if cfg.launch.direct and net.loop_link == "unix" and net.loop_socket is None:
        network["loop_socket"] = workdir / "loop.sock"  # workdir is mode 0700 (mkdtemp)
    elif cfg.launch.direct and net.loop_link == "zenoh" and net.loop is None:
        network["loop"] = f"unixsock-stream/{workdir / 'loop.sock'}"
    return cfg.updated({
        "run": {"out": recording},
        "source": {"wait_for": ["calibrator", "logger", "controller"]},
        "controller": {"tilt_gain": cfg.tilt_gain, "wait_for": ["logger"]},
        "calibration": {"wait_for": ["logger"]},
        "logger": {"epoch_ns": start_ns, "metadata": metadata, "rescue_dir": workdir,
                   "report_to": workdir / REPORT_FILE},
        "network": network,
        "launch": {"parent": "launcher"},
    })


NODES = ("calibrator", "logger", "controller", "source")  # in the order they start
REPORT_FILE = "report.pickle"  # the logger's report of the recording, in the scratch dir


@dataclass
class _Plan:
    """What a launched run is, resolved before anything starts (a bad value stops it here)."""

    cfg: RunConfig
    login: tuple[str, Path | None] | None  # the nodes' user and password file
    creds: Credentials | None
    name: str
    exps: list[Experiment]
    schedule: Schedule
    calibration: CalibrationRecord
    path: Path  # the recording
    endpoint: str  # the router's: the run's own, or the one it connects to


def _plan(cfg: RunConfig, status: Callable[[str], None] | None) -> _Plan:
    from positioner.bus.zenoh_config import free_port, tune_process

    cfg.require_pipeline()
    rcfg, user, password_file = login(cfg)  # a bad router config: one line, nothing started
    creds = Credentials.from_file(user, password_file) \
        if user is not None and password_file is not None else None
    spec = cfg.run
    name, exps = spec.experiments()
    record_path = cfg.calibration.record
    calibration = load_record(record_path, spec.rig) if record_path else \
        datasheet_record(spec.rig, NOMINAL)
    path = spec.output_path(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = cfg.network
    endpoint = net.connect or net.listen or (
        rcfg.listen[0] if rcfg is not None and rcfg.source else f"tcp/127.0.0.1:{free_port()}")
    if not net.connect:  # a router the run would not be allowed: said before any compile
        from positioner.bus.router import exposure_problem

        problem = exposure_problem([endpoint], rcfg, {})
        if problem is not None:
            raise LaunchError(problem)
    try:  # the first run after an install: compile once, not in every node
        warm.ensure(status)
    except warm.WarmError as e:
        raise LaunchError(str(e)) from None
    tune_process(runtime=False)  # it may run the router: see tune_process
    return _Plan(cfg, (user, password_file) if creds and user else None, creds, name, exps,
                 Schedule(exps, int(round(NOMINAL.sample_period_s * 1e9))), calibration,
                 path, endpoint)


def _prepare(plan: _Plan, workdir: Path, start_ns: int
             ) -> tuple[str, Path, subprocess.Popen[bytes] | None]:
    """The run's scratch directory (its metadata and the nodes' one config) and its router;
    returns the endpoint the nodes reach, the config file and the router's process."""
    cfg = plan.cfg
    meta_file = workdir / "metadata.json"
    meta_file.write_text(json.dumps(run_metadata(cfg.run, plan.name, plan.exps,
                                                 plan.calibration, list(NODES), start_ns,
                                                 cfg.network.loop_link,
                                                 cfg.publish_batch)))
    net = cfg.network
    # the nodes reach a router of the run's own on its unix socket (see the module doc)
    inner = plan.endpoint if net.connect else f"unixsock-stream/{workdir / ROUTER_SOCKET}"
    config_file = node_config(cfg, endpoint=inner, recording=plan.path, workdir=workdir,
                              start_ns=start_ns, metadata=meta_file, login=plan.login,
                              ).write(workdir / CONFIG_FILE)
    router = None if net.connect else start_router(
        [plan.endpoint, inner], net.router_config, workdir / "router.log")
    return inner, config_file, router


def _spawn(config_file: Path, log_dir: Path) -> dict[str, NodeProcess]:
    """Every node a fresh interpreter reading ``config_file``, its output in its log."""
    procs: dict[str, NodeProcess] = {}
    for node in NODES:
        log = log_dir / f"{node}.log"
        with open(log, "wb") as fh:  # the child has its own copy of the descriptor
            p = subprocess.Popen(_node_cmd(node, config_file),
                                 stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                 env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                 start_new_session=True)
        procs[node] = NodeProcess(node, p, log)
    return procs


def _supervise(procs: dict[str, NodeProcess], bus: Bus, hearing: Hearing,
               evs: Subscription, status_sub: Subscription, router: RouterWatch,
               progress: Callable[[float, float], None] | None, total_s: float) -> None:
    """Until the source has finished the run and the others after it: a node that fails,
    or a source that stopped before the end, is a LaunchError (the others are told,
    ``node_lost``); nodes that do not finish cleanly after the run, an ``_Unfinished``."""
    clock = hearing.clock
    done = False
    while not done:
        for node, np_ in procs.items():
            rc = np_.proc.poll()
            if rc is None:
                continue
            if rc != 0:
                what = f"node {node} {exit_text(rc)}"
                node_lost(bus, clock, node, what)
                raise LaunchError(f"{what}{clock.during()}: {np_.last_line()}")
            # a clean exit: the controller and the logger end by themselves on run_end,
            # possibly before the source process has finished exiting
            if node == "source":
                stopped = _stopped(np_.last_line())
                if stopped is not None:
                    raise LaunchError(f"node source stopped before the end of the run"
                                      f"{clock.during()}: {stopped}")
                done = True
        hearing.take(evs.drain())
        for m in status_sub.drain():
            clock.on_status(m.payload)
        router.look(hearing.warnings, clock)
        if progress is not None:
            progress(hearing.sim_done, total_s)
        time.sleep(0.05)
    # the run is over: the controller, calibrator and logger finish by themselves on
    # run_end
    problems = []
    for node in ("controller", "calibrator", "logger"):
        rc = wait_exit(procs[node].proc, 30.0 if node == "logger" else GRACE_S)
        if rc is None:
            problems.append(f"node {node} did not finish after the run; stopped it")
        elif rc != 0:
            problems.append(f"node {node} {exit_text(rc)}: {procs[node].last_line()}")
    hearing.take(evs.drain())
    if problems:
        raise _Unfinished(problems)


class _Unfinished(Exception):
    """The run ended, but nodes did not finish cleanly after it (each a problem line)."""

    def __init__(self, problems: list[str]) -> None:
        super().__init__("; ".join(problems))
        self.problems = problems


def launch(cfg: RunConfig, *, log_dir: Path | None = None,
           progress: Callable[[float, float], None] | None = None,
           on_event: Callable[[events.Json], None] | None = None,
           status: Callable[[str], None] | None = None) -> LaunchResult:
    """Run ``cfg`` over Zenoh: its router (or the one at ``network.connect``), and every node
    a process of its own reading the one config this writes into the run's scratch directory.
    The node logs go to ``log_dir`` (default: the scratch directory, kept beside the recording
    after a failure)."""
    plan = _plan(cfg, status)
    with _other_cpu(cfg.pinned):
        return _launch(plan, log_dir, on_event, progress)


@contextlib.contextmanager
def _other_cpu(pin: bool) -> Iterator[None]:
    """This process on the CPU the loop does not use, while the run lasts (its router's
    threads inherit it; the nodes start on every CPU, then the source and the controller
    take the loop's and the logger and the calibrator this one), and back to what it had
    after (a caller's other work keeps its CPUs)."""
    had: set[int] | None = None
    if pin and (os.cpu_count() or 1) > 1 and hasattr(os, "sched_setaffinity"):
        try:
            had = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {rt.OTHER_CPU})
        except OSError:
            had = None
    try:
        yield
    finally:
        if had is not None:
            try:
                os.sched_setaffinity(0, had)
            except OSError:
                pass


def _launch(plan: _Plan, log_dir: Path | None,
            on_event: Callable[[events.Json], None] | None,
            progress: Callable[[float, float], None] | None) -> LaunchResult:
    from positioner.bus.zenoh_session import ZenohBus

    cfg = plan.cfg
    workdir = Path(tempfile.mkdtemp(prefix="positioner-run-"))
    log_dir = log_dir or workdir
    try:
        inner, config_file, router = _prepare(plan, workdir, time.time_ns())
    except BaseException as e:
        shutil.rmtree(workdir, ignore_errors=True)
        if isinstance(e, BusError):
            raise LaunchError(str(e)) from None
        raise
    wall0 = time.monotonic()
    problems: list[str] = []
    hearing = Hearing(on_event)
    procs: dict[str, NodeProcess] = {}
    bus = None
    started = False
    try:
        try:
            bus = ZenohBus(cfg.run.rig, connect=[inner],
                           config_overrides=plan.creds.overrides() if plan.creds else None)
        except BusError as e:
            raise LaunchError(str(e)) from None
        own_signals()
        live = Liveliness(bus)
        evs = bus.subscribe(ch.EVENTS, capacity=4096, lossy=True)
        status_sub = bus.subscribe(ch.LOOP, capacity=1, lossy=True)
        token = bus.token("launcher")
        watch = RouterWatch(bus, plan.endpoint)
        procs = _spawn(config_file, log_dir)
        wait_started(procs, live)
        started = True
        _supervise(procs, bus, hearing, evs, status_sub, watch, progress,
                   plan.schedule.simulated_s)
        token.close()
    except KeyboardInterrupt:
        problems.append("interrupted (Ctrl-C): stopped every node")
    except _Unfinished as e:
        problems += e.problems
    except LaunchError as e:
        problems.append(str(e))
        # let the source's watchdog act and the logger record it before stopping them
        time.sleep(0.5)
    finally:
        stop_all(procs)
        if bus is not None:
            bus.close()
        if router is not None:
            stop_router(router)
    wall = time.monotonic() - wall0
    path = plan.path
    if not started:  # nothing ran: leave nothing behind
        for f in (path, Path(f"{path}.part")):
            f.unlink(missing_ok=True)
    final = path if path.exists() else Path(f"{path}.part")
    ok = not problems and path.exists()
    from positioner.analysis.report import load_report

    report = load_report(workdir / REPORT_FILE, path) if ok else None
    (workdir / REPORT_FILE).unlink(missing_ok=True)
    if log_dir == workdir:
        problems = keep_logs(workdir, path, problems, keep=not ok)
    else:  # the logs are where the caller asked; the scratch holds the metadata and socket
        shutil.rmtree(workdir, ignore_errors=True)
    return LaunchResult(final, ok, plan.schedule.simulated_s, wall, problems, hearing.warnings,
                        hearing.loop, calibrations=hearing.calibrations, report=report)


def _stopped(line: str) -> str | None:
    """Why the source stopped before the end of the run, from its last line (None: it did
    not)."""
    try:
        result = json.loads(line).get("loop")
    except (ValueError, AttributeError):
        return None
    return str(result["stopped"]) if isinstance(result, dict) and "stopped" in result \
        else None


