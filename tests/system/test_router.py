"""``positioner router`` and a run that connects to it (nodes on other machines use the same
path): real processes over loopback Zenoh. (A run stopped by Ctrl-C: test_monitor_zenoh.py,
on the run the monitor watched.)"""

from __future__ import annotations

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


@pytest.mark.no_kernels
def test_router_refuses_to_listen_beyond_loopback_without_credentials() -> None:
    # DESIGN.md section 8: listening beyond loopback needs credentials
    t0 = time.monotonic()
    res = run_cli(["router", "--listen", f"tcp/0.0.0.0:{free_port()}"], timeout=30)
    assert_one_line_error(res, "beyond loopback")
    assert time.monotonic() - t0 < 20
