"""The whole pipeline as real processes over loopback Zenoh (issue #3).

Runs go through :func:`positioner.launch.launcher.launch` (the router in this process, every
node its own interpreter) or through the real ``positioner`` console script; a few tests start
``positioner node`` processes themselves around a router of their own. Every endpoint is a
free loopback port; ``conftest.no_leftovers`` fails a test that leaves a process behind.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    CliResult,
    assert_one_line_error,
    launch_on_loopback,
    run_cli,
    tagged,
    tagged_processes,
)

from positioner.bus.protocol import LIVELINESS_PUT
from positioner.bus.router import start_router
from positioner.bus.zenoh_config import free_port
from positioner.bus.zenoh_session import ZenohBus
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.datasets.codec import codec, decode_json, stamp_seq
from positioner.datasets.reader import Recording
from positioner.launch import launcher as launcher_mod
from positioner.launch.inprocess import run_in_process
from positioner.launch.launcher import LaunchResult
from positioner.run.config import RunSpec
from positioner.run.sections import PUBLISH_BATCH

pytestmark = pytest.mark.slow

RIG = "sim0"
KHZ = (ch.HALL, ch.LASER, ch.TRUTH, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH, ch.CURRENTS)
LOOP_FIELDS = ("stamp_ns", "seq", "samples", "misses", "latency_p50_ns", "latency_p99_ns",
               "latency_max_ns")


def topic(channel: ch.Channel) -> str:
    return ch.key(RIG, channel)


def lockstep(tmp: Path, target: str, duration: float, seed: int = 0,
             name: str = "run", link: str = "unix") -> LaunchResult:
    """A lockstep launch over Zenoh on a free loopback port, the loop on ``link``; asserts the
    MCAP was finalised."""
    spec = RunSpec(target, seed=seed, duration_s=duration, out=tmp / f"{name}.mcap",
                   mode="lockstep")
    return finalised(launch_on_loopback(spec, tmp, link), tmp / f"{name}.mcap")


def finalised(res: LaunchResult, path: Path) -> LaunchResult:
    """``res`` had no problems and its MCAP at ``path`` was finalised."""
    assert not res.problems, f"launch problems: {res.problems}"
    assert res.path == path and res.path.exists(), res.path
    assert not Path(f"{res.path}.part").exists()
    return res


def require_no_misses(*runs: LaunchResult) -> None:
    """Lockstep is deterministic only while no sample times out (lockstep timeout in
    nodes.LOCKSTEP_TIMEOUT_MS: 50 ms until 765788e, 500 ms since); with 50 ms a stalled controller
    on this shared 2-core machine cost a miss about one run in four. Should one still happen,
    the run cannot be compared: xfail it rather than report a false difference."""
    missed = [r.loop.get("misses") for r in runs]
    if any(m != 0 for m in missed):
        pytest.xfail(f"lockstep deadline misses {missed}: the run is not deterministic "
                     "(see test_lockstep_is_deterministic_with_a_stalled_controller)")


def payloads(path: Path, channel: ch.Channel) -> list[bytes]:
    with Recording(path) as r:
        return [data for _, _, data in r.messages([topic(channel)])]


def event_list(r: Recording) -> list[dict]:
    return r.json(topic(ch.EVENTS))


# --------------------------------------------------------------------------- a full run


def test_full_lockstep_run(clean_hold: tuple[LaunchResult, Path]) -> None:
    res = finalised(*clean_hold)  # conftest: a lockstep hold of 1 s, seed 0
    with Recording(res.path) as r:
        assert not r.truncated
        counts = r.counts()
        for c in KHZ:
            assert counts.get(topic(c)) == 1000, (c.suffix, counts.get(topic(c)))
            seq = r.read(topic(c))["seq"].astype(np.int64)
            assert (np.diff(seq) == 1).all() and seq[0] == 0, f"{c.suffix}: seq gap"
        md = r.metadata()
        run = md["run"]
        for k in ("experiment", "package_version", "host", "start_time", "nodes"):
            assert run.get(k), f"run metadata lacks {k}: {run}"
        assert run["experiment"] == "hold"
        assert set(json.loads(run["nodes"])) == {"calibrator", "logger", "controller", "source"}
        assert md["config"]["seed"] == "0" and md["config"]["mode"] == "lockstep"
        assert md["config"]["loop_link"] == "unix"  # issue 16: the default link, recorded
        assert md["config"]["publish_batch"] == str(PUBLISH_BATCH["lockstep"])  # batch
        assert json.loads(md["calibration"]["record"])
        stats = {t: json.loads(s) for t, s in md["logger_stats"].items()}
        for c in KHZ:
            assert stats[topic(c)]["count"] == 1000
            assert stats[topic(c)]["gaps"] == 0 and stats[topic(c)]["missing"] == 0
        loop = r.read(topic(ch.LOOP))
        assert 9 <= len(loop["seq"]) <= 11, len(loop["seq"])
        for f in LOOP_FIELDS:
            assert f in loop, f
        assert (np.diff(loop["stamp_ns"]) == 100_000_000).all()  # 10 Hz on the source clock
        assert loop["samples"][-1] == 1000
        types = [e["type"] for e in event_list(r)]
        for t in (events.Kind.EXPERIMENT_START, events.Kind.EXPERIMENT_END, events.Kind.RUN_END):
            assert t in types, types
        assert types.index(events.Kind.EXPERIMENT_START) < types.index(events.Kind.EXPERIMENT_END) \
            < types.index(events.Kind.RUN_END)
    assert res.loop.get("samples") == 1000


# The controller stalls 80 ms on its first sample, as a cold or descheduled process does on a
# loaded machine (seen in about one run in four here: one miss in the first 100 ms). The same
# run lets the source's process linger after its node exits (test_launcher_accepts_...):
# one launch for both, the stall at the run's start, the linger after its end.
_STALL_CONTROLLER = textwrap.dedent("""
    import sys
    argv = getattr(sys, "orig_argv", [])
    if "node" in argv and "controller" in argv:
        import time
        from positioner.nodes import controller_logic as control_node
        real = control_node.ControllerLogic.on_sensor
        state = {"stalled": False}
        def on_sensor(self, *a, **k):
            if not state["stalled"]:
                state["stalled"] = True
                time.sleep(0.08)
            return real(self, *a, **k)
        control_node.ControllerLogic.on_sensor = on_sensor
