"""The Hall calibration through the pipeline (DESIGN.md section 6): ``positioner calibrate``
over Zenoh, the live fit of a scan inside a run, the controller taking the new record between
experiments, and the offline refit of the recording giving the live fit's values."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, run_cli

from positioner.calibration.record import load_record
from positioner.datasets.reader import Recording

pytestmark = pytest.mark.slow

QUICK_SCAN = REPO / "tests" / "data" / "quick-scan.toml"


def _models_equal(a, b, rel: float = 1e-9) -> None:
    for name in ("quadrature", "paper"):
        pa, pb = a.params(name), b.params(name)
        for field in ("omega", "offset_v", "sensor_points_m", "sensor_rotation_rad",
                      "sensor_height_offset_m", "gap_ref_m", "alpha", "beta"):
            va, vb = np.asarray(getattr(pa, field)), np.asarray(getattr(pb, field))
            np.testing.assert_allclose(va, vb, rtol=rel, atol=1e-15, err_msg=f"{name}.{field}")


def test_positioner_calibrate_over_zenoh_scores_the_fit_and_refits_offline(
        tmp_path: Path) -> None:
    """The scan runs as processes over loopback Zenoh, the calibrator node fits it live and
    writes the record; the report scores it against the simulator's truth (DESIGN.md 7: at
    most 10 um rms cyclic error after a reference-free calibration); ``--from`` refits the
    recorded scan offline to the same values."""
    rec, scan = tmp_path / "rec.toml", tmp_path / "scan.mcap"
    res = run_cli(["calibrate", "--scan", str(QUICK_SCAN), "--stage-seed", "2", "--out",
                   str(rec), "--recording", str(scan)], timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    live = load_record(rec, "sim0")
    assert live.provenance["fitted"] == "live" and live.provenance["stage_seed"] == 2
    assert "Stage 2 - rich model" in res.stdout
    rows = {(ln.split("│")[1].strip(), ln.split("│")[2].strip()): ln.split("│")[3:5]
            for ln in res.stdout.splitlines() if ln.count("│") >= 6}
    fitted = [float(v) for v in rows[(live.name, "quadrature")]]
    sheet = [float(v) for v in rows[("datasheet", "quadrature")]]
    for f, d in zip(fitted, sheet):
        assert f <= 10.0 and f * 10 <= d, (fitted, sheet)
    with Recording(scan) as r:  # a real rig's data only: no truth read by the fit
        kinds = [e["type"] for e in r.json("positioner/sim0/events")]
    assert "calibration_fitted" in kinds
    again = tmp_path / "again.toml"
    res = run_cli(["calibrate", "--from", str(scan), "--out", str(again)], timeout=120,
                  cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    offline = load_record(again, "sim0")
    assert offline.provenance["fitted"] == "offline"
    assert offline.provenance["sha256"] == live.provenance["sha256"]  # the same samples
    _models_equal(live, offline)


def test_controller_takes_the_fitted_record_between_experiments(tmp_path: Path) -> None:
    """A suite of a calibration scan and a hold over Zenoh: the calibrator fits the scan when
    it ends, the source waits until the controller has the record, and the hold runs on it;
    the events name the record, and the run's record is in its recording."""
    shutil.copy(QUICK_SCAN, tmp_path / "quick-scan.toml")
    (tmp_path / "hold-short.toml").write_text(
        'name = "hold-short"\ndescription = "hold"\nfigures = ["noise"]\nduration_s = 0.5\n')
    (tmp_path / "suite.toml").write_text(
        'name = "suite"\ndescription = "scan, then hold"\nsuite = ["quick-scan", "hold-short"]\n')
    out = tmp_path / "run.mcap"
    res = run_cli(["run", str(tmp_path / "suite.toml"), "--stage-seed", "5", "--out", str(out),
                   "--decoder", "quadrature"], timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    files = list((tmp_path / "calibrations").glob("sim0-*.toml"))
    assert len(files) == 1
    record = load_record(files[0], "sim0")
    with Recording(out) as r:
        evs = r.json("positioner/sim0/events")
        cal = r.json("positioner/sim0/calibration")
    by = {e["type"]: e for e in evs}
    assert by["calibration_fitted"]["detail"]["name"] == record.name
    assert by["calibration_received"]["detail"] == {"accepted": True, "name": record.name}
    loaded = [e for e in evs if e["type"] == "calibration_loaded"]
    assert [e["detail"]["name"] for e in loaded] == ["datasheet", record.name]
    hold_start = next(e for e in evs if e["type"] == "experiment_start"
                      and e["detail"]["name"] == "hold-short")
    assert loaded[-1]["stamp_ns"] == hold_start["stamp_ns"]  # switched between experiments
    assert [c["name"] for c in cal][-1] == record.name
    assert math.isfinite(record.fit["rich"]["noise_v"])
    # the recording refits offline to the live record
    res = run_cli(["calibrate", "--from", str(out), "--out", str(tmp_path / "off.toml")],
                  timeout=120, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    _models_equal(record, load_record(tmp_path / "off.toml", "sim0"))


def test_calibrate_refuses_what_it_cannot_fit(tmp_path: Path) -> None:
    from conftest import assert_one_line_error

    hold = tmp_path / "hold.mcap"
    res = run_cli(["run", "hold", "--duration", "0.3", "--in-process", "--out", str(hold)],
                  cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    res = run_cli(["calibrate", "--from", str(hold)], cwd=tmp_path)
    assert_one_line_error(res, "no calibration scan")
    res = run_cli(["calibrate", "--from", str(tmp_path / "none.mcap")], cwd=tmp_path)
    assert_one_line_error(res, "no such file")
    res = run_cli(["calibrate", "--scan", "hold", "--in-process"], cwd=tmp_path)
    assert_one_line_error(res, "not a calibration scan")
    res = run_cli(["calibrate", "--out", "x.json"], cwd=tmp_path)
    assert_one_line_error(res, ".toml")
    assert not (tmp_path / "calibrations").exists()
