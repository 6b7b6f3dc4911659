"""The rig's I/O behind one protocol (``nodes.rig.RigIO``, issue 15): the simulator is the
``sim`` driver of the entry-point group ``positioner.rigs``, a driver from the tests folder
plugs in by name or by its ``module:Class`` path, and the source's per-sample path on any
driver gives the bits of the simulator's compiled blocks."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from rigs import DRIVERS, register
from rigs.stage_rig import StageRig
from typer.testing import CliRunner

from positioner.calibration.record import datasheet_record
from positioner.cli.main import app
from positioner.control.controller import HALTED, PositionController
from positioner.control.settings import ControllerConfig
from positioner.datasets import channels as ch
from positioner.datasets.codec import decode_json
from positioner.datasets.reader import Recording
from positioner.launch.inprocess import run_in_process
from positioner.nodes.lockstep import BAD_COMMAND, RESUMED, SAFE_ENTERED
from positioner.nodes.rig import (
    DEFAULT_DRIVER,
    Reading,
    RigIO,
    RigSetup,
    check_driver,
    drivers,
    load_driver,
    open_rig,
)
from positioner.nodes.sim_rig import SimRig
from positioner.nodes.source_logic import SourceConfig, SourceLogic
from positioner.run.config import RunSpec
from positioner.run.schedule import Schedule, load_run
from positioner.sensing.params import DecoderParams
from positioner.stage.params import NOMINAL

SAMPLE_CHANNELS = (ch.HALL, ch.LASER, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH, ch.CURRENTS,
                   ch.LOOP)


@pytest.fixture
def registered(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """The test drivers installed as entry points (``rigs.register``) for this test."""
    where = register(tmp_path / "site")
    monkeypatch.syspath_prepend(str(where))
    yield where


def payloads(path: Path, channel: ch.Channel) -> list[bytes]:
    with Recording(path) as r:
        return [data for _, _, data in r.messages([ch.key("sim0", channel)])]


def test_the_simulator_is_the_default_driver_found_through_its_entry_point() -> None:
    assert DEFAULT_DRIVER == RunSpec().rig_driver == "sim"
    assert "sim" in drivers()
    assert load_driver("sim") is SimRig
    rig = open_rig("sim", RigSetup())
    assert isinstance(rig, RigIO) and isinstance(rig, SimRig) and rig.truth


def test_an_unknown_driver_is_refused_in_one_line_that_lists_the_installed_ones(
        tmp_path: Path) -> None:
    for name, why in (("nidaqmx9", "not installed"), ("no_such_module:Rig", "no module")):
        with pytest.raises(ValueError) as e:
            check_driver(name)
        text = str(e.value)
        assert "\n" not in text and why in text and "installed: sim" in text, text
    with pytest.raises(ValueError, match="cannot load it"):
        load_driver("rigs.stage_rig:NoSuchClass")
    out = tmp_path / "never.mcap"
    with pytest.raises(ValueError, match="not installed"):  # before anything is written
        run_in_process(RunSpec("hold", duration_s=0.1, out=out, rig_driver="nidaqmx9"))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("mode", [[], ["--in-process"]])
def test_positioner_run_refuses_an_unknown_driver_before_anything_starts(
        mode: list[str], tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["run", "hold", "--duration", "0.3", *mode, "--rig-driver",
                                   "comedi0", "--out", str(tmp_path / "x.mcap")])
    assert res.exit_code == 2
    want = (f"positioner: error: rig driver 'comedi0': not installed (installed: "
            f"{', '.join(sorted(drivers()))}; or give a module:Class path)")
    assert res.output.strip().splitlines() == [want]
    assert list(tmp_path.iterdir()) == []


def test_a_test_driver_registered_as_an_entry_point_is_found_by_name(registered: Path) -> None:
    assert set(DRIVERS) <= set(drivers())
    assert load_driver("stage") is StageRig
    assert "stage" in str(pytest.raises(ValueError, check_driver, "nope").value)


@pytest.mark.parametrize("driver", ["stage", DRIVERS["stage"]])
def test_in_process_on_another_driver_gives_the_simulators_payloads(
        driver: str, registered: Path, tmp_path: Path) -> None:
    """The test driver drives the same stage model sample by sample (the per-sample path of
    ``SourceLogic.run_block``): every sample channel equals the compiled run's byte for byte
    (DESIGN.md section 4: same seed, same payloads); it has no truth, so none is recorded."""
    sim = run_in_process(RunSpec("step-x", duration_s=0.4, seed=3, out=tmp_path / "sim.mcap"))
    StageRig.opened.clear()
    other = run_in_process(RunSpec("step-x", duration_s=0.4, seed=3, out=tmp_path / "rig.mcap",
                                   rig_driver=driver))
    for c in SAMPLE_CHANNELS:
        want = payloads(sim.path, c)
        assert len(want) == (4 if c is ch.LOOP else 400), c.suffix
        assert payloads(other.path, c) == want, c.suffix
    assert len(payloads(sim.path, ch.TRUTH)) == 400
    with Recording(other.path) as r:
        assert ch.key("sim0", ch.TRUTH) not in r.topics()
        assert r.metadata()["config"]["rig_driver"] == driver
        run_end = [e for e in r.json(ch.key("sim0", ch.EVENTS)) if e["type"] == "run_end"]
    assert run_end[0]["detail"]["samples"] == 400 and run_end[0]["detail"]["misses"] == 0
    (rig,) = StageRig.opened  # read and written once a sample, left safe and closed
    assert (rig.reads, rig.writes, rig.safe_states, rig.closed) == (400, 400, 1, True)


class _Delegate:
    """The simulator's driver behind a plain object: ``run_block`` then takes the per-sample
    path, on the very same simulated stage."""

    def __init__(self, rig: SimRig) -> None:
        self.rig, self.truth = rig, rig.truth

    def read(self, k: int, t_ns: int) -> Reading:
        return self.rig.read(k, t_ns)

    def write(self, currents: np.ndarray, at_ns: int) -> None:
        self.rig.write(currents, at_ns)

    def safe_state(self) -> None:
        self.rig.safe_state()

    def advance(self, t_ns: int) -> None:
        self.rig.advance(t_ns)


def test_per_sample_blocks_equal_the_compiled_ones_through_faults_the_watchdog_and_resume(
        ) -> None:
    """A controller on a record 50 mV off on every channel loses track and halts: the
    watchdog drops the currents 20 ms on; a fresh controller then drives the stage again
    (``resumed``) until the platen, settled on its bearings meanwhile, is out of its range and
    it halts too (a second ``safe_state``). Sample by sample and in one compiled call, the
    rows, the events and the loop status are the same."""
    slot = Schedule(load_run("hold", 0.3)[1], 1_000_000).slots[0]
    params = datasheet_record("sim0", NOMINAL).params("quadrature")
    bad = params.with_(offset_v=tuple(v + 0.05 for v in params.offset_v))

    def controller(p: DecoderParams) -> PositionController:
        return PositionController(NOMINAL, p, slot.experiment.trajectory(), ControllerConfig(),
                                  np.asarray(slot.experiment.start))

    runs = []
    for per_sample in (False, True):
        sim = SimRig(RigSetup(seed=4, start_pose=tuple(slot.experiment.start)))
        src = SourceLogic(_Delegate(sim) if per_sample else sim, SourceConfig())
        src.begin(slot)
        blocks = [src.run_block(controller(params), 50), src.run_block(controller(bad), 120),
                  src.run_block(controller(params), 130)]
        runs.append((src, blocks))
    (a, blocks_a), (b, blocks_b) = runs
    flags = np.concatenate([x.flags for x in blocks_a])
    assert np.count_nonzero(flags & SAFE_ENTERED) == 2 and np.count_nonzero(flags & RESUMED) == 1
    assert not (flags & BAD_COMMAND).any()
    for x, y in zip(blocks_a, blocks_b, strict=True):
        for f in ("stamp", "seq", "hall", "laser", "pose", "twist", "status", "flags"):
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f), err_msg=f)
        acted = x.status != HALTED  # a halted controller writes no output
        np.testing.assert_array_equal(x.ctl[acted], y.ctl[acted])
        assert sorted(x.out, key=lambda m: m[1]) == sorted(y.out, key=lambda m: m[1])
    kinds = [decode_json(p)["type"] for x in blocks_a for c, p in x.out if c is ch.EVENTS]
    assert kinds == ["safe_state", "resumed", "safe_state"]
    assert (a.k, a.t_ns, a.safe, a.timing.misses) == (b.k, b.t_ns, b.safe, b.timing.misses)
    assert a.finish() == b.finish()


def test_a_rig_that_cannot_place_the_platen_runs_through_the_pause_between_experiments(
        ) -> None:
    """Between two experiments of a suite the source drops the currents and lets the time of
    a rig without ``place`` run over the pause; the next sample is read at the slot's stamp."""
    rig = StageRig(RigSetup(seed=1))
    src = SourceLogic(rig, SourceConfig())
    exps = load_run("hold", 0.01)[1] * 2
    first, second = Schedule(exps, src.period_ns).slots
    src.begin(first)
    for _ in range(first.samples):
        src.sample()
        src.advance()
    src.begin(second)
    assert rig.safe_states == 1 and rig.sim.t_ns == second.t0_ns == src.t_ns
    out = src.sample()  # StageRig checks it is read at its own time
    assert [c for c, _ in out] == [ch.HALL, ch.LASER]  # no truth from this rig
    assert src.t_k == second.t0_ns and rig.reads == first.samples + 1