""")


def _lingering_source(real: Callable[[str, Path], list[str]]
                      ) -> Callable[[str, Path], list[str]]:
    """The launcher's node command, the source's process lingering 1 s after its node."""
    def cmd(name: str, config: Path) -> list[str]:
        if name != "source":
            return real(name, config)
        return ["/bin/sh", "-c", '"$@"; rc=$?; sleep 1; exit $rc', "sh", *real(name, config)]
    return cmd


@pytest.fixture(scope="module")
def stalled_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[LaunchResult, Path]:
    """A lockstep ``hold`` of 0.3 s whose controller stalls on its first sample and whose
    source process lingers after its node has exited; the run and where it was asked to
    record."""
    tmp = tmp_path_factory.mktemp("stalled")
    site = tmp / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_STALL_CONTROLLER)
    with pytest.MonkeyPatch.context() as mp, tagged("the stalled run"):
        # inherited by the launcher's node processes (before what the path already holds)
        mp.setenv("PYTHONPATH", os.pathsep.join(filter(None, (str(site),
                                                              os.environ.get("PYTHONPATH")))))
        mp.setattr(launcher_mod, "_node_cmd", _lingering_source(launcher_mod._node_cmd))
        spec = RunSpec("hold", duration_s=0.3, out=tmp / "stalled.mcap", mode="lockstep")
        return launch_on_loopback(spec, tmp), tmp / "stalled.mcap"


def test_lockstep_is_deterministic_with_a_stalled_controller(
        stalled_run: tuple[LaunchResult, Path], tmp_path: Path) -> None:
    """A controller that stalls once (80 ms) must not cost a lockstep miss: the source waits
    for the command (was a strict xfail while the lockstep timeout was 50 ms; fixed in
    765788e, timeout 500 ms)."""
    z = finalised(*stalled_run)
    ip = run_in_process(RunSpec("hold", duration_s=0.3, out=tmp_path / "inproc.mcap"))
    assert z.loop.get("misses") == 0, f"lockstep run had misses: {z.loop}"
    assert payloads(z.path, ch.HALL) == payloads(ip.path, ch.HALL)


# ----------------------------------------------------------------------- determinism


def test_lockstep_is_deterministic(clean_hold: tuple[LaunchResult, Path],
                                   tmp_path: Path) -> None:
    """DESIGN.md section 4: "the same seed and config give byte-identical message payloads".
    A Zenoh run (the shared 1 s hold, seed 0, the loop on the unix link) equals the
    in-process run of its seed (so any two Zenoh runs of one seed equal each other), and
    another seed gives other payloads. The zenoh link: the next test."""
    a = finalised(*clean_hold)
    require_no_misses(a)
    b = run_in_process(RunSpec("hold", seed=0, duration_s=1.0, out=tmp_path / "b.mcap"))
    c = run_in_process(RunSpec("hold", seed=1, duration_s=1.0, out=tmp_path / "c.mcap"))
    for channel in (ch.HALL, ch.CURRENTS):
        pa, pb, pc = (payloads(x.path, channel) for x in (a, b, c))
        assert len(pa) == 1000
        assert pa == pb, f"{channel.suffix}: same seed, different payloads"
        assert pa != pc, f"{channel.suffix}: different seeds, same payloads"


def test_zenoh_lockstep_matches_in_process(tmp_path: Path) -> None:
    """A step over the zenoh loop link (issue 16: determinism over both links) gives the
    in-process run's payloads and step figures."""
    from positioner.analysis.paper import paper_table

    z = lockstep(tmp_path, "step-x", 1.7, name="zenoh", link="zenoh")
    with Recording(z.path) as r:
        assert r.metadata()["config"]["loop_link"] == "zenoh"
    spec = RunSpec("step-x", duration_s=1.7, out=tmp_path / "inproc.mcap")
    ip = run_in_process(spec)
    require_no_misses(z)
    for channel in (ch.HALL, ch.ESTIMATE, ch.CURRENTS):
        pz, pi = payloads(z.path, channel), payloads(ip.path, channel)
        assert len(pz) == len(pi) == 1700, (channel.suffix, len(pz), len(pi))
        assert pz == pi, f"{channel.suffix}: Zenoh lockstep and in-process differ"

    def steps(path: Path) -> list[tuple]:
        return [(r.figure, r.quantity, r.measured) for r in paper_table(path).rows
                if r.figure.startswith("step")]

    sz, si = steps(z.path), steps(ip.path)
    assert sz, "no step rows in the paper table"
    assert sz == si


