"""A rig driver from the tests folder (``tests/rigs``) run over Zenoh: `positioner run
--rig-driver stage` in lockstep, every node its own process, the source finding the driver
through its entry point (``rigs.register``, on the nodes' PYTHONPATH) as it would a lab's.
Bounded to ~20 s."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import run_cli
from rigs import TESTS, register

from positioner.bus.zenoh_config import free_port
from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.launch.inprocess import run_in_process
from positioner.run.config import RunSpec

pytestmark = pytest.mark.slow


def payloads(path: Path, channel: ch.Channel) -> list[bytes]:
    with Recording(path) as r:
        return [data for _, _, data in r.messages([ch.key("sim0", channel)])]


def test_lockstep_over_zenoh_on_a_test_driver_gives_the_in_process_payloads(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """DESIGN.md section 4: "the same seed and config give byte-identical message payloads",
    on any rig driver: the Zenoh run on the test driver equals the in-process run on it, and
    both equal the simulator's (the driver drives the same stage model)."""
    site = register(tmp_path / "site")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        [str(site), str(TESTS), *filter(None, [os.environ.get("PYTHONPATH")])]))
    out = tmp_path / "zenoh.mcap"
    res = run_cli(["run", "hold", "--duration", "0.3", "--seed", "5", "--rig-driver", "stage",
                   "--out", str(out), "--listen", f"tcp/127.0.0.1:{free_port()}"], timeout=60)
    assert res.returncode == 0, res.stderr
    with Recording(out) as r:
        assert r.metadata()["config"]["rig_driver"] == "stage"
        assert ch.key("sim0", ch.TRUTH) not in r.topics()  # the driver has no truth
        run_end = [e for e in r.json(ch.key("sim0", ch.EVENTS)) if e["type"] == "run_end"]
    loop = run_end[0]["detail"]
    assert loop["samples"] == 300, json.dumps(loop)
    if loop["misses"]:  # see test_pipeline.require_no_misses
        pytest.xfail(f"lockstep deadline misses {loop['misses']}: not deterministic")
    same = run_in_process(RunSpec("hold", seed=5, duration_s=0.3, rig_driver="stage",
                                  out=tmp_path / "inproc.mcap"))
    sim = run_in_process(RunSpec("hold", seed=5, duration_s=0.3, out=tmp_path / "sim.mcap"))
    for channel in (ch.HALL, ch.LASER, ch.ESTIMATE, ch.CURRENTS):
        pz = payloads(out, channel)
        assert len(pz) == 300, channel.suffix
        assert pz == payloads(same.path, channel) == payloads(sim.path, channel), channel.suffix

