"""Shared fixtures of the system tests: real processes over loopback Zenoh.

Every test runs with a unique ``POSITIONER_SYSTEST_TAG`` in its environment. Child processes
(the CLI, the launcher's node processes, nodes a test starts itself) inherit it, so after the
test every process still carrying the tag is a leftover, even one that was orphaned when its
parent was killed -- and processes of other people's runs on this shared machine are never
touched. The autouse ``no_leftovers`` fixture waits up to 5 s for tagged processes to go,
kills what is left (by pid) and fails the test.

On a checkout whose kernels are not compiled yet (a fresh clone, as in CI: about 40-90 s on this
2-core VM), ``pytest_configure`` starts the warm-up as soon as these fixtures load, so it
compiles while the rest of the suite is collected and the tests marked ``no_kernels`` run, then
the unit tests that need no kernel (``KERNEL_FREE``); every other system test waits for it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from positioner.bus.zenoh_config import free_port

if TYPE_CHECKING:
    from positioner.calibration.record import CalibrationRecord
    from positioner.launch.launcher import LaunchResult
    from positioner.run.config import RunSpec

TAG_VAR = "POSITIONER_SYSTEST_TAG"
REPO = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent
POSITIONER = str(VENV_BIN / "positioner")
LEFTOVER_WAIT_S = 5.0


_WARMING: list[threading.Thread] = []  # the kernels' warm-up, if pytest_configure started it


def pytest_configure(config: pytest.Config) -> None:
    """The warm-up in the background, for a run of the whole suite (system tests first) or of
    system tests only, without -m or -k (which may leave no system test): nothing in this
    process calls a kernel before ``pytest_runtest_setup`` has waited for it, so the warm-up is
    the only process compiling."""
    from positioner.launch import warm

    here = Path(__file__).parent
    paths = [Path(str(a).split("::", 1)[0]).resolve() for a in config.args]
    system_only = all(p == here or here in p.parents for p in paths)
    whole = config.args_source == pytest.Config.ArgsSource.TESTPATHS
    if config.option.markexpr or config.option.keyword or config.option.collectonly \
            or not (whole or system_only):
        return
    if warm.warmed():
        return

    def compile_kernels() -> None:
        try:
            warm.ensure()
        except warm.WarmError:
            pass  # the first run's own warm-up says why, in one line

    _WARMING.append(threading.Thread(target=compile_kernels, daemon=True, name="warm-up"))
    _WARMING[0].start()


# Unit tests that call no compiled kernel and start no process that does (checked 2026-12-20:
# each folder run with an empty NUMBA_CACHE_DIR and a listener failing at numba's first compile;
# tests/unit/datasets/test_reference.py runs the reference script, which simulates, so it is
# not among them; nor is tests/unit/launch, whose cache test touches a compiled source's mtime,
# which the warm-up's cache must not see). A whole run of a fresh checkout runs them while the warm-up compiles, after
# the system tests marked ``no_kernels``, instead of waiting for it; a kernel one of them
# called would only compile a second time, in this process.
UNIT = REPO / "tests" / "unit"
KERNEL_FREE = tuple(UNIT / p for p in ("bus", "cli", "run", "study", "datasets",
                                       "test_layering.py"))
NEEDS_KERNELS = (UNIT / "datasets" / "test_reference.py",)


def _kernel_free_unit(item: pytest.Item) -> bool:
    path = Path(str(item.path))
    return path not in NEEDS_KERNELS and any(path == p or p in path.parents
                                             for p in KERNEL_FREE)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """While the warm-up compiles, the tests marked ``no_kernels`` (no process of theirs loads
    a kernel) run first, in their order, then the kernel-free unit tests; the others keep
    their order."""
    if _WARMING:
        first = [it for it in items if it.get_closest_marker("no_kernels")]
        unit = [it for it in items if _kernel_free_unit(it)]
        moved = {id(it) for it in first + unit}
        items[:] = first + unit + [it for it in items if id(it) not in moved]


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    """A system test that loads kernels starts (its fixtures too) once the warm-up above is
    done, when it runs; else the first run compiles them, as any first run does."""
    if item.get_closest_marker("no_kernels") is None:
        for t in _WARMING:
            t.join()


def tagged_processes(tag: str) -> dict[int, str]:
    """pid -> command line of every live process whose environment carries ``tag``."""
    me = os.getpid()
    want = f"{TAG_VAR}={tag}".encode()
    out: dict[int, str] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == me:
            continue
        pid = int(entry)
        try:
            with open(f"/proc/{pid}/environ", "rb") as f:
                env = f.read().split(b"\0")
            if want not in env:
                continue
            with open(f"/proc/{pid}/stat", "rb") as f:
                state = f.read().rsplit(b")", 1)[1].split()[0]
            if state in (b"Z", b"X"):  # exited, not yet reaped: not running
                continue
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:  # gone meanwhile, or not ours
            continue
        out[pid] = cmd
    return out


def find_node(tag: str, node: str, timeout: float = 20.0) -> int:
    """The pid of the tagged ``positioner ... node <node>`` process, waiting for it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for pid, cmd in tagged_processes(tag).items():
            if f" node {node} " in f" {cmd} " and "positioner" in cmd:
                return pid
        time.sleep(0.05)
    raise AssertionError(f"no {node} node process appeared within {timeout:g} s")


