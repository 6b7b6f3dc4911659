"""The launcher: a Zenoh router in this process, every node its own OS process, one run.

It starts the router (loopback unless ``--listen`` says otherwise) or connects to an
existing one (``--connect``), spawns calibrator, logger, controller and source as fresh
interpreters, waits until each has declared its liveliness token, lets the run go, and
watches the processes. On success it waits for the logger to finalise the MCAP. On a node
crash or Ctrl-C it stops every process it started (SIGTERM, then SIGKILL after a grace
period) and reports what happened; the logger gets its SIGTERM last so it closes the file.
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
from .realtime import OTHER_CPU
from .runner import RunSpec, run_metadata
from .schedule import Schedule
from .security import RouterConfig

START_TIMEOUT_S = 30.0
REALTIME_TILT_GAIN = 0.3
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


@dataclass(frozen=True)
class LaunchOptions:
    spec: RunSpec
    mode: str = "lockstep"
    listen: str | None = None
    connect: str | None = None
    # users, roles and TLS of the router this run starts (with ``listen``); with users, the
    # nodes (and the launcher) log in as its first node user, also through ``connect``
    router_config: RouterConfig | None = None
    calibration: Path | None = None
    watchdog_ms: float = 20.0
    # realtime: source and controller on the loop CPU under SCHED_FIFO (they set that up
    # themselves), the router (this process), logger and calibrator on the other
    pin: bool = True
    # None: 1 (the paper's eqs. 15-16) in lockstep, REALTIME_TILT_GAIN in realtime, where the
    # sample-to-command latency is several times the modelled 0.2 ms (see ControllerConfig)
    tilt_gain: float | None = None
    log_dir: Path | None = None
    records_dir: Path | None = None  # where the calibrator writes the records it fits ...
    record_out: Path | None = None  # ... or this one file
    # the loop over a direct link between source and controller (a unix socket: both run on
    # this host), not through the router
    direct: bool = True


def _node_cmd(name: str, endpoint: str, rig: str, extra: list[str]) -> list[str]:
    return [sys.executable, "-m", "positioner.cli.main", "node", name, "--connect", endpoint,
            "--rig", rig, "--parent", "launcher", *extra]


def launch(opt: LaunchOptions, progress: Callable[[float, float], None] | None = None,
           on_event: Callable[[dict[str, Any]], None] | None = None,
           status: Callable[[str], None] | None = None) -> LaunchResult:
    from . import warm
    from .zenoh_bus import BusError, ZenohBus, free_port, start_router, tune_process

    if not warm.warmed():  # the first run after an install: compile once, not in every node
        if status is not None:
            status("compiling the 1 kHz kernels (first run after an install, about a minute)")
        warm.warm()
    tune_process()
    spec = opt.spec
    tilt_gain = opt.tilt_gain if opt.tilt_gain is not None else (
        REALTIME_TILT_GAIN if opt.mode == "realtime" else 1.0)
    name, exps = spec.experiments()
    schedule = Schedule(exps, int(round(NOMINAL.sample_period_s * 1e9)))
    calibration = load_record(opt.calibration, spec.rig) if opt.calibration else \
        datasheet_record(spec.rig, NOMINAL)
    path = spec.output_path(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    if opt.pin and opt.mode == "realtime" and hasattr(os, "sched_setaffinity"):
        try:  # before the router starts: its threads inherit the CPU, and so do the nodes
            os.sched_setaffinity(0, {OTHER_CPU})
        except OSError:
            pass
    router = None
    rcfg = opt.router_config
    login = rcfg.node_user() if rcfg is not None else None
    creds = login.credentials() if login is not None else None
    auth = (["--user", login.name, "--password-file", str(login.password_file)]
            if login is not None else [])
    if opt.connect:
        endpoint = opt.connect
    else:
        endpoint = opt.listen or (rcfg.listen[0] if rcfg is not None and rcfg.source else
                                  f"tcp/127.0.0.1:{free_port()}")
        try:
            router = start_router([endpoint], config=rcfg)
        except BusError as e:
            raise LaunchError(str(e)) from None
    procs: dict[str, NodeProcess] = {}
    workdir = Path(tempfile.mkdtemp(prefix="positioner-run-"))
    log_dir = opt.log_dir or workdir
    start_ns = time.time_ns()
    nodes = ["calibrator", "logger", "controller", "source"]
    meta = run_metadata(spec, name, exps, calibration, nodes, start_ns)
    meta["config"]["mode"] = opt.mode
    meta_file = workdir / "metadata.json"
    meta_file.write_text(json.dumps(meta))
    common = ["--experiment", spec.target] + (
        ["--duration", str(spec.duration_s)] if spec.duration_s is not None else []) + (
        ["--calibrate-first"] if spec.calibrate_first else [])
    cal = ["--calibration", str(opt.calibration)] if opt.calibration else []
    fit_to = (["--out", str(opt.record_out)] if opt.record_out else []) + (
        ["--records-dir", str(opt.records_dir)] if opt.records_dir else [])
    loop = ["--loop", f"unixsock-stream/{workdir / 'loop.sock'}"] if opt.direct else []
    argv = {
        "calibrator": cal + fit_to + ["--recording", str(path),
                                      "--stage-seed", str(spec.stage_seed)],
        "logger": ["--out", str(path), "--epoch-ns", str(start_ns), "--metadata", str(meta_file)],
        "controller": common + ["--decoder", spec.decoder, "--tilt-gain", str(tilt_gain),
                                "--mode", opt.mode] + cal + loop,
        "source": common + ["--seed", str(spec.seed), "--stage-seed", str(spec.stage_seed),
                            "--truth", "on" if spec.truth else "off",
                            "--mode", opt.mode, "--watchdog-ms", str(opt.watchdog_ms),
                            "--wait-for", "calibrator,logger,controller", *loop],
    }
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
            p = subprocess.Popen(_node_cmd(node, endpoint, spec.rig, argv[node] + auth),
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
    if opt.log_dir is None:
        problems = _keep_logs(workdir, path, problems, keep=not ok)
    else:  # the logs are where the caller asked; the scratch holds the metadata and socket
        shutil.rmtree(workdir, ignore_errors=True)
    return LaunchResult(final, ok, schedule.simulated_s, wall, problems, loop,
                        calibrations=calibrations)


def _keep_logs(workdir: Path, path: Path, problems: list[str], keep: bool) -> list[str]:
    """The run's scratch directory (node logs, metadata, the loop's socket) goes when the run
    went well; after a failure the node logs move beside the recording, where one looks, and
    the first problem names them."""
    try:
        if keep and any(workdir.glob("*.log")):
            logs = path.with_name(path.name.removesuffix(".mcap") + ".logs")
            shutil.rmtree(logs, ignore_errors=True)
            logs.mkdir(parents=True)
            for f in workdir.glob("*.log"):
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