# ------------------------------------------------------------------------- kill -9
# The launched runs' faults (kill -9 of each node, SIGSTOP, the router, a full disk, a stalled
# subscriber, the calibrator during a scan) are in test_faults_zenoh.py; here the nodes are
# started by hand.


def _node(name: str, endpoint: str, *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "positioner.cli.main", "node", name,
                             "--connect", endpoint, "--rig", RIG, *args],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)


def _wait_tokens(bus: ZenohBus, names: set[str], procs: dict[str, subprocess.Popen[bytes]],
                 timeout: float = 25.0) -> None:
    watch = bus.watch_nodes()
    seen: set[str] = set()
    deadline = time.monotonic() + timeout
    while not names <= seen:
        for n, p in procs.items():
            assert p.poll() is None, f"node {n} exited: {p.communicate()[0]!r}"
        assert time.monotonic() < deadline, f"nodes {names - seen} did not come up"
        m = watch.recv(timeout=0.1)
        if m is not None and m.encoding == LIVELINESS_PUT:
            seen.add(m.key.rsplit("/", 1)[-1])
    watch.close()


def _stop(procs: dict[str, subprocess.Popen[bytes]], order: list[str]) -> None:
    for n in order:
        p = procs.get(n)
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_kill_controller_source_watchdog(tmp_path: Path, endpoint: str) -> None:
    """Nodes started by the test, no launcher: kill -9 the controller mid-run and the source's
    watchdog puts the stage in safe state within 50 ms of source time of the last command."""
    out = tmp_path / "watchdog.mcap"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    with start_router([endpoint]), ZenohBus(RIG, connect=[endpoint]) as bus:
        evs = bus.subscribe(ch.EVENTS, capacity=1024)
        hall = bus.subscribe(ch.HALL, capacity=8, lossy=True)
        try:
            procs["logger"] = _node("logger", endpoint, "--out", str(out))
            procs["calibrator"] = _node("calibrator", endpoint)
            procs["controller"] = _node("controller", endpoint, "--experiment", "hold",
                                        "--duration", "20")
            _wait_tokens(bus, {"logger", "calibrator", "controller"}, procs)
            procs["source"] = _node("source", endpoint, "--experiment", "hold", "--duration",
                                    "20", "--wait-for", "logger,calibrator,controller")
            deadline = time.monotonic() + 25
            seq = -1
            while seq < 300:  # mid-run: 0.3 s of source time
                assert time.monotonic() < deadline, "the source did not get going"
                m = hall.recv(timeout=0.2)
                if m is not None:
                    seq = stamp_seq(m.payload)[1]
            procs["controller"].kill()
            procs["controller"].wait(5)
            safe = None
            deadline = time.monotonic() + 15
            while safe is None and time.monotonic() < deadline:
                m = evs.recv(timeout=0.2)
                if m is not None and decode_json(m.payload).get("type") == events.Kind.SAFE_STATE:
                    safe = decode_json(m.payload)
            assert safe is not None, "the source never entered safe state"
        finally:
            _stop(procs, ["source", "controller", "calibrator", "logger"])
    with Recording(out) as r:
        last_cmd = int(r.read(topic(ch.CURRENTS))["stamp_ns"][-1])
        rec = [e for e in event_list(r) if e["type"] == events.Kind.SAFE_STATE]
    assert rec, "safe_state event not in the MCAP"
    assert 0 < rec[-1]["stamp_ns"] - last_cmd <= 50_000_000, (rec[-1], last_cmd)


