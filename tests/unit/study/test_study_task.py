"""A rig calibrated once for the runs on it (``calibrate_rig``) gives each of them the row it
would have had calibrating alone: a gain sweep's runs share a fit, not its results' bits."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from positioner.study.columns import TIMINGS
from positioner.study.spec import load_spec
from positioner.study.task import calibrate_rig, run_study_task

pytestmark = pytest.mark.slow  # two calibrations of the quick scan, ~10 s of one core

QUICK_SCAN = Path(__file__).parents[2] / "data" / "quick-scan.toml"


def test_a_shared_calibration_gives_the_rows_a_runs_own_does(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(
        f'experiments = ["step-x"]\nstage_seeds = [2]\nscan = "{QUICK_SCAN}"\n'
        "[params]\nduration_s = 0.6\n[sweep]\ngain_scale = [0.8, 1.25]\n")
    low, high = load_spec(tmp_path / "s.toml").runs
    shared = calibrate_rig(low.calibration(), ("quadrature",))
    assert not shared.error and shared.wall_s > 0 and shared.record_toml
    alone = run_study_task(high)  # calibrates its rig itself
    rows = [run_study_task(low, shared), run_study_task(high, shared)]
    assert all(r["ok"] for r in rows + [alone]), [r["error"] for r in rows + [alone]]
    assert rows[1]["calibration_s"] == shared.wall_s
    mine = {k: v for k, v in rows[1].items() if k not in TIMINGS}
    theirs = {k: v for k, v in alone.items() if k not in TIMINGS}
    assert mine == theirs  # bit for bit, the fit and the cyclic error included
    assert not math.isnan(float(rows[0]["cyclic_x_um_truth"]))  # type: ignore[arg-type]
    assert rows[0]["overshoot_pct"] != rows[1]["overshoot_pct"]  # the gains differ
    # a calibration is only taken by the runs of its rig
    other = load_spec(tmp_path / "s.toml").runs[0]
    wrong = run_study_task(type(other)(other.experiment, 3, other.params, other.scan,
                                       other.files, other.scan_files), shared)
    assert not wrong["ok"] and "is not this run's rig's" in str(wrong["error"])
