"""``positioner router`` and a run that connects to it (nodes on other machines use the same
path): real processes over loopback Zenoh."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import POSITIONER, assert_one_line_error, run_cli

from positioner.bus.zenoh_config import free_port
from positioner.datasets.reader import Recording

pytestmark = pytest.mark.slow


def test_run_connects_to_a_separate_router(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([POSITIONER, "router", "--listen", ep], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL)
    try:
        assert router.stdout is not None
        line = router.stdout.readline()
        assert "listening on" in line and ep in line
        out = tmp_path / "r.mcap"
        res = run_cli(["run", "hold", "--duration", "0.5", "--connect", ep, "--out", str(out)],
                      timeout=60)
        assert res.returncode == 0, res.stderr
        with Recording(out) as rec:
            assert rec.counts()["positioner/sim0/command/currents"] == 500
        assert router.poll() is None  # the run leaves the router it did not start running
    finally:
        router.terminate()
        assert router.wait(10) == 0


def test_router_refuses_to_listen_beyond_loopback_without_credentials() -> None:
    # DESIGN.md section 8: listening beyond loopback needs credentials
    t0 = time.monotonic()
    res = run_cli(["router", "--listen", f"tcp/0.0.0.0:{free_port()}"], timeout=30)
    assert_one_line_error(res, "beyond loopback")
    assert time.monotonic() - t0 < 20


def test_ctrl_c_stops_every_node(tmp_path: Path, no_leftovers: str) -> None:
    """Issue 3: the launcher stops every process it started, also on Ctrl-C (zenoh's runtime
    takes SIGINT at the OS level; the launcher takes it back)."""
    from conftest import find_node, start_run, tagged_processes, wait_for_data

    from positioner.datasets import channels as ch

    p, out = start_run(tmp_path, "c")
    try:
        find_node(no_leftovers, "source")
        wait_for_data(out, p, 0.5)  # samples are being recorded: the run has started
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode != 0
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("positioner: error: interrupted"), err
    deadline = time.monotonic() + 10
    while tagged_processes(no_leftovers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not tagged_processes(no_leftovers)
    with Recording(out) as rec:  # the logger was stopped last and closed the file
        assert not rec.truncated
        assert rec.counts()[ch.key("sim0", ch.HALL)] > 100
