"""The Hall calibration (DESIGN.md section 6): each fit on synthetic scans of simulated builds
with known tolerances, the records and their refusals, which record a run uses."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from positioner.calibration.ellipse import fit_ellipse
from positioner.calibration.fit import calibrate
from positioner.calibration.record import (
    CalibrationRecord,
    datasheet_record,
    from_dict,
    load_record,
)
from positioner.calibration.rich_model import GAUGE
from positioner.calibration.samples import Scan
from positioner.calibration.store import choose_record, newest_record, write_record
from positioner.sensing.params import datasheet
from positioner.stage.build import TOLERANCES, built_rig
from positioner.stage.params import NOMINAL, PITCH_M, RigParams
from positioner.stage.simulator import StageSimulator


def synthetic_scan(rig: RigParams, per_leg: int = 9000, seed: int = 1) -> Scan:
    """The readings of a simulated build along the shipped scan's path (two pitches in x,
    then in y, +-3 deg about z), with the sensors' own noise and a little platen jitter; no
    controller: the poses are known exactly, and only the fit's own poses are used."""
    rng = np.random.default_rng(seed)
    half = PITCH_M * 1.05
    z = np.zeros(per_leg)
    lin = np.linspace(-half, half, per_leg)
    turn = np.radians(3.0) * np.sin(np.linspace(0, 2 * np.pi, per_leg // 2))
    xyp = np.concatenate([
        np.column_stack([np.linspace(0, -half, 400), np.zeros(400), np.zeros(400)]),
        np.column_stack([lin, z, z]),
        np.column_stack([np.linspace(half, 0, 400), np.zeros(400), np.zeros(400)]),
        np.column_stack([np.zeros(400), np.linspace(0, -half, 400), np.zeros(400)]),
        np.column_stack([z, lin, z]),
        np.column_stack([np.zeros(400), np.linspace(half, 0, 400), np.zeros(400)]),
        np.column_stack([np.zeros(turn.size), np.zeros(turn.size), turn])])
    xyp[:, :2] += rng.normal(0.0, 2e-6, (len(xyp), 2))
    sim = StageSimulator(rig, seed)  # its sensors: placed, read and converted as built
    n = len(xyp)
    hv, lv = np.empty((n, 6)), np.empty((n, 3))
    for i, (x, y, psi) in enumerate(xyp.tolist()):
        sim.q = np.array([x, y, *rng.normal(0.0, 1e-6, 3).tolist(), psi])
        s = sim.sample()
        hv[i], lv[i] = s.hall_v, s.laser_m
    return Scan(np.arange(n, dtype=np.uint64), np.arange(n, dtype=np.int64) * 1_000_000,
                hv, lv, np.zeros(6), "synthetic")


def in_fit_gauge(rig: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """The build's sensor places and rotations in the fit's frame: the one in which the mean
    placement error and the mean rotation of the three sensors are zero (without a reference
    only those differences are observable)."""
    rho = np.asarray(rig.hall.rotations_rad)
    d = float(rho.mean())
    pts, pts0 = np.asarray(rig.sensor_points_m), np.asarray(NOMINAL.sensor_points_m)
    c, s = math.cos(-d), math.sin(-d)
    r = np.array([[c, -s], [s, c]])
    shift = pts.mean(axis=0) - r.T @ pts0.mean(axis=0)
    return (r @ (pts - shift).T).T, rho - d


@pytest.fixture(scope="module")
def fitted() -> tuple[RigParams, object]:
    rig = built_rig(7)
    return rig, calibrate(synthetic_scan(rig), NOMINAL, "sim0-test")


def test_build_tolerances_stay_in_their_ranges_and_seed_0_is_the_old_build() -> None:
    t = TOLERANCES
    assert t.offset_v == 3e-3  # Table II: offset voltage +-3 mV
    for seed in range(1, 30):
        rig = built_rig(seed)
        h = rig.hall
        assert max(abs(o) for o in h.offsets_v) <= t.offset_v
        assert max(abs(g - 1) for g in h.gains) <= t.gain
        dp = np.asarray(rig.sensor_points_m) - np.asarray(NOMINAL.sensor_points_m)
        assert np.abs(dp).max() <= t.placement_m
        assert max(abs(r) for r in h.rotations_rad) <= t.rotation_rad
        assert max(abs(v - NOMINAL.hall.height_offsets_m[0]) for v in h.height_offsets_m) \
            <= t.height_m
    assert built_rig(4) == built_rig(4) and built_rig(4) != built_rig(5)
    zero = built_rig(0)  # the offsets and gains every earlier run used, geometry as designed
    assert zero.hall.offsets_v == (2.1e-3, -1.4e-3, -2.6e-3, 0.8e-3, 1.7e-3, -2.9e-3)
    assert zero.sensor_points_m == NOMINAL.sensor_points_m
    assert zero.hall.rotations_rad == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        built_rig(-1)


def test_datasheet_record_knows_only_the_design() -> None:
    """The uncalibrated record: Table II's 400 mV/T on every channel, zero offsets, the
    drawing's places (Fig. 2), the design height; nothing of any build."""
    p = datasheet(NOMINAL)
    assert p.offset_v == (0.0,) * 6 and len(set(p.omega)) == 1
    assert p.sensor_points_m == NOMINAL.sensor_points_m
    assert p.sensor_rotation_rad == (0.0, 0.0, 0.0)
    assert datasheet(built_rig(3)) != p or built_rig(3).sensor_points_m == \
        NOMINAL.sensor_points_m  # built from what it is given: the design here
    rec = datasheet_record("sim0", NOMINAL)
    assert rec.name == "datasheet" and rec.params("paper") == rec.params("quadrature") == p


def test_ellipse_fit_recovers_a_quadrature_pairs_offsets_amplitudes_and_phase() -> None:
    """Heydemann: u = cu + au sin t, v = cv + av sin(t + p); a pair spaced by eq. 1 with
    63.5 mm is 1.2457 pitch apart, i.e. 88.4 deg (Section III, Fig. 2)."""
    rng = np.random.default_rng(5)
    t = np.linspace(0, 6 * np.pi, 30000)
    p = math.radians(88.4)
    u = 2.1e-3 + 0.0588 * np.sin(t) + rng.normal(0, 30e-6, t.size)
    v = -1.4e-3 + 0.0602 * np.sin(t + p) + rng.normal(0, 30e-6, t.size)
    e = fit_ellipse(u, v, ("A_x", "B_x"))
    assert e.center_v == pytest.approx((2.1e-3, -1.4e-3), abs=20e-6)
    assert e.amplitude_v == pytest.approx((0.0588, 0.0602), rel=2e-3)
    assert math.degrees(e.phase_rad) == pytest.approx(88.4, abs=0.1)
    assert e.residual_v < 100e-6


def test_ellipse_fit_refuses_a_pair_that_never_turns() -> None:
    u = np.linspace(0.0, 0.01, 1000)
    with pytest.raises(ValueError, match="full period"):
        fit_ellipse(u, u * 0.5, ("A_x", "B_x"))


def test_rich_fit_finds_the_drawn_build_within_three_sigma(fitted) -> None:
    """The fitted offsets, gains, heights, places and rotations of a simulated build lie
    within 3 reported standard uncertainties of the values the build drew (places and
    rotations compared in the fit's frame), from the voltages alone."""
    rig, cal = fitted
    r, h = cal.rich, rig.hall
    points, rotations = in_fit_gauge(rig)
    for name, fit, sig, true in (
            ("offsets", r.offsets_v, r.sigma["offsets_v"], h.offsets_v),
            ("gains", r.gains, r.sigma["gains"], h.gains),
            ("heights", r.heights_m, r.sigma["heights_m"], h.height_offsets_m),
            ("places", r.points_m, r.sigma["points_m"], points),
            ("rotations", r.rotations_rad, r.sigma["rotations_rad"], rotations)):
        z = (np.asarray(fit) - np.asarray(true)) / np.asarray(sig)
        assert np.abs(z).max() <= 3.0, (name, z)
    # the uncertainties are those of a well-determined fit, far inside the tolerances
    assert r.sigma["offsets_v"].max() < 10e-6 and r.sigma["points_m"].max() < 5e-6
    # the residual is the sensors' own noise (stage/params.py: electronics, resolution, A/D)
    assert r.noise_v == pytest.approx(rig.hall.electronics_noise_v, rel=0.05)


def test_fit_gauge_is_zero_mean_placement_and_rotation() -> None:
    rng = np.random.default_rng(2)
    p = GAUGE @ rng.normal(size=GAUGE.shape[1])
    assert abs(p[15:21].reshape(3, 2).sum(axis=0)).max() < 1e-15
    assert abs(p[21:24].sum()) < 1e-15


def test_paper_model_fits_eqs_2_to_7_on_the_rich_geometry(fitted) -> None:
    """Eqs. 2-5: omega is the reciprocal of each channel's fundamental amplitude, which the
    rich model's gain times the field model's b1 gives too; eqs. 6-7: every section factor
    weights the sensitive sensor most (alpha > 1/2), and the paper's decoder reads the rich
    model's angles to the 5th harmonic's ~0.1 mm (it ignores the harmonics)."""
    _, cal = fitted
    q, p = cal.models["quadrature"], cal.paper
    ratio = p.omega / np.asarray(q.omega)
    # a pure sinusoid fitted to a wave with a -3 % 5th and +0.2 % 9th harmonic (b5/b1,
    # b9/b1 at the sensors' height) has an amplitude within a few % of the fundamental
    assert np.all(np.abs(ratio - 1) < 0.03)
    assert np.all(np.abs(p.offsets_v - cal.rich.offsets_v) < 1e-3)
    assert np.all((p.alpha > 0.5) & (p.alpha <= 1.0))
    assert all(30 < e < 200 for e in p.angle_error_um)


def test_paper_model_without_harmonics_is_the_exact_sinusoid() -> None:
    """A field of its fundamental alone (n = 1 only) is exactly the paper's model of eqs.
    2-5: the fitted omega and offsets are the build's to within their uncertainties."""
    rig = replace(built_rig(11), harmonics=(1,))
    cal = calibrate(synthetic_scan(rig, per_leg=5000), replace(NOMINAL, harmonics=(1,)),
                    "sim0-test")
    exact = cal.models["quadrature"]  # the rich fit is exact for this field as well
    z = (cal.paper.omega - np.asarray(exact.omega)) / cal.paper.sigma["omega"]
    assert np.abs(z).max() < 4.0
    assert np.abs(cal.paper.offsets_v - np.asarray(rig.hall.offsets_v)).max() < 5e-6


# -- records ------------------------------------------------------------------------------

def _record(fitted) -> CalibrationRecord:
    from positioner.calibration.scans import make_record

    _, cal = fitted
    return make_record(cal, "sim0", "sim0-20261216T120000Z", stage_seed=7)


def test_record_round_trips_through_toml(fitted, tmp_path: Path) -> None:
    rec = _record(fitted)
    path = write_record(rec, tmp_path / f"{rec.name}.toml")
    back = load_record(path, "sim0")
    assert back.models == rec.models
    assert back.provenance["sha256"] == fitted[1].scan.digest()
    assert back.provenance["stage_seed"] == 7
    assert back.fit["rich"]["samples"] == fitted[1].rich.samples
    assert oct(path.stat().st_mode & 0o777) == "0o644"
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("change, message", [
    ({"rig": "rig2"}, "for rig 'rig2', not 'sim0'"),
    ({"version": 3}, "version 3 is not supported"),
    ({"version": True}, "version True is not supported"),
    ({"colour": "red"}, "unknown key 'colour'"),
    ({"models": {"kalman": {}}}, "unknown model models.kalman"),
    ({"name": ""}, "'name' must be a non-empty string"),
    ({"models": {"quadrature": {"omega": "many"}}}, "models.quadrature.omega: must be"),
    ({"models": {"quadrature": {"offset_v": [0.0] * 5}}}, "omega and offset_v need 6"),
    ({"models": {"quadrature": {"sensor_rotation_rad": [0.0, 0.0, math.nan]}}},
     "must be finite numbers"),
])
def test_bad_records_are_refused_with_one_line(fitted, change, message) -> None:
    doc = _record(fitted).to_dict()
    for k, v in change.items():
        if k == "models" and "kalman" not in v:
            model, fields = next(iter(v.items()))
            doc["models"][model] = {**doc["models"][model], **fields}
        else:
            doc[k] = v
    with pytest.raises(ValueError, match=message) as err:
        from_dict(doc, "sim0", where="rec.toml")
    assert "\n" not in str(err.value) and str(err.value).startswith("rec.toml")


def test_version_1_records_are_still_read(tmp_path: Path) -> None:
    """Version 1 held one parameter table for both decoders, one sensor height and a phase
    per channel; a channel's phase is its sensor's place along that axis times gamma1."""
    p = datasheet(NOMINAL)
    values = {k: list(map(list, v)) if k.endswith("_points_m") else
              (list(v) if isinstance(v, tuple) else v)
              for k, v in vars(p).items() if k not in ("meta", "sensor_rotation_rad",
                                                        "sensor_height_offset_m")}
    values["sensor_height_offset_m"] = 2e-3
    values["phase_rad"] = [0.0123, 0.0, 0.0, 0.0, 0.0, -0.01]
    path = tmp_path / "v1.toml"
    from positioner.calibration.record import dumps_toml
    path.write_text(dumps_toml({"version": 1, "rig": "sim0", "package_version": "0.1.0",
                                "provenance": {"source": "nominal-simulator"},
                                "params": values}))
    rec = load_record(path, "sim0")
    q = rec.params("quadrature")
    assert rec.version == 1 and rec.params("paper") == q
    assert q.sensor_height_offset_m == (2e-3,) * 3
    assert q.sensor_points_m[0][0] == pytest.approx(p.sensor_points_m[0][0] + 0.0123 / p.gamma1)
    assert q.sensor_points_m[2][1] == pytest.approx(p.sensor_points_m[2][1] - 0.01 / p.gamma1)


def test_a_run_uses_the_given_record_else_the_newest_else_the_datasheet(
        fitted, tmp_path: Path) -> None:
    rec = _record(fitted)
    d = tmp_path / "calibrations"
    c = choose_record("sim0", directory=d, stage_seed=7)
    assert c.record.is_datasheet and "datasheet" in c.warning and c.path is None
    old = write_record(replace(rec, name="sim0-20261201T000000Z"), d / "sim0-20261201T000000Z.toml")
    new = write_record(rec, d / f"{rec.name}.toml")
    write_record(replace(rec, rig="rig2"), d / "rig2-20261231T000000Z.toml")
    (d / "sim0-20261231T000000Z.toml").write_text("not toml [")  # unreadable: passed over
    assert newest_record("sim0", d, 7)[0] == new
    assert newest_record("sim0", d, 8) is None  # another simulated build
    assert choose_record("sim0", old, d, 7).path == old
    assert "stage seed 7" in choose_record("sim0", old, d, 8).warning
    with pytest.raises(ValueError, match="not 'sim0'"):
        choose_record("sim0", d / "rig2-20261231T000000Z.toml", d)


def test_calibrator_logic_fits_the_scan_it_collected_in_any_arrival_order() -> None:
    """The calibrator node's logic gets the scan from the bus: the scan's start event may
    come after its first samples and its end event before its last (different publishers);
    it still fits exactly the scan's samples, so the live record equals an offline fit."""
    from positioner.datasets import channels as ch
    from positioner.datasets import events
    from positioner.datasets.codec import codec, decode_json
    from positioner.nodes.calibrator_logic import CalibratorLogic

    scan = synthetic_scan(built_rig(9), per_leg=4000)
    n = scan.seq.size
    hall, laser = codec("HallSample").pack, codec("LaserSample").pack
    detail = {"name": "scan", "index": 0, "figures": ["calibration"], "t0_ns": 0,
              "samples": n, "start": [0.0] * 6}
    logic = CalibratorLogic("sim0", datasheet_record("sim0", NOMINAL))
    key = "positioner/sim0/"
    out = []

    def feed(i: int) -> None:
        out.extend(logic.on_message(key + "sensors/hall",
                                    hall(int(scan.stamp_ns[i]), i, scan.hall_v[i])))
        out.extend(logic.on_message(key + "sensors/laser",
                                    laser(int(scan.stamp_ns[i]), i, scan.laser_m[i])))

    for i in range(5):  # before the start event arrives
        feed(i)
    logic.on_message(key + "events", events.event(0, "source", events.Kind.EXPERIMENT_START, detail))
    for i in range(5, n - 20):
        feed(i)
    end = events.event(int(scan.stamp_ns[-1]) + 1_000_000, "source", events.Kind.EXPERIMENT_END,
                       detail)
    assert logic.on_message(key + "events", end) == []  # 20 samples still on their way
    for i in range(n - 20, n):
        feed(i)
    kinds = {c.suffix: p for c, p in out}
    assert set(kinds) == {ch.CALIBRATION.suffix, ch.EVENTS.suffix}
    fitted = decode_json(kinds[ch.EVENTS.suffix])
    assert fitted["type"] == events.Kind.CALIBRATION_FITTED
    live = from_dict(decode_json(kinds[ch.CALIBRATION.suffix]), "sim0")
    offline = calibrate(scan, NOMINAL, live.name)
    assert live.provenance["sha256"] == scan.digest() and live.provenance["samples"] == n
    for m in ("quadrature", "paper"):
        assert live.params(m) == offline.models[m].with_(source=live.name)