@pytest.fixture(scope="session", autouse=True)
def no_scratch_left(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Session-level: the runs, routers and loop links of the system tests leave no scratch
    file or directory behind (a failed run's node logs go beside its recording, under
    tmp_path). The processes get a temporary directory of this session's own (TMPDIR,
    inherited), so other people's runs on this machine never count."""
    tmp_path_factory.getbasetemp()  # pytest's own temporary directories stay where they are
    mine = Path(tempfile.mkdtemp(prefix="positioner-systest-"))
    old = os.environ.get("TMPDIR")
    os.environ["TMPDIR"] = str(mine)
    tempfile.tempdir = None  # re-read TMPDIR
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = old
        tempfile.tempdir = None
        left = sorted(p.name for p in mine.iterdir())
        shutil.rmtree(mine, ignore_errors=True)
    if left:
        pytest.fail(f"left behind in the temporary directory by the system tests (removed "
                    f"now): {', '.join(left)}")


def _reap(tag: str, what: str) -> None:
    """Fail ``what`` if processes carrying ``tag`` outlive it by ``LEFTOVER_WAIT_S`` (they are
    killed, by pid, first)."""
    deadline = time.monotonic() + LEFTOVER_WAIT_S
    left = tagged_processes(tag)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = tagged_processes(tag)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    if left:
        pytest.fail("processes left behind {:g} s after {} (killed now): {}".format(
            LEFTOVER_WAIT_S, what, "; ".join(f"{pid}: {cmd}" for pid, cmd in left.items())))