# ------------------------------------------------------------------ logger gap counting


@pytest.mark.no_kernels
def test_logger_counts_gaps(tmp_path: Path, endpoint: str) -> None:
    out = tmp_path / "gaps.mcap"
    skipped = {10, 11, 50, 97}
    pack = codec("HallSample").pack
    with start_router([endpoint]), ZenohBus(RIG, connect=[endpoint]) as bus:
        logger = _node("logger", endpoint, "--out", str(out))
        try:
            _wait_tokens(bus, {"logger"}, {"logger": logger})
            time.sleep(0.3)  # the logger's subscriber is declared before its token
            pub = bus.publisher(ch.HALL)
            for k in range(100):
                if k not in skipped:
                    pub.put(pack(k * 1_000_000, k, [0.1] * 6))
            bus.put(ch.EVENTS, events.event(100_000_000, "test", events.Kind.RUN_END, {}))
            stdout, _ = logger.communicate(timeout=20)
        finally:
            if logger.poll() is None:
                logger.kill()
                logger.wait()
    assert logger.returncode == 0, stdout
    with Recording(out) as r:
        stats = json.loads(r.metadata()["logger_stats"][topic(ch.HALL)])
        seq = r.read(topic(ch.HALL))["seq"]
    assert stats["count"] == 100 - len(skipped)
    assert stats["gaps"] == 3 and stats["missing"] == 4, stats
    assert set(range(100)) - set(seq.tolist()) == skipped
    printed = json.loads(stdout.decode().strip().splitlines()[-1])["logger"]
    assert printed[topic(ch.HALL)]["gaps"] == 3


# ---------------------------------------------------------------------- CLI errors

