"""The Rerun export (``monitor --rerun``, ``analyze --rerun``): the file is real -- every test
reads the ``.rrd`` back with the rerun-sdk's own reader (``rerun.chunk.RrdReader``) and checks
the values, in the display units the module documents (µm, mrad)."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from positioner.analysis import rerun_layout as rl
from positioner.analysis import rerun_view as rv
from positioner.datasets import channels
from positioner.datasets.codec import codec, encode_json
from positioner.datasets.mcap_io import RunWriter
from positioner.stage.params import NOMINAL, PITCH_M, PLATEN_SIZE_M

DATA = Path(__file__).parents[2] / "data"
AXES = ("x", "y", "z", "theta", "phi", "psi")
DISPLAY = np.array([1e6, 1e6, 1e6, 1e3, 1e3, 1e3])  # m -> µm, rad -> mrad


def read_rrd(path: Path) -> dict[str, dict[str, Any]]:
    """Entity path -> {"static": True if it has no temporal rows, "time_ns": int64 array,
    component: list of rows}, temporal rows sorted by time, from the rerun-sdk's reader. A
    series entity also has a static style chunk (SeriesLines); its components join the dict."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, Any]] = {}
    times: dict[str, list[np.ndarray]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        ent = out.setdefault(chunk.entity_path, {"static": True})
        if rl.TIMELINE in batch.schema.names:
            ent["static"] = False
            times[chunk.entity_path].append(
                batch.column(rl.TIMELINE).cast(pa.int64()).to_numpy())
        for name in batch.schema.names:
            if name not in (rl.TIMELINE, "rerun.controls.RowId", "log_time", "log_tick"):
                ent.setdefault(name, []).extend(batch.column(name).to_pylist())
    for name, parts in times.items():
        t = np.concatenate(parts)
        order = np.argsort(t, kind="stable")
        ent = out[name]
        ent["time_ns"] = t[order]
        for k, v in ent.items():
            if isinstance(v, list) and len(v) == len(t) and k.split(":")[0] != "SeriesLines":
                ent[k] = [v[i] for i in order]
    return out


def scalars(ent: dict[str, Any]) -> np.ndarray:
    return np.array([row[0] for row in ent["Scalars:scalars"]])


def series_entities(rrd: dict[str, dict[str, Any]], ent: str) -> dict[str, Any]:
    """The temporal part of a series entity (its static SeriesLines style is a separate
    chunk of the same entity)."""
    return rrd[f"/{ent}"]


def poses(rng: np.random.Generator, n: int) -> np.ndarray:
    scale = np.array([50e-3, 50e-3, 0.2e-3, 1e-3, 1e-3, 0.1])
    return rng.uniform(-1, 1, (n, 6)) * scale


# -- live: batches from synthetic arrays ---------------------------------------------------
def test_live_batches_read_back_as_the_input_in_display_units(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    n = 250
    t = 0.5 + 1e-3 * np.arange(n)
    truth, setpoint = poses(rng, n), poses(rng, n)
    estimate = truth + rng.normal(0, 5e-6, (n, 6))
    out = tmp_path / "live.rrd"
    with rv.RerunSink("live-test", save=out) as sink:
        sink.scene()
        for k in range(0, n, 37):  # the monitor's ~10-100 samples per call
            sl = slice(k, k + 37)
            sink.samples(t[sl], pose=truth[sl], setpoint=setpoint[sl], estimate=estimate[sl])
    rrd = read_rrd(out)
    want_ns = np.round(t * 1e9).astype(np.int64)
    for group, values in (("truth", truth), ("estimate", estimate), ("setpoint", setpoint),
                          ("error", setpoint - truth)):
        for k, axis in enumerate(AXES):
            ent = series_entities(rrd, f"{group}/{axis}")
            assert len(ent["Scalars:scalars"]) == n
            np.testing.assert_array_equal(ent["time_ns"], want_ns)
            np.testing.assert_allclose(scalars(ent), values[:, k] * DISPLAY[k], rtol=1e-12,
                                       atol=1e-9)
    assert sink.counts["truth"] == n and sink.counts["error"] == n


def test_platen_transform_is_decimated_to_50_hz_and_follows_the_pose(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    n = 250  # 0.500 ... 0.749 s: the 20 ms buckets 25 ... 37
    t = 0.5 + 1e-3 * np.arange(n)
    truth = poses(rng, n)
    out = tmp_path / "frames.rrd"
    with rv.RerunSink("frames", save=out) as sink:
        sink.scene()
        for k in range(0, n, 13):
            sink.samples(t[k:k + 13], pose=truth[k:k + 13])
    platen = read_rrd(out)[f"/{rl.PLATEN}"]
    t_ns = np.round(t * 1e9).astype(np.int64)
    first = np.flatnonzero(np.r_[True, np.diff(t_ns // 20_000_000) != 0])  # one per 20 ms
    assert len(first) == 13 and sink.counts["platen_frames"] == 13
    np.testing.assert_array_equal(platen["time_ns"], t_ns[first])
    translation = np.array([row[0] for row in platen["Transform3D:translation"]])
    want = truth[first][:, :3] + [0.0, 0.0, NOMINAL.z0_m]
    # Rerun stores transforms as float32: ~7 nm at 0.1 m, plenty for a picture (the series
    # above are float64 and exact)
    np.testing.assert_allclose(translation, want, rtol=0, atol=1e-8)
    quaternion = np.array([row[0] for row in platen["Transform3D:quaternion"]])
    p = truth[first]
    np.testing.assert_allclose(quaternion, rl.platen_quaternion(p[:, 3], p[:, 4], p[:, 5]),
                               atol=1e-7)  # stored as float32


def test_error_is_setpoint_minus_estimate_where_there_is_no_truth(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    n = 40
    t = 1e-3 * np.arange(n)
    estimate, setpoint = poses(rng, n), poses(rng, n)
    out = tmp_path / "rig.rrd"
    with rv.RerunSink("rig", save=out) as sink:
        sink.samples(t, setpoint=setpoint, estimate=estimate)
    rrd = read_rrd(out)
    assert "/truth/x" not in rrd
    np.testing.assert_allclose(scalars(rrd["/error/psi"]), (setpoint - estimate)[:, 5] * 1e3,
                               rtol=1e-12)
    assert len(rrd[f"/{rl.PLATEN}"]["Transform3D:translation"]) == 2  # 0-19 ms, 20-39 ms


def test_scene_logs_the_magnet_matrix_pitch_grid_and_platen_statically(tmp_path: Path) -> None:
    out = tmp_path / "scene.rrd"
    with rv.RerunSink("scene", save=out) as sink:
        sink.scene(NOMINAL)
    rrd = read_rrd(out)
    matrix = rrd["/world/magnet_matrix"]
    assert matrix["static"]
    # Table I: magnet matrix 304.8 x 304.8 mm
    assert matrix["Boxes3D:half_sizes"][0][0][:2] == pytest.approx([0.1524, 0.1524])
    body = rrd["/world/platen/body"]
    # Section II: platen 170.18 x 152.40 x 53.34 mm
    assert body["Boxes3D:half_sizes"][0][0] == pytest.approx([s / 2 for s in PLATEN_SIZE_M])
    strips = rrd["/world/magnet_matrix/pitch_grid"]["LineStrips3D:strips"][0]
    xs = sorted({round(s[0][0], 9) for s in strips if s[0][0] == s[1][0]})  # lines x = const
    # Table I: pitch l = 50.977 mm, lines through the field origin x = 0
    assert np.diff(xs) == pytest.approx(PITCH_M, rel=1e-6)
    assert 0.0 in xs and len(xs) == 5  # -2l ... 2l inside +-152.4 mm
    sensors = rrd["/world/platen/hall_sensors"]
    assert sensors["Points3D:labels"][0] == ["A", "B", "C"]
    from rerun.chunk import RrdReader

    assert RrdReader(out).blueprints(), "the default layout travels with the file"


# -- the file on disk ----------------------------------------------------------------------
def test_data_goes_to_a_part_file_renamed_only_on_close(tmp_path: Path) -> None:
    out = tmp_path / "run.rrd"
    sink = rv.RerunSink("part", save=out, batch_s=0.0)
    sink.samples(np.array([0.0, 1e-3]), estimate=np.zeros((2, 6)))
    sink.rec.flush()
    assert not out.exists() and sink.part_path is not None and sink.part_path.exists()
    assert sink.close() == out
    assert out.exists() and not sink.part_path.exists()
    assert sink.close() == out  # idempotent
    with pytest.raises(ValueError, match="closed"):
        sink.samples(np.array([2e-3]), estimate=np.zeros((1, 6)))
    assert len(read_rrd(out)["/estimate/x"]["Scalars:scalars"]) == 2


def test_an_exception_leaves_the_part_file_and_not_the_final_name(tmp_path: Path) -> None:
    out = tmp_path / "run.rrd"
    with pytest.raises(RuntimeError, match="boom"), rv.RerunSink("x", save=out) as sink:
        sink.samples(np.array([0.0]), estimate=np.zeros((1, 6)))
        raise RuntimeError("boom")
    assert not out.exists() and Path(f"{out}.part").exists()


def test_ctrl_c_ends_a_live_view_with_a_complete_file(tmp_path: Path) -> None:
    out = tmp_path / "live.rrd"
    with pytest.raises(KeyboardInterrupt), rv.RerunSink("x", save=out) as sink:
        sink.samples(np.array([0.0, 1e-3]), estimate=np.zeros((2, 6)))  # held, not yet sent
        raise KeyboardInterrupt
    assert out.exists() and not Path(f"{out}.part").exists()
    assert len(read_rrd(out)["/estimate/z"]["Scalars:scalars"]) == 2


def test_a_save_path_in_a_missing_directory_is_a_one_line_error(tmp_path: Path) -> None:
    out = tmp_path / "nope" / "run.rrd"
    with pytest.raises(ValueError, match=r"directory .*nope does not exist") as e:
        rv.RerunSink("x", save=out)
    assert "\n" not in str(e.value)
    assert not out.parent.exists()
    with pytest.raises(ValueError, match="is a directory"):
        rv.RerunSink("x", save=tmp_path)
    with pytest.raises(ValueError, match="spawn=True, connect=URL or save=PATH"):
        rv.RerunSink("x")


def test_bad_sample_shapes_are_refused(tmp_path: Path) -> None:
    with rv.RerunSink("x", save=tmp_path / "x.rrd") as sink:
        with pytest.raises(ValueError, match=r"estimate must have shape \(3, 6\)"):
            sink.samples(np.zeros(3), estimate=np.zeros((3, 5)))
        with pytest.raises(ValueError, match="seconds"):
            sink.samples(np.arange(3), estimate=np.zeros((3, 6)))


def test_spawn_without_a_viewer_binary_is_a_one_line_error(monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    monkeypatch.setattr(rv, "viewer_executable", lambda: None)
    with pytest.raises(rv.ViewerError, match="no `rerun` executable") as e:
        rv.RerunSink("x", spawn=True)
    assert "\n" not in str(e.value) and isinstance(e.value, OSError)


@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="X11/Wayland")
def test_spawn_without_a_display_is_a_one_line_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(rv, "viewer_executable", lambda: "/usr/bin/true")
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(rv.ViewerError, match="no display.*--rerun-save") as e:
        rv.RerunSink("x", spawn=True)
    assert "\n" not in str(e.value)


# -- the rotation convention ---------------------------------------------------------------
def test_platen_rotation_agrees_with_stage_geometry_to_first_order() -> None:
    from positioner.stage.geometry import lever, lift

    rng = np.random.default_rng(4)
    theta, phi = rng.uniform(-2e-3, 2e-3, 50), rng.uniform(-2e-3, 2e-3, 50)
    psi = rng.uniform(-math.radians(9.3), math.radians(9.3), 50)  # Section V: 18.6 deg
    q = rl.platen_quaternion(theta, phi, psi)
    px, py = 0.085, -0.076  # a platen corner
    for i in range(50):
        x, y, z, w = q[i]
        rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        world = rot @ [px, py, 0.0]
        rx, ry = lever.py_func(math.cos(psi[i]), math.sin(psi[i]), px, py)
        assert world[:2] == pytest.approx([rx, ry], abs=1e-6)  # tilts move x, y at 2nd order
        assert world[2] == pytest.approx(lift.py_func(0.0, theta[i], phi[i], rx, ry), abs=1e-6)


# -- a whole recording ---------------------------------------------------------------------
def _write_mcap(path: Path, n: int, *, truth: bool = True,
                chunk_size: int = 4 * 1024 * 1024) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(5)
    stamps = 1_000_000 * np.arange(n, dtype=np.int64)
    true_pose, est = poses(rng, n), poses(rng, n)
    sp = np.zeros((n, 6))
    sp[n // 2:, 0] = 100e-6  # Section V: a 100 µm x step
    key = {c: channels.key("sim0", c) for c in (channels.TRUTH, channels.ESTIMATE,
                                                 channels.SETPOINT, channels.EVENTS)}
    with RunWriter(path, fsync=False, chunk_size=chunk_size) as w:
        ids = {c: w.channel(k, c.message) for c, k in key.items()
               if truth or c is not channels.TRUTH}
        w.write(ids[channels.EVENTS], encode_json({
            "stamp_ns": 0, "node": "source", "type": "experiment_start",
            "detail": {"name": "step-x", "description": "a 100 um step"}}), 0)
        for i in range(n):
            s = int(stamps[i])
            if truth:
                w.write(ids[channels.TRUTH], codec("TruthPose").pack(
                    s, i, *true_pose[i], [0.0] * 6), s, sequence=i)
            w.write(ids[channels.ESTIMATE], codec("EstimatePose").pack(
                s, i, *est[i], 0, 0, 0, 0, 0.0), s + 300, sequence=i)
            if i >= 3:  # the setpoint channel starts late: the error needs both
                w.write(ids[channels.SETPOINT], codec("SetpointPose").pack(s, i, *sp[i]),
                        s + 400, sequence=i)
        w.write(ids[channels.EVENTS], encode_json({
            "stamp_ns": int(stamps[-1]), "node": "source", "type": "fault",
            "detail": {"why": "test"}}), int(stamps[-1]))
    return {"stamps": stamps, "truth": true_pose, "estimate": est, "setpoint": sp}


def test_export_recording_writes_every_channel_and_reads_back(tmp_path: Path) -> None:
    n = 120
    src = _write_mcap(tmp_path / "run.mcap", n)
    calls: list[tuple[float, float]] = []
    out = tmp_path / "run.rrd"
    counts = rv.export_recording(tmp_path / "run.mcap", out,
                                 progress=lambda d, t: calls.append((d, t)))
    assert counts == {"truth": n, "estimate": n, "setpoint": n - 3, "error": n - 3,
                      "platen_frames": 6, "events": 2}
    assert calls[-1][0] == calls[-1][1] and len(calls) >= 2
    rrd = read_rrd(out)
    np.testing.assert_array_equal(rrd["/truth/x"]["time_ns"], src["stamps"])  # exact ns
    np.testing.assert_allclose(scalars(rrd["/truth/x"]), src["truth"][:, 0] * 1e6, rtol=1e-12)
    np.testing.assert_allclose(scalars(rrd["/estimate/theta"]), src["estimate"][:, 3] * 1e3,
                               rtol=1e-12)
    np.testing.assert_array_equal(rrd["/error/x"]["time_ns"], src["stamps"][3:])
    np.testing.assert_allclose(scalars(rrd["/error/x"]),
                               (src["setpoint"] - src["truth"])[3:, 0] * 1e6, rtol=1e-9,
                               atol=1e-9)
    assert len(rrd[f"/{rl.PLATEN}"]["Transform3D:translation"]) == 6  # 120 ms at 50 Hz
    events = rrd["/events"]
    assert events["TextLog:text"][0] == ["source: experiment_start step-x"]
    assert events["TextLog:level"][1] == ["ERROR"]  # a fault
    assert not Path(f"{out}.part").exists()


def test_export_without_truth_uses_the_estimate_for_the_error(tmp_path: Path) -> None:
    n = 30
    src = _write_mcap(tmp_path / "rig.mcap", n, truth=False)
    counts = rv.export_recording(tmp_path / "rig.mcap", tmp_path / "rig.rrd")
    assert counts["truth"] == 0 and counts["error"] == n - 3
    rrd = read_rrd(tmp_path / "rig.rrd")
    np.testing.assert_allclose(scalars(rrd["/error/y"]),
                               (src["setpoint"] - src["estimate"])[3:, 1] * 1e6, rtol=1e-9)


def test_export_of_the_golden_file_skips_absent_channels(tmp_path: Path) -> None:
    counts = rv.export_recording(DATA / "golden-small.mcap", tmp_path / "golden.rrd")
    # golden-small.json: 6 estimate samples, 2 events, no truth, no setpoint
    assert counts == {"truth": 0, "estimate": 6, "setpoint": 0, "error": 0,
                      "platen_frames": 1, "events": 2}
    rrd = read_rrd(tmp_path / "golden.rrd")
    np.testing.assert_allclose(scalars(rrd["/estimate/x"]), 1e6 * 0.5 * np.arange(6))
    assert "/setpoint/x" not in rrd and "/error/x" not in rrd


def test_export_of_a_bad_file_is_a_clear_error_and_writes_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP file"):
        rv.export_recording(bad, tmp_path / "bad.rrd")
    assert list(tmp_path.iterdir()) == [bad]


def test_export_of_a_real_in_process_run_matches_the_recording(tmp_path: Path) -> None:
    from positioner.datasets.reader import Recording
    from positioner.launch.inprocess import run_in_process
    from positioner.run.config import RunSpec

    mcap = tmp_path / "hold.mcap"
    run_in_process(RunSpec("hold", duration_s=0.3, out=mcap))
    counts = rv.export_recording(mcap, tmp_path / "hold.rrd")
    with Recording(mcap) as rec:
        truth = rec.read(channels.key("sim0", channels.TRUTH))
        sp = rec.read(channels.key("sim0", channels.SETPOINT))
        n_events = len(rec.json(channels.key("sim0", channels.EVENTS)))
    n = truth["stamp_ns"].size
    assert n == 300 and counts["truth"] == counts["estimate"] == counts["error"] == n
    assert counts["events"] == n_events and counts["platen_frames"] == 15  # 0.3 s at 50 Hz
    rrd = read_rrd(tmp_path / "hold.rrd")
    np.testing.assert_array_equal(rrd["/truth/x"]["time_ns"], truth["stamp_ns"])
    np.testing.assert_allclose(scalars(rrd["/truth/y"]), truth["y"] * 1e6, rtol=1e-12)
    np.testing.assert_allclose(scalars(rrd["/error/psi"]), (sp["psi"] - truth["psi"]) * 1e3,
                               rtol=1e-9, atol=1e-12)


# -- a long recording, a few chunks at a time (issue 17 item 6) -----------------------------
def test_the_envelope_keeps_each_groups_extremes_in_order_and_the_series_when_every_is_2(
) -> None:
    from positioner.analysis.rerun_windowed import _Series, envelope

    rng = np.random.default_rng(8)
    n = 1003
    t = 1_000_000 * np.arange(n, dtype=np.int64)
    v = rng.normal(0, 1, (n, 6))
    for every in (1, 2):  # nothing to drop: the series itself
        tt, vv = envelope(t, v, every)
        np.testing.assert_array_equal(tt, t)
        np.testing.assert_array_equal(vv, v)
    every = 10
    tt, vv = envelope(t, v, every)
    groups = math.ceil(n / every)
    assert tt.size == 2 * groups  # the last group (3 rows) a pair too
    assert envelope(t[:-2], v[:-2], every)[0].size == 2 * groups - 1  # a last of 1 row: itself
    for g in range(groups - 1):
        rows = v[g * every:(g + 1) * every]
        np.testing.assert_array_equal(tt[2 * g:2 * g + 2], [t[g * every], t[g * every + every - 1]])
        pair = vv[2 * g:2 * g + 2]
        np.testing.assert_array_equal(pair.min(axis=0), rows.min(axis=0))
        np.testing.assert_array_equal(pair.max(axis=0), rows.max(axis=0))
        first_is_min = rows.argmin(axis=0) <= rows.argmax(axis=0)  # the order they came in
        np.testing.assert_array_equal(pair[0], np.where(first_is_min, rows.min(axis=0),
                                                        rows.max(axis=0)))
    # fed in uneven batches, the same envelope
    s, parts = _Series(every), []
    at = 0
    for size in (1, 17, 300, 5, 680):
        parts.append(s.add(t[at:at + size], v[at:at + size]))
        at += size
    parts.append(s.end())
    np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), tt)
    np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), vv)


def _long(monkeypatch: pytest.MonkeyPatch, pairs: int) -> None:
    from positioner.analysis import rerun_windowed, windowed
    from positioner.datasets import reader as rd

    monkeypatch.setattr(windowed, "LONG_SAMPLES", 300)  # the file is "long"
    monkeypatch.setattr(rd, "BATCH_BYTES", 40_000)  # read in many batches
    monkeypatch.setattr(rerun_windowed, "ENVELOPE_PAIRS", pairs)


def test_a_long_recording_in_windows_exports_the_whole_series_when_it_keeps_every_sample(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    n = 2000
    _write_mcap(tmp_path / "run.mcap", n, chunk_size=30_000)
    whole_counts = rv.export_recording(tmp_path / "run.mcap", tmp_path / "whole.rrd")
    whole = read_rrd(tmp_path / "whole.rrd")
    _long(monkeypatch, pairs=10 * n)  # every = 1
    calls: list[tuple[float, float]] = []
    counts = rv.export_recording(tmp_path / "run.mcap", tmp_path / "windows.rrd",
                                 progress=lambda d, t: calls.append((d, t)))
    assert counts == {**whole_counts, "decimation": 1}
    assert calls[-1][0] == calls[-1][1] and len(calls) > 4  # a step per batch
    got = read_rrd(tmp_path / "windows.rrd")
    assert got.keys() == whole.keys()
    for name, ent in whole.items():
        if ent["static"]:
            continue
        np.testing.assert_array_equal(got[name]["time_ns"], ent["time_ns"], err_msg=name)
        for k, v in ent.items():
            if k.startswith(("Scalars", "Transform3D")):
                np.testing.assert_allclose(np.array(got[name][k], dtype=float),
                                           np.array(v, dtype=float), rtol=1e-12, err_msg=name)
            elif k.startswith("TextLog"):
                assert got[name][k] == v


def test_a_long_recording_in_windows_is_decimated_to_its_envelope_and_says_so(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    n = 2000
    src = _write_mcap(tmp_path / "run.mcap", n, chunk_size=30_000)
    _long(monkeypatch, pairs=100)  # every = 20
    counts = rv.export_recording(tmp_path / "run.mcap", tmp_path / "env.rrd")
    assert counts["decimation"] == 20
    assert counts["truth"] == counts["estimate"] == 2 * n // 20
    assert counts["platen_frames"] == 100  # 2 s at 50 Hz, from every sample as before
    assert counts["events"] == 3  # the two of the recording and the note
    rrd = read_rrd(tmp_path / "env.rrd")
    note = rrd["/events"]["TextLog:text"][0][0]
    assert "min and max of every 20 samples" in note
    for k, axis in enumerate(AXES):
        got = scalars(rrd[f"/truth/{axis}"]).reshape(-1, 2)
        want = src["truth"][:, k].reshape(-1, 20) * DISPLAY[k]
        np.testing.assert_allclose(got.min(axis=1), want.min(axis=1), rtol=1e-12)
        np.testing.assert_allclose(got.max(axis=1), want.max(axis=1), rtol=1e-12)
    err = scalars(rrd["/error/x"])  # setpoint - truth of the 1997 joined samples
    want = (src["setpoint"] - src["truth"])[3:, 0] * 1e6
    assert err.max() == pytest.approx(want.max(), rel=1e-9)
    assert err.min() == pytest.approx(want.min(), rel=1e-9)
    assert counts["error"] == 2 * (1997 // 20) + 2  # 99 whole groups and a last of 17