@pytest.fixture(autouse=True)
def no_leftovers(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    tag = uuid.uuid4().hex
    monkeypatch.setenv(TAG_VAR, tag)
    yield tag
    _reap(tag, "the test")


@contextlib.contextmanager
def tagged(what: str) -> Iterator[str]:
    """``no_leftovers`` for a run that several tests share (a module-scoped fixture, set up
    before any test's own tag): the processes started inside carry a tag of their own, and
    any still running ``LEFTOVER_WAIT_S`` after the block fails the fixture."""
    tag = uuid.uuid4().hex
    old = os.environ.get(TAG_VAR)
    os.environ[TAG_VAR] = tag
    try:
        yield tag
    finally:
        if old is None:
            os.environ.pop(TAG_VAR, None)
        else:
            os.environ[TAG_VAR] = old
    _reap(tag, what)


@pytest.fixture
def endpoint() -> str:
    """A loopback endpoint on a port free right now (never 7447)."""
    return f"tcp/127.0.0.1:{free_port()}"


@dataclass
class CliResult:
    returncode: int
    stdout: str
    stderr: str
    wall_s: float

    def error_lines(self) -> list[str]:
        return [ln for ln in self.stderr.splitlines() if ln.strip()]


def run_cli(args: list[str], timeout: float = 40.0, cwd: Path | None = None,
            env: dict[str, str] | None = None) -> CliResult:
    """``positioner ARGS`` through the real console script (environment inherited, so the
    processes it starts carry the test's tag)."""
    return finish_cli(start_cli(args, cwd, env), timeout)


def start_cli(args: list[str], cwd: Path | None = None, env: dict[str, str] | None = None
              ) -> subprocess.Popen[str]:
    """``run_cli`` started in the background, to run beside others; ``finish_cli`` ends it."""
    t0 = time.monotonic()
    p = subprocess.Popen([POSITIONER, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=cwd, env=env, stdin=subprocess.DEVNULL)
    _STARTED[p.pid] = t0
    return p


_STARTED: dict[int, float] = {}  # pid -> when start_cli started it


def finish_cli(p: subprocess.Popen[str], timeout: float = 40.0) -> CliResult:
    """What ``start_cli``'s process said, once it has exited (killed past ``timeout``, as
    ``subprocess.run`` does, and the timeout raised)."""
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        raise
    finally:
        t0 = _STARTED.pop(p.pid, None)
    return CliResult(p.returncode, out, err, time.monotonic() - (t0 or time.monotonic()))


def assert_one_line_error(res: CliResult, *needles: str) -> str:
    """stderr is exactly one non-empty line ``positioner: error: ...`` naming ``needles``."""
    assert res.returncode != 0, f"exit code 0; stderr: {res.stderr!r}"
    lines = res.error_lines()
    assert len(lines) == 1, f"expected one error line, got {len(lines)}: {res.stderr!r}"
    assert lines[0].startswith("positioner: error: "), lines[0]
    for n in needles:
        assert n in lines[0], f"{n!r} not in {lines[0]!r}"
    return lines[0]


def start_run(tmp: Path, name: str, *extra: str, duration: float = 20.0
              ) -> tuple[subprocess.Popen[str], Path]:
    """``positioner run hold --duration DURATION`` in the background, on a free loopback port."""
    out = tmp / f"{name}.mcap"
    p = subprocess.Popen([POSITIONER, "run", "hold", "--duration", f"{duration:g}", "--out",
                          str(out),
                          "--listen", f"tcp/127.0.0.1:{free_port()}", *extra],
                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    return p, out


def wait_for_data(out: Path, p: subprocess.Popen[str], seconds: float) -> None:
    """Until the logger has written its first chunk, then ``seconds`` more."""
    part = Path(f"{out}.part")
    deadline = time.monotonic() + 25
    while not (part.exists() and part.stat().st_size > 50_000):
        assert p.poll() is None, f"the run ended early: {p.communicate()}"
        assert time.monotonic() < deadline, "no data recorded within 25 s"
        time.sleep(0.05)
    time.sleep(seconds)


def launch_on_loopback(spec: RunSpec, log_dir: Path, link: str = "unix") -> LaunchResult:
    """``spec`` launched over Zenoh (``launch.launcher.launch``), its router on a free
    loopback port, the loop on ``link`` (issue 16: unix, the default, or zenoh)."""
    from positioner.launch.launcher import launch
    from positioner.run.config import NetworkSettings, RunConfig

    cfg = RunConfig(spec, network=NetworkSettings(listen=f"tcp/127.0.0.1:{free_port()}",
                                                  loop_link=link))
    return launch(cfg, log_dir=log_dir)


@pytest.fixture(scope="session")
def clean_hold(tmp_path_factory: pytest.TempPathFactory) -> tuple[LaunchResult, Path]:
    """One clean lockstep ``hold`` of 1 s over Zenoh (the loop on the default unix link), seed
    0, and where it was asked to record:
    the full run's recording (test_pipeline), the Zenoh side of the determinism check and of
    the message accounting (test_faults_zenoh). Each launch costs seconds of node start-up."""
    from positioner.run.config import RunSpec

    tmp = tmp_path_factory.mktemp("clean-hold")
    out = tmp / "run.mcap"
    with tagged("the shared hold run"):
        return launch_on_loopback(RunSpec("hold", seed=0, duration_s=1.0, out=out,
                                          mode="lockstep"), tmp), out


@pytest.fixture(scope="session")
def fitted_record(tmp_path_factory: pytest.TempPathFactory) -> CalibrationRecord:
    """The calibration of the simulated rig (stage seed 0) from the shipped scan, fitted
    in-process: the paper's rig was calibrated before its experiments (DESIGN.md section 6)."""
    from positioner.calibration.record import load_record
    from positioner.launch.inprocess import run_in_process
    from positioner.run.config import RunSpec

    tmp = tmp_path_factory.mktemp("calibration")
    out = tmp / "sim0-fitted.toml"
    run_in_process(RunSpec("calibration-scan", seed=3, out=tmp / "scan.mcap"), record_out=out)
    return load_record(out, "sim0")
