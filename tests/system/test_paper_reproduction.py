"""Section V on the simulated rig, measured from the recorded MCAP (issue: "the simulated
stage reproduces the paper").

The paper's decoder must give the paper's figures; the better decoder must at least halve the
hold noise at the same sensor noise (DESIGN.md section 7: "position noise at most half the
paper's through better decoding and estimation"). The long travel experiments are left to
``positioner run paper``; their figures are in the README.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, finish_cli, start_cli

from positioner.analysis.paper import PaperTable, paper_table
from positioner.calibration.record import CalibrationRecord
from positioner.datasets.reader import Recording
from positioner.launch.inprocess import run_in_process
from positioner.run.config import RunSpec

pytestmark = pytest.mark.slow


def _run(tmp: Path, target: str, decoder: str, record: CalibrationRecord) -> PaperTable:
    res = run_in_process(RunSpec(target, decoder=decoder, seed=3, out=tmp / f"{target}.mcap"),
                         calibration=record)
    return paper_table(res.path)


def _rows(table: PaperTable, experiment: str, source: str = "estimate") -> dict[str, object]:
    return {r.quantity: r for r in table.rows if r.experiment == experiment
            and r.source == source}


@pytest.fixture(scope="module")
def paper_decoder(tmp_path_factory: pytest.TempPathFactory,
                  fitted_record: CalibrationRecord) -> dict[str, PaperTable]:
    tmp = tmp_path_factory.mktemp("paper-decoder")
    return {e: _run(tmp, e, "paper", fitted_record)
            for e in ("hold", "step-x", "step-y", "stair-x")}


def test_paper_decoder_hold_noise_is_6_um_rms(paper_decoder: dict[str, PaperTable]) -> None:
    # Section V: "the position noise is 6 um rms in both the x- and y-axes" (+-1.5 um)
    rows = _rows(paper_decoder["hold"], "hold")
    for axis in ("x", "y"):
        r = rows[f"{axis} noise rms (detrended)"]
        assert 4.5 <= r.measured <= 7.5, (axis, r.measured)  # type: ignore[attr-defined]


@pytest.mark.parametrize("experiment", ["step-x", "step-y"])
def test_paper_decoder_steps_match_fig_4(paper_decoder: dict[str, PaperTable],
                                         experiment: str) -> None:
    # Section V: "a rise time of less than 25 ms, a maximum overshoot of about 20%, and a
    # settling time of less than 220 ms without any steady-state errors" (Fig. 4)
    rows = paper_decoder[experiment].rows
    mine = [r for r in rows if r.experiment == experiment and r.source == "estimate"]
    assert len(mine) == 4
    for r in mine:
        assert r.ok, (r.quantity, r.measured, r.criterion)
    over = next(r for r in mine if "overshoot" in r.quantity).measured
    assert 15.0 <= over <= 25.0


def test_paper_decoder_resolves_10_um_steps(paper_decoder: dict[str, PaperTable]) -> None:
    # Section V: "The resolution is better than 10 um"
    rows = [r for r in paper_decoder["stair-x"].rows if r.figure == "resolution"
            and r.ok is not None]
    assert rows and all(r.ok for r in rows), [(r.quantity, r.measured) for r in rows]


def test_paper_decoder_turns_18_6_deg(tmp_path: Path, fitted_record: CalibrationRecord) -> None:
    # Section V: "a rotation angle of 18.6 deg about the z-axis were achieved" (Fig. 6(a)),
    # with the loop closed on the paper's decoder, no fault on the way
    res = run_in_process(RunSpec("rotate-psi", decoder="paper", seed=3,
                                 out=tmp_path / "rotate-psi.mcap"), calibration=fitted_record)
    rows = _rows(paper_table(res.path), "rotate-psi")
    assert rows["psi range"].ok, rows["psi range"]
    assert rows["psi range"].measured >= 18.6 * 0.99  # type: ignore[attr-defined]
    with Recording(res.path) as rec:
        kinds = [e["type"] for e in rec.json("positioner/sim0/events")]
        truth = rec.read("positioner/sim0/truth/pose")["psi"]
    assert "fault" not in kinds and "safe_state" not in kinds, kinds
    # the platen itself turned as far, within the decoder's psi error (unit test: < 0.5 deg)
    assert abs(math.degrees(np.ptp(truth)) - 18.6) < 1.0


def test_better_decoder_halves_the_hold_noise(tmp_path: Path,
                                              paper_decoder: dict[str, PaperTable],
                                              fitted_record: CalibrationRecord) -> None:
    better = _rows(_run(tmp_path, "hold", "quadrature", fitted_record), "hold")
    paper = _rows(paper_decoder["hold"], "hold")
    for axis in ("x", "y"):
        q = better[f"{axis} noise rms (detrended)"].measured  # type: ignore[attr-defined]
        p = paper[f"{axis} noise rms (detrended)"].measured  # type: ignore[attr-defined]
        assert q <= 0.5 * p, (axis, q, p)


def test_bad_experiment_file_is_one_line_and_writes_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\nduration_s = 1.0\nfigures = ["step"]\n'
                   '[[x]]\nkind = "step"\nat_s = 0.1\namplitude_mm = 500.0\n')
    out = tmp_path / "runs"
    # both refusals side by side (each is an interpreter's start-up); the checks as before
    bad_file = start_cli(["run", str(bad), "--in-process", "--out", str(out / "x.mcap")],
                         cwd=tmp_path)
    unknown = start_cli(["run", "no-such-experiment", "--in-process"], cwd=tmp_path)
    res = finish_cli(bad_file)
    assert_one_line_error(res, "bad.toml", "x")
    assert not out.exists() and not (tmp_path / "runs").exists()
    res = finish_cli(unknown)
    assert_one_line_error(res, "unknown experiment")
    assert not (tmp_path / "runs").exists()
