"""``positioner monitor`` on a live run over loopback Zenoh: the dashboard, and the Rerun file
it writes when there is no screen (issue 9: "the Rerun file is real")."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import POSITIONER, assert_one_line_error, run_cli, start_run, wait_for_data

pytestmark = pytest.mark.slow


def test_monitor_writes_a_rerun_file_of_the_live_run(tmp_path: Path) -> None:
    """The monitor follows a lockstep run for a few seconds, renders its dashboard, and writes
    an ``.rrd`` that the rerun-sdk's own reader loads: time series of the pose, the setpoint
    and the error, the platen's box over the magnet matrix, the run's events."""
    from rerun.chunk import RrdReader

    run, out = start_run(tmp_path, "watched")
    rrd = tmp_path / "live.rrd"
    try:
        wait_for_data(out, run, 0.2)
        ep = next(a for a in run.args if str(a).startswith("tcp/"))  # type: ignore[union-attr]
        mon = subprocess.run([POSITIONER, "monitor", "--connect", ep, "--rerun-save", str(rrd),
                              "--seconds", "4", "--rate", "5"], capture_output=True, text=True,
                             timeout=60, stdin=subprocess.DEVNULL, check=False)
        assert mon.returncode == 0, mon.stderr
        assert "pose from truth/pose" in mon.stdout and "nodes: calibrator" in mon.stdout
    finally:
        run.terminate()
        run.communicate(timeout=60)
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


def test_monitor_without_a_router_is_one_line(tmp_path: Path) -> None:
    from positioner.bus.zenoh_config import free_port
    t0 = time.monotonic()
    res = run_cli(["monitor", "--connect", f"tcp/127.0.0.1:{free_port()}", "--once", "--json"])
    assert_one_line_error(res, "no router there")
    assert time.monotonic() - t0 < 20