# A node that fails to start: a sitecustomize on PYTHONPATH (inherited by the launcher's node
# processes) makes the controller node exit at interpreter start, before it joins the bus.
_BREAK_CONTROLLER = textwrap.dedent("""
    import os, sys
    argv = getattr(sys, "orig_argv", [])
    if "node" in argv and "controller" in argv:
        print("injected start failure", flush=True)
        os._exit(3)
""")

def _cli_error(kind: str, tmp: Path) -> CliResult:
    """``positioner run hold`` made to fail: ``connect`` to a port nobody listens on,
    ``listen`` on a port this test holds, or ``node``: the controller fails to start."""
    args = ["run", "hold", "--duration", "1", "--out", str(tmp / "x.mcap")]
    env = None
    if kind == "connect":
        return run_cli([*args, "--connect", f"tcp/127.0.0.1:{free_port()}"], timeout=30)
    if kind == "listen":
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            s.listen()
            port = s.getsockname()[1]
            return run_cli([*args, "--listen", f"tcp/127.0.0.1:{port}"], timeout=30)
    site = tmp / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_BREAK_CONTROLLER)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, (
        str(site), os.environ.get("PYTHONPATH")))))
    return run_cli([*args, "--listen", f"tcp/127.0.0.1:{free_port()}"], timeout=40, env=env)


_NEEDLES = {"connect": ("cannot open zenoh client session", "Unable to connect"),
            "listen": ("cannot open zenoh router",),
            "node": ("node controller failed to start", "code 3", "injected start failure")}


@pytest.fixture(scope="module", params=["connect", "listen", "node"])
def cli_error(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
              ) -> tuple[str, CliResult, Path]:
    """Each failed run once (the kind, what the CLI said, its directory), for both tests."""
    kind: str = request.param
    tmp = tmp_path_factory.mktemp(f"cli-{kind}")
    with tagged(f"the failed run ({kind})"):  # nothing left running
        return kind, _cli_error(kind, tmp), tmp


def test_cli_run_errors(cli_error: tuple[str, CliResult, Path]) -> None:
    """Exit non-zero, quickly, with an error naming the cause; nothing written, nothing left
    running (conftest.tagged). The one-line form is checked separately below."""
    kind, res, tmp = cli_error
    assert res.returncode != 0
    text = " ".join(" ".join(ln.split()) for ln in res.error_lines())
    assert text.startswith("positioner: error: "), res.stderr
    for n in _NEEDLES[kind]:
        assert n in text, f"{n!r} not in {text!r}"
    assert res.wall_s < (10 if kind != "node" else 30), res.wall_s
    assert not (tmp / "x.mcap").exists()


def test_cli_run_errors_are_one_line(cli_error: tuple[str, CliResult, Path]) -> None:
    kind, res, _ = cli_error
    assert_one_line_error(res, *_NEEDLES[kind])


# ------------------------------------------------------------- launcher finishing race


def test_launcher_accepts_nodes_finishing_before_the_source(
        stalled_run: tuple[LaunchResult, Path]) -> None:
    """The controller and the logger end by themselves on run_end; the source process may
    take a moment longer to exit (closing its session is bounded at 5 s). A run whose nodes
    all exit 0 must be a success whatever the order of their exits.

    Found as an intermittent failure of ``positioner run step-x --duration 1`` (about one run
    in six): "node controller exited with code 0: {"controller": {"commands": 1000, ...}}".
    Made deterministic here by letting the source's process linger 1 s after its node exits
    (``stalled_run``, whose controller also stalls at the start).
    """
    res, _ = stalled_run
    assert res.ok, res.problems


# ------------------------------------------------------------------ the leftover check


@pytest.mark.no_kernels
def test_leftover_detection_sees_tagged_children(no_leftovers: str) -> None:
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        deadline = time.monotonic() + 5
        while p.pid not in tagged_processes(no_leftovers):
            assert time.monotonic() < deadline, "a tagged child is not seen"
            time.sleep(0.05)
    finally:
        p.kill()
        p.wait()
    assert p.pid not in tagged_processes(no_leftovers)
