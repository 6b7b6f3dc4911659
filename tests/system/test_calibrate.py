"""The Hall calibration through the pipeline (DESIGN.md section 6): ``positioner calibrate``
over Zenoh, the live fit of a scan inside a run, the controller taking the new record between
experiments, and the offline refit of the recording giving the live fit's values.

The two calibrations over Zenoh (each a scan, a live fit and an offline refit: tens of seconds,
much of it one core fitting) run side by side, once per module; the tests check what each
gave. Neither has a timing bound: lockstep and the fits give the same values at any speed."""

from __future__ import annotations

import math
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, CliResult, run_cli, tagged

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


Step = tuple[list[str], float]  # a CLI command and its timeout


def _one_after_another(steps: list[Step], cwd: Path) -> list[CliResult]:
    """Each command once the one before it has succeeded; what each said."""
    out: list[CliResult] = []
    for args, timeout in steps:
        out.append(run_cli(args, timeout=timeout, cwd=cwd))
        if out[-1].returncode != 0:
            break
    return out


@dataclass
class Calibrations:
    calibrate: Path  # the directory of ``positioner calibrate --scan`` and its refit
    calibrated: list[CliResult]
    suite: Path  # the directory of the suite (scan, then hold) and its refit
    suited: list[CliResult]


@pytest.fixture(scope="module")
def calibrations(tmp_path_factory: pytest.TempPathFactory) -> Calibrations:
    a, b = tmp_path_factory.mktemp("calibrate"), tmp_path_factory.mktemp("suite")
    shutil.copy(QUICK_SCAN, b / "quick-scan.toml")
    (b / "hold-short.toml").write_text(
        'name = "hold-short"\ndescription = "hold"\nfigures = ["noise"]\nduration_s = 0.5\n')
    (b / "suite.toml").write_text(
        'name = "suite"\ndescription = "scan, then hold"\nsuite = ["quick-scan", "hold-short"]\n')
    calibrate: list[Step] = [
        (["calibrate", "--scan", str(QUICK_SCAN), "--stage-seed", "2", "--out",
          str(a / "rec.toml"), "--recording", str(a / "scan.mcap")], 300),
        (["calibrate", "--from", str(a / "scan.mcap"), "--out", str(a / "again.toml")], 120)]
    suite: list[Step] = [
        (["run", str(b / "suite.toml"), "--stage-seed", "5", "--out", str(b / "run.mcap"),
          "--decoder", "quadrature"], 300),
        (["calibrate", "--from", str(b / "run.mcap"), "--out", str(b / "off.toml")], 120)]
    with tagged("the calibrations over Zenoh"), ThreadPoolExecutor(2) as pool:
        done = [pool.submit(_one_after_another, steps, cwd)
                for steps, cwd in ((calibrate, a), (suite, b))]
        return Calibrations(a, done[0].result(), b, done[1].result())


def test_positioner_calibrate_over_zenoh_scores_the_fit_and_refits_offline(
        calibrations: Calibrations) -> None:
    """The scan runs as processes over loopback Zenoh, the calibrator node fits it live and
    writes the record; the report scores it against the simulator's truth (DESIGN.md 7: at
    most 10 um rms cyclic error after a reference-free calibration); ``--from`` refits the
    recorded scan offline to the same values."""
    tmp_path, (res, *refit) = calibrations.calibrate, calibrations.calibrated
    rec, scan = tmp_path / "rec.toml", tmp_path / "scan.mcap"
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
    (res,) = refit  # ``calibrate --from scan.mcap --out again.toml``
    assert res.returncode == 0, res.stderr
    offline = load_record(again, "sim0")
    assert offline.provenance["fitted"] == "offline"
    assert offline.provenance["sha256"] == live.provenance["sha256"]  # the same samples
    _models_equal(live, offline)


def test_controller_takes_the_fitted_record_between_experiments(
        calibrations: Calibrations) -> None:
    """A suite of a calibration scan and a hold over Zenoh: the calibrator fits the scan when
    it ends, the source waits until the controller has the record, and the hold runs on it;
    the events name the record, and the run's record is in its recording."""
    tmp_path, (res, *refit) = calibrations.suite, calibrations.suited
    out = tmp_path / "run.mcap"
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
    (res,) = refit  # ``calibrate --from run.mcap --out off.toml``
    assert res.returncode == 0, res.stderr
    _models_equal(record, load_record(tmp_path / "off.toml", "sim0"))


def test_calibrate_refuses_what_it_cannot_fit(tmp_path: Path) -> None:
    from conftest import assert_one_line_error, finish_cli, start_cli

    hold = tmp_path / "hold.mcap"
    # the refusals that need no recording run beside the hold (each is an interpreter's
    # start-up); the checks as before
    missing = start_cli(["calibrate", "--from", str(tmp_path / "none.mcap")], cwd=tmp_path)
    not_scan = start_cli(["calibrate", "--scan", "hold", "--in-process"], cwd=tmp_path)
    not_toml = start_cli(["calibrate", "--out", "x.json"], cwd=tmp_path)
    res = run_cli(["run", "hold", "--duration", "0.3", "--in-process", "--out", str(hold)],
                  cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    res = run_cli(["calibrate", "--from", str(hold)], cwd=tmp_path)
    assert_one_line_error(res, "no calibration scan")
    assert_one_line_error(finish_cli(missing), "no such file")
    assert_one_line_error(finish_cli(not_scan), "not a calibration scan")
    assert_one_line_error(finish_cli(not_toml), ".toml")
    assert not (tmp_path / "calibrations").exists()
