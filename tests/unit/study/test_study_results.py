"""A study's table is one Parquet file, complete after every run, keyed by the run's
identity (a run done twice is counted once; a study that stopped resumes); the rig a run
draws scales as its parameters say."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from positioner.control.designs import PAPER_DESIGNS
from positioner.stage.build import built_rig
from positioner.stage.params import NOMINAL
from positioner.study.columns import METRICS
from positioner.study.results import ResultsTable, percentiles
from positioner.study.spec import tolerance_spec
from positioner.study.task import built, controller_config, empty_row


def _rows(n: int) -> list[dict[str, object]]:
    out = []
    for i, run in enumerate(tolerance_spec(n, ["step-x"]).runs):
        row = empty_row(run)
        row.update(ok=True, overshoot_pct=20.0 + i, cyclic_x_um_truth=float(i), wall_s=1.0)
        out.append(row)
    return out


def test_the_table_is_written_after_every_run_and_read_back_on_a_restart(
        tmp_path: Path) -> None:
    path = tmp_path / "study" / "runs.parquet"
    table = ResultsTable(path)
    rows = _rows(3)
    assert table.add(rows[0]) and path.is_file()
    assert len(pd.read_parquet(path)) == 1
    assert table.add(rows[1])
    again = ResultsTable(path)  # a restart
    assert len(again) == 2 and rows[0]["run_id"] in again and rows[2]["run_id"] not in again
    assert not list(path.parent.glob(".*tmp"))  # nothing half-written beside it


def test_a_run_done_twice_is_counted_once(tmp_path: Path) -> None:
    table = ResultsTable(tmp_path / "runs.parquet")
    row = _rows(1)[0]
    assert table.add(row)
    assert not table.add({**row, "wall_s": 2.0, "worker": "elsewhere:1"})
    frame = pd.read_parquet(tmp_path / "runs.parquet")
    assert len(frame) == 1 and frame["wall_s"].iloc[0] == 1.0


def test_columns_are_the_identity_the_inputs_the_metrics_then_status_and_timings(
        tmp_path: Path) -> None:
    table = ResultsTable(tmp_path / "runs.parquet")
    for r in _rows(2):
        table.add(r)
    cols = list(pd.read_parquet(tmp_path / "runs.parquet").columns)
    assert cols[0] == "run_id" and cols[1:4] == ["experiment", "stage_seed", "scan"]
    assert cols[-5:] == ["ok", "error", "wall_s", "calibration_s", "worker"]
    metrics = [c for c in cols if c in METRICS]
    assert metrics == list(METRICS)
    assert [c for c in cols if c.endswith("_truth")] == [m for m in METRICS
                                                         if m.endswith("_truth")]


def test_the_table_is_written_in_the_specs_order(tmp_path: Path) -> None:
    table = ResultsTable(tmp_path / "runs.parquet")
    rows = _rows(3)
    for r in reversed(rows):
        table.add(r)
    table.write(order=[str(r["run_id"]) for r in rows])
    assert list(pd.read_parquet(tmp_path / "runs.parquet")["stage_seed"]) == [1, 2, 3]


def test_a_file_that_is_not_a_results_table_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "runs.parquet"
    bad.write_text("not parquet")
    with pytest.raises(ValueError, match="not a study's results table"):
        ResultsTable(bad)
    pd.DataFrame({"x": [1]}).to_parquet(bad)
    with pytest.raises(ValueError, match="no run_id column"):
        ResultsTable(bad)


def test_percentiles_are_over_completed_runs_per_swept_value() -> None:
    frame = pd.DataFrame({"gain_scale": [1.0, 1.0, 1.0, 2.0, 2.0],
                          "overshoot_pct": [10.0, 20.0, 30.0, 5.0, math.nan],
                          "ok": [True, True, True, True, False]})
    table = percentiles(frame, ["gain_scale"])
    one = table[(table["gain_scale"] == 1.0) & (table["metric"] == "overshoot_pct")].iloc[0]
    assert (one["runs"], one["p50"], one["max"], one["mean"]) == (3, 20.0, 30.0, 20.0)
    assert one["p5"] == pytest.approx(11.0)  # linear between the order statistics
    two = table[(table["gain_scale"] == 2.0)].iloc[0]
    assert two["runs"] == 1  # the failed run is not a sample


def test_a_tolerance_scale_scales_every_drawn_deviation_from_the_design() -> None:
    run1, run2, run0 = (tolerance_spec(1, ["step-x"], first_seed=5,
                                       params={"tolerance_scale": k}).runs[0]
                        for k in (1.0, 2.0, 0.0))
    one, two, none = built(run1), built(run2), built(run0)
    assert one == built_rig(5)  # scale 1: the stage seed's own build
    d1 = np.asarray(one.hall.offsets_v) - np.asarray(NOMINAL.hall.offsets_v)
    d2 = np.asarray(two.hall.offsets_v) - np.asarray(NOMINAL.hall.offsets_v)
    assert np.allclose(d2, 2 * d1) and np.abs(d1).max() > 1e-4
    assert np.allclose(np.asarray(two.sensor_points_m) - np.asarray(NOMINAL.sensor_points_m),
                       2 * (np.asarray(one.sensor_points_m)
                            - np.asarray(NOMINAL.sensor_points_m)))
    assert none.hall.offsets_v == NOMINAL.hall.offsets_v  # scale 0: the rig as drawn


def test_a_noise_scale_scales_the_sensors_noise_only() -> None:
    run = tolerance_spec(1, ["step-x"], params={"noise_scale": 3.0}).runs[0]
    base = built_rig(1)
    rig = built(run)
    assert rig.hall.electronics_noise_v == pytest.approx(3 * base.hall.electronics_noise_v)
    assert rig.hall.resolution_t == pytest.approx(3 * base.hall.resolution_t)
    assert rig.laser.noise_m == pytest.approx(3 * base.laser.noise_m)
    assert rig.disturbance == base.disturbance and rig.hall.offsets_v == base.hall.offsets_v


def test_the_gain_scale_scales_the_x_and_y_loops_and_nothing_else() -> None:
    run = tolerance_spec(1, ["step-x"], params={"gain_scale": 1.5, "tilt_gain": 0.5,
                                               "decoder": "paper"}).runs[0]
    cfg = controller_config(run.params)
    assert [d.gain for d in cfg.designs[:2]] == [1.5 * d.gain for d in PAPER_DESIGNS[:2]]
    assert cfg.designs[2:] == PAPER_DESIGNS[2:]
    assert (cfg.tilt_gain, cfg.decoder) == (0.5, "paper")
