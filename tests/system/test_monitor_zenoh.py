"""``positioner monitor`` on a live run over loopback Zenoh: the dashboard, and the Rerun file
it writes when there is no screen (issue 9: "the Rerun file is real"); the same run then ends
by Ctrl-C, which the launcher turns into stopping every node (issue 3). One launch for both:
each costs seconds of node start-up."""

from __future__ import annotations

import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    POSITIONER,
    assert_one_line_error,
    find_node,
    run_cli,
    start_run,
    tagged,
    tagged_processes,
    wait_for_data,
)

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording

pytestmark = pytest.mark.slow


@dataclass
class Watched:
    """A ``hold`` run watched by ``positioner monitor`` for 4 s, then interrupted (SIGINT)."""

    monitor: subprocess.CompletedProcess[str]
    rrd: Path
    out: Path  # the run's recording
    returncode: int  # the run's
    stderr: str  # the run's
    left: dict[int, str]  # its processes still running 10 s after it exited


@pytest.fixture(scope="module")
def watched(tmp_path_factory: pytest.TempPathFactory) -> Watched:
    tmp = tmp_path_factory.mktemp("watched")
    rrd = tmp / "live.rrd"
    with tagged("the watched run") as tag:
        # long enough never to end by itself: a monitor's start-up and its Rerun file take
        # seconds, and the run must still be going when the Ctrl-C comes
        run, out = start_run(tmp, "watched", duration=300)
        try:
            find_node(tag, "source")
            wait_for_data(out, run, 0.5)  # samples are being recorded: the run has started
            ep = next(a for a in run.args if str(a).startswith("tcp/"))  # type: ignore[union-attr]
            mon = subprocess.run([POSITIONER, "monitor", "--connect", ep, "--rerun-save",
                                  str(rrd), "--seconds", "4", "--rate", "5"],
                                 capture_output=True, text=True, timeout=60,
                                 stdin=subprocess.DEVNULL, check=False)
            run.send_signal(signal.SIGINT)
            _, err = run.communicate(timeout=30)
        finally:
            if run.poll() is None:
                run.kill()
                run.wait()
        deadline = time.monotonic() + 10
        while tagged_processes(tag) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = tagged_processes(tag)
    return Watched(mon, rrd, out, run.returncode, err, left)


def test_monitor_writes_a_rerun_file_of_the_live_run(watched: Watched) -> None:
    """The monitor follows a lockstep run for a few seconds, renders its dashboard, and writes
    an ``.rrd`` that the rerun-sdk's own reader loads: time series of the pose, the setpoint
    and the error, the platen's box over the magnet matrix, the run's events."""
    from rerun.chunk import RrdReader

    mon, rrd = watched.monitor, watched.rrd
    assert mon.returncode == 0, mon.stderr
    assert "pose from truth/pose" in mon.stdout and "nodes: calibrator" in mon.stdout
    assert rrd.is_file() and not Path(f"{rrd}.part").exists()
    rows: dict[str, int] = {}
    times: dict[str, list[np.ndarray]] = {}
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + batch.num_rows
        if "time" in batch.schema.names:
            times.setdefault(chunk.entity_path, []).append(
                batch.column("time").to_numpy().astype("int64"))
    for ent in ("/truth/x", "/setpoint/x", "/error/x", "/estimate/psi", "/world/platen",
                "/world/magnet_matrix"):
        assert rows.get(ent, 0) > 0, f"{ent} missing from the .rrd: {sorted(rows)}"
    t = np.concatenate(times["/truth/x"])
    # seconds of 1 kHz samples (the ring keeps the newest; the monitor sends what it saw)
    assert t.max() - t.min() > 1e9 and len(t) > 500


def test_ctrl_c_stops_every_node(watched: Watched) -> None:
    """Issue 3: the launcher stops every process it started, also on Ctrl-C (zenoh's runtime
    takes SIGINT at the OS level; the launcher takes it back)."""
    assert watched.returncode != 0
    lines = [ln for ln in watched.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("positioner: error: interrupted"), \
        watched.stderr
    assert not watched.left
    with Recording(watched.out) as rec:  # the logger was stopped last and closed the file
        assert not rec.truncated
        assert rec.counts()[ch.key("sim0", ch.HALL)] > 100


@pytest.mark.no_kernels
def test_monitor_without_a_router_is_one_line(tmp_path: Path) -> None:
    from positioner.bus.zenoh_config import free_port
    t0 = time.monotonic()
    res = run_cli(["monitor", "--connect", f"tcp/127.0.0.1:{free_port()}", "--once", "--json"])
    assert_one_line_error(res, "no router there")
    assert time.monotonic() - t0 < 20
