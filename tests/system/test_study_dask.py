"""``positioner study`` on a real Dask cluster (issue 19): a ``dask scheduler`` and two
``dask worker`` processes on loopback, a 6-run study through ``--scheduler``, one worker
killed (SIGKILL) mid-study. Its runs go to the other worker, the study completes, nothing is
counted twice, and the rows are those of the same spec on a local cluster of one worker
(``--workers 1``), which also resumes a table that holds some of the runs already.

Each run is short (the quick scan of the calibration tests, 1 s of ``step-x``): most of a
run is its calibration fit, ~5 s of one core."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest
from conftest import REPO, VENV_BIN, finish_cli, start_cli

from positioner.bus.zenoh_config import free_port
from positioner.study.columns import TIMINGS

pytestmark = pytest.mark.slow

QUICK_SCAN = REPO / "tests" / "data" / "quick-scan.toml"
DASK = str(VENV_BIN / "dask")
SPEC = f"""
name = "kill-one"
experiments = ["step-x"]
stage_seeds = [1, 2, 3]
scan = "{QUICK_SCAN}"

[params]
duration_s = 1.0

[sweep]
gain_scale = [0.8, 1.25]
"""


def _wait_port(port: int, procs: list[subprocess.Popen[bytes]], timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for p in procs:
            assert p.poll() is None, f"{p.args} exited: {p.returncode}"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f"nothing listens on {port} after {timeout:g} s")


def _rows(path: Path) -> pd.DataFrame:
    frame = pd.read_parquet(path)
    return frame.drop(columns=list(TIMINGS)).sort_values("run_id").reset_index(drop=True)


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_a_worker_killed_mid_study_loses_nothing_and_the_rows_are_the_local_clusters(
        tmp_path: Path) -> None:
    (tmp_path / "spec.toml").write_text(SPEC)
    scratch = tmp_path / "dask-scratch"
    (tmp_path / "tmp").mkdir()
    # the killed worker cannot remove its run's scratch: it is left in tmp_path, not TMPDIR
    env = {**os.environ, "DASK_TEMPORARY_DIRECTORY": str(scratch),
           "TMPDIR": str(tmp_path / "tmp")}
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    log = (tmp_path / "dask.log").open("wb")
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(subprocess.Popen(
            [DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            env=env, stdout=log, stderr=log, stdin=subprocess.DEVNULL))
        _wait_port(port, procs)
        workers = [subprocess.Popen(
            [DASK, "worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny",
             "--no-dashboard", "--name", f"w{i}", "--local-directory", str(scratch)],
            env=env, stdout=log, stderr=log, stdin=subprocess.DEVNULL) for i in (1, 2)]
        procs += workers
        study = start_cli(["study", "spec.toml", "--scheduler", address, "--out", "cluster"],
                          cwd=tmp_path, env=env)
        table = tmp_path / "cluster" / "runs.parquet"
        deadline = time.monotonic() + 240  # a bound on a stuck study, not a timing
        while not table.exists():  # the first run done: the other worker is mid-run
            assert study.poll() is None, finish_cli(study)
            assert time.monotonic() < deadline, "no run completed within 240 s"
            time.sleep(0.05)
        first = pd.read_parquet(table)["worker"].iloc[0]
        victim = next(w for w in workers if not first.endswith(f":{w.pid}"))
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait()
        done = finish_cli(study, timeout=300)
    finally:
        _stop(procs)
        log.close()
    assert done.returncode == 0, done.stderr
    cluster = pd.read_parquet(table)
    assert len(cluster) == 6 and cluster["run_id"].is_unique  # nothing counted twice
    assert cluster["ok"].all(), cluster["error"].tolist()
    survivor = next(w for w in workers if w is not victim)
    # the killed worker's run was done again, by the one that was left
    assert (cluster["worker"].str.endswith(f":{survivor.pid}")).sum() >= 4
    assert "6 ran on the cluster at" in done.stderr

    # the same spec on a local cluster of one worker, resuming a table that holds three of
    # the cluster's rows (as a study stopped after three runs would)
    local = tmp_path / "local"
    local.mkdir()
    cluster.iloc[:3].to_parquet(local / "runs.parquet", index=False)
    again = finish_cli(start_cli(["study", "spec.toml", "--workers", "1", "--out", "local"],
                                 cwd=tmp_path, env=env), timeout=300)
    assert again.returncode == 0, again.stderr
    assert "(3 done before, resumed); 3 ran on a local cluster of 1 worker process" in again.stderr
    mine = pd.read_parquet(local / "runs.parquet")
    assert mine["run_id"].is_unique and len(mine) == 6
    fresh = mine[~mine["run_id"].isin(cluster["run_id"].iloc[:3])]
    assert len(fresh) == 3 and not fresh["worker"].isin(cluster["worker"]).any()  # ran here
    pd.testing.assert_frame_equal(_rows(local / "runs.parquet"), _rows(table),
                                  check_exact=True)
    # what a study leaves: the table, the percentiles, the figures
    for d in (tmp_path / "cluster", local):
        assert {p.name for p in d.iterdir()} == {
            "runs.parquet", "percentiles.csv", "cdf_cyclic.png", "overshoot_vs_gain_scale.png"}
    pct = pd.read_csv(local / "percentiles.csv")
    assert set(pct["gain_scale"]) == {0.8, 1.25} and (pct["runs"] == 3).all()
    assert "overshoot_pct" in set(pct["metric"]) and "cyclic_x_um_truth" in set(pct["metric"])
