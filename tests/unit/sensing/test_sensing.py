"""Decoders: voltages -> pose. Ideal forward models of the stage feed the decoders; the
quadrature decoder must invert them exactly, the paper's decoder (Section III) is exact only
on a field without harmonics, and both count pitches over a multi-pitch move."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from support import exact_params

from positioner.sensing.common import S_ANGLES, vertical
from positioner.sensing.decoder import PaperDecoder, QuadratureDecoder
from positioner.sensing.paper import section_angle
from positioner.sensing.params import DecoderParams, channel_amplitude_v, datasheet
from positioner.stage.geometry import point_gaps_many
from positioner.stage.harmonics import harmonic_amplitudes
from positioner.stage.params import NOMINAL, PITCH_M, RigParams
from positioner.stage.sensors import HallModel, LaserModel

# eq. 1: a pair in exact quadrature sits (1/4 + n/2) pitch apart; n = 2 along x, n = 3 along y
# (the paper's AB = 63.5 mm is 1.2457 pitch, AC = 88.9 mm is 1.744: close to these).
_AB, _AC = 1.25 * PITCH_M, 1.75 * PITCH_M
QUADRATURE_POINTS = ((-_AB / 2, -_AC / 2), (_AB / 2, -_AC / 2), (-_AB / 2, _AC / 2))


def _models(rig: RigParams) -> tuple[HallModel, LaserModel]:
    return HallModel(rig), LaserModel(rig)


def _track(decoder, rig: RigParams, path: np.ndarray) -> np.ndarray:
    """Decode ideal readings along a path of poses (N, 6); returns the errors (N, 6)."""
    hall, laser = _models(rig)
    errs = np.empty_like(path)
    for k, pose in enumerate(path):
        errs[k] = decoder.decode(hall.volts(pose), laser.distances(pose)).pose - pose
    return errs


def _x_sweep(start: np.ndarray, distance: float, n: int) -> np.ndarray:
    path = np.tile(start, (n, 1))
    path[:, 0] += np.linspace(0.0, distance, n)
    return path


def test_quadrature_decoder_tracks_random_slow_paths_exactly() -> None:
    rig = NOMINAL
    rng = np.random.default_rng(2010)
    for _ in range(4):
        # within travel (limits.py: Section V x +-110 mm, y +-100 mm, psi 18.6 deg range)
        start = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.09, 0.09),
                          rng.uniform(-2e-4, 2e-4), rng.uniform(-1e-3, 1e-3),
                          rng.uniform(-1e-3, 1e-3), rng.uniform(-0.15, 0.15)])
        # slow: ~8 um per 1 ms sample per axis, Section V's 8 mm/s scanning velocity
        steps = rng.normal(size=(150, 6)) * np.array([8e-6, 8e-6, 1e-6, 5e-6, 5e-6, 2e-5])
        path = start + np.cumsum(steps, axis=0)
        dec = QuadratureDecoder(exact_params(rig), start_pose=start)
        err = _track(dec, rig, path)
        assert np.max(np.abs(err[:, :2])) < 0.1e-6  # brief: < 0.1 um in x, y
        assert np.max(np.abs(err[:, 5])) < 1e-6  # < 1 urad in psi
        # z and tilts come from the lasers, solved with the previous sample's psi: a
        # one-sample lag that costs ~dpsi * tilt (0.2 urad here), inside the same bounds
        assert np.max(np.abs(err[:, 2])) < 0.1e-6
        assert np.max(np.abs(err[:, 3:5])) < 1e-6


def test_quadrature_decoder_keeps_up_at_the_maximum_velocity() -> None:
    rig = NOMINAL
    start = np.array([0.01, 0.02, 0.0, 0.0, 0.0, 0.05])
    # Section V, Fig. 7: maximum velocity 0.3 m/s (300 um per 1 ms sample) reached at
    # 3.6 m/s^2, the stage's acceleration; then 120 samples at full speed
    t = np.arange(220) * 1e-3
    t_acc = 0.3 / 3.6
    x = np.where(t < t_acc, 0.5 * 3.6 * t**2, 0.5 * 3.6 * t_acc**2 + 0.3 * (t - t_acc))
    path = np.tile(start, (len(t), 1))
    path[:, 0] += x
    err = _track(QuadratureDecoder(exact_params(rig), start_pose=start), rig, path)
    assert np.max(np.abs(err[:, 0])) < 1e-6  # well under Section V's 10 um resolution
    assert np.max(np.abs(err[:, 5])) < 10e-6


def test_paper_decoder_is_exact_without_harmonics_in_quadrature_geometry() -> None:
    rig = NOMINAL.with_(harmonics=(1,), sensor_points_m=QUADRATURE_POINTS)
    start = np.array([0.01, -0.02, 0.0, 0.0, 0.0, 0.0])
    path = _x_sweep(start, PITCH_M, 300)
    path[:, 1] += np.linspace(0.0, 0.5 * PITCH_M, 300)
    err = _track(PaperDecoder(exact_params(rig), start_pose=start), rig, path)
    assert np.max(np.abs(err[:, :2])) < 1e-9
    assert np.max(np.abs(err[:, 5])) < 1e-9
    # a wandering psi (1e-5 rad per sample) only adds a tracking lag: the weak prior on the
    # last psi (paper.py, for where neither triangle sees psi) holds back a fraction of a
    # sample's change; well under a micrometre
    rng = np.random.default_rng(6)
    path[:, 5] += np.cumsum(rng.normal(size=300)) * 1e-5
    err = _track(PaperDecoder(exact_params(rig), start_pose=start), rig, path)
    assert np.max(np.abs(err[:, :2])) < 0.5e-6
    assert np.max(np.abs(err[:, 5])) < 5e-6  # half of one sample's change


@pytest.mark.parametrize("psi", [0.05, 0.1, 0.15, -0.1, -0.15])
def test_paper_psi_has_the_small_angle_bias_of_eq_8(psi: float) -> None:
    """Eq. 8 reads psi = atan((dA - dB)/AB), but for a rigid platen dA - dB = AB sin(psi),
    so even on a harmonic-free field the decoded psi is atan(sin psi): 0.5 mrad short at
    0.1 rad, 2 mrad at the 9.3 deg end of travel (Section V, 18.6 deg range). This documents
    that the paper's formula, faithfully implemented, is only first-order exact."""
    rig = NOMINAL.with_(harmonics=(1,))
    hall, laser = _models(rig)
    pose = np.array([0.01, -0.02, 0.0, 0.0, 0.0, psi])
    dec = PaperDecoder(exact_params(rig), start_pose=pose)
    for _ in range(5):  # hold still: let the psi refinement settle
        out = dec.decode(hall.volts(pose), laser.distances(pose))
    bias = math.atan(math.sin(psi)) - psi  # eq. 8 applied to the exact rigid-body geometry
    assert abs(bias) > 5e-5
    assert 0.7 < (out.pose[5] - psi) / bias < 1.5


def _pitch_rms(decoder_cls, rig: RigParams) -> np.ndarray:
    start = np.zeros(6)
    err = _track(decoder_cls(exact_params(rig), start_pose=start), rig,
                 _x_sweep(start, PITCH_M, 400))
    return np.sqrt(np.mean(err ** 2, axis=0))


def test_harmonics_give_the_paper_decoder_large_cyclic_error_not_the_quadrature_one() -> None:
    """The "better decoder" claim (DESIGN.md 5 and 7): with the matrix's 5th and 9th harmonics
    the harmonic-blind paper decoder has hundreds of um of cyclic error over a pitch; the
    quadrature decoder, which models them, stays below 1 um."""
    rig = NOMINAL
    paper = _pitch_rms(PaperDecoder, rig)
    quad = _pitch_rms(QuadratureDecoder, rig)
    assert paper[0] > 100e-6  # DESIGN.md 5: "hundreds of um of cyclic error" (naive decoder)
    assert quad[0] < 1e-6 and quad[1] < 1e-6  # DESIGN.md 7: go past the paper
    # and the harmonics are the cause: the same rig without them leaves the paper's exact
    no_h = _pitch_rms(PaperDecoder, rig.with_(harmonics=(1,)))
    assert no_h[0] < 1e-9 and no_h[1] < 1e-9


@pytest.mark.parametrize("decoder_cls", [
    QuadratureDecoder,
    PaperDecoder,
])
def test_multi_pitch_tracking_counts_three_pitches(decoder_cls) -> None:
    rig = NOMINAL
    start = np.array([-0.06, 0.004, 0.0, 0.0, 0.0, 0.0])
    dec = decoder_cls(exact_params(rig), start_pose=start)
    hall, laser = _models(rig)
    first = dec.decode(hall.volts(start), laser.distances(start))
    path = _x_sweep(start, 3 * PITCH_M, 1200)  # ~130 um per sample: a slow move
    for pose in path:
        out = dec.decode(hall.volts(pose), laser.distances(pose))
    assert out.pitch_x - first.pitch_x == 3  # Section III: counting over multiple pitches
    assert out.pitch_y == first.pitch_y
    # the decoded position is within its cyclic error of the truth (DESIGN.md 5: hundreds of
    # um for a harmonic-blind decoder; 2 mm is generous), and psi did not run away
    assert abs(out.pose[0] - path[-1][0]) < 2e-3
    assert abs(out.pose[5]) < 0.05


def test_lasers_decode_inverts_the_laser_gaps() -> None:
    """Each laser at platen point p reads z0 + z + r_y theta - r_x phi, r = R(psi) p (small
    tilts): three readings give (z, theta, phi) back; and the stage's laser model reads that."""
    rng = np.random.default_rng(8)
    pts = np.array(NOMINAL.laser.points_m)
    for _ in range(20):
        z, th, ph = rng.uniform(-1, 1, 3) * np.array([3e-4, 1e-3, 1e-3])
        psi = rng.uniform(-0.16, 0.16)
        c, s = math.cos(psi), math.sin(psi)
        gaps = np.array([2.3e-3 + z + (s * px + c * py) * th - (c * px - s * py) * ph
                         for px, py in pts])
        got = vertical(pts, 2.3e-3, gaps, psi)
        assert got[3] and np.allclose(got[:3], (z, th, ph), rtol=0, atol=1e-15)
        pose = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), z, th, ph, psi])
        np.testing.assert_allclose(LaserModel(NOMINAL).distances(pose), gaps, atol=1e-18)


def test_point_gaps_are_each_sensors_gap_of_the_small_tilt_geometry() -> None:
    """The gaps the decoders and the calibration fits use (``stage.geometry.point_gaps``): a
    sensor at platen point p, resting at its own gap, sits z + r_y theta - r_x phi higher for
    r = R(psi) p (small tilts)."""
    rng = np.random.default_rng(9)
    pts = np.array(NOMINAL.sensor_points_m)
    rest = 2.3e-3 + np.array([1.1e-3, 2.0e-3, 1.6e-3])
    ztp = rng.uniform(-1, 1, (50, 3)) * np.array([3e-4, 1e-3, 1e-3])
    psi = rng.uniform(-0.16, 0.16, 50)
    c, s = np.cos(psi)[:, None], np.sin(psi)[:, None]
    rx, ry = c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1]
    want = rest + ztp[:, 0:1] + ry * ztp[:, 1:2] - rx * ztp[:, 2:3]
    np.testing.assert_allclose(point_gaps_many(rest, ztp, psi, pts), want, rtol=0, atol=1e-18)


def test_channel_amplitude_is_what_the_simulated_sensor_reads() -> None:
    """The Hall amplitude model: Table II's 400 mV/T times the channel's gain times the
    field's fundamental b1 e^(-gamma1 gap) at the sensor's gap. A rig whose field is its
    fundamental alone reads offset + that amplitude where A_x's wave peaks; the datasheet's
    omega (eq. 2) is its reciprocal at the reference gap."""
    hall = replace(NOMINAL.hall, gains=(1.02, 0.99, 1.0, 1.01, 0.98, 1.03))
    rig = NOMINAL.with_(harmonics=(1,), hall=hall)
    gap_a = rig.z0_m + rig.hall.height_offsets_m[0]
    b1 = harmonic_amplitudes(rig.mu0_ms_t, (1,))[0]
    amp = channel_amplitude_v(rig, gap_a, np.asarray(rig.hall.gains))
    assert amp[0] == pytest.approx(0.400 * 1.02 * b1 * math.exp(-rig.gamma1 * gap_a),
                                   rel=1e-14)  # Table II: 400 mV/T
    ax = rig.sensor_points_m[0][0]
    pose = np.array([PITCH_M / 4 - ax + rig.field_origin_m[0], 0.0, 0.0, 0.0, 0.0, 0.0])
    v = HallModel(rig).volts(pose)  # A_x at theta = pi/2
    assert v[0] - rig.hall.offsets_v[0] == pytest.approx(amp[0], rel=1e-12)
    p = datasheet(NOMINAL)
    assert p.omega == (1.0 / float(channel_amplitude_v(NOMINAL, p.gap_ref_m)),) * 6


def test_paper_decoders_tracked_angles_are_gamma1_times_each_axis_place() -> None:
    """The angles the paper's decoder tracks (x of A, y of A, y of B, x of C) at a pose are
    gamma1 (w - w0), w the sensor's world coordinate along that axis (x + R(psi) p): homing
    sets them, and the calibration fits read them at many poses at once."""
    p = exact_params(NOMINAL)
    dec = PaperDecoder(p)
    rng = np.random.default_rng(10)
    xyp = np.column_stack([rng.uniform(-0.1, 0.1, (20, 2)), rng.uniform(-0.16, 0.16, 20)])
    got = dec.tracked_angles(xyp)
    for (x, y, psi), angles in zip(xyp, got):
        c, s = math.cos(psi), math.sin(psi)
        want = []
        for k, axis in ((0, 0), (0, 1), (1, 1), (2, 0)):
            px, py = p.sensor_points_m[k]
            w = x + c * px - s * py - p.field_origin_m[0] if axis == 0 else \
                y + s * px + c * py - p.field_origin_m[1]
            want.append(p.gamma1 * w)
        np.testing.assert_allclose(angles, want, rtol=0, atol=1e-12)
        dec.reset(np.array([x, y, 0.0, 0.0, 0.0, psi]))
        np.testing.assert_array_equal(dec.state[S_ANGLES:S_ANGLES + 4], angles)


def test_section_angle_recovers_the_electrical_angle() -> None:
    # eqs. 6-7 with alpha = 1, beta = 0: the angle from the sensitive-interval sensor
    for a in np.linspace(-math.pi + 1e-6, math.pi, 97):
        ang, section = section_angle(math.sin(a), math.cos(a), np.ones(8), np.zeros(8))
        assert math.remainder(ang - a, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        assert section == int((a % (2 * math.pi)) // (math.pi / 4))  # 8 sections per pitch


@pytest.mark.parametrize("decoder_cls", [QuadratureDecoder, PaperDecoder])
@pytest.mark.parametrize("hall_v, laser_m", [
    (np.array([0.01] * 5 + [np.nan]), np.full(3, 2.3e-3)),
    (np.full(6, 0.01), np.array([2.3e-3, np.inf, 2.3e-3])),
    (np.full(5, 0.01), np.full(3, 2.3e-3)),
    (np.full(6, 0.01), np.full(2, 2.3e-3)),
])
def test_bad_readings_raise(decoder_cls, hall_v, laser_m) -> None:
    dec = decoder_cls(exact_params(NOMINAL))
    before = dec.pose.copy()
    with pytest.raises(ValueError):
        dec.decode(hall_v, laser_m)
    np.testing.assert_array_equal(dec.pose, before)  # a refused reading leaves the state


@pytest.mark.parametrize("changes", [
    {"omega": (1.0,) * 5},
    {"omega": (1.0,) * 5 + (0.0,)},
    {"omega": (1.0,) * 5 + (math.nan,)},
    {"offset_v": (0.0,) * 7},
    {"sensor_rotation_rad": (0.0,) * 2},
    {"sensor_height_offset_m": (2e-3, 2e-3)},
    {"sensor_height_offset_m": (2e-3, -1e-3, 2e-3)},
    {"offset_v": (math.inf,) + (0.0,) * 5},
    {"harmonics": (3, 9)},
    {"sensor_points_m": ((0.0, 0.0),) * 2},
    {"laser_points_m": ()},
    {"alpha": (1.0,) * 7},
    {"beta": (0.0,) * 9},
    {"harmonic_ratio": (0.1,)},
    {"gamma1": 12.325},  # Table I value in the wrong unit (1/dm)
    {"gamma1": math.nan},
])
def test_decoder_params_check_refuses_malformed_records(changes) -> None:
    good = exact_params(NOMINAL)
    good.check()
    bad = good.with_(**changes)
    with pytest.raises(ValueError):
        bad.check()
    with pytest.raises(ValueError):
        QuadratureDecoder(bad)


def test_exact_params_match_the_rig() -> None:
    p: DecoderParams = exact_params(NOMINAL)
    assert p.gamma1 == pytest.approx(123.25, abs=0.01)  # Table I
    assert p.offset_v == NOMINAL.hall.offsets_v
    # omega_j (eq. 2) scales the channel's fundamental to 1: check at a peak of A_x
    hall = HallModel(NOMINAL.with_(harmonics=(1,)))
    ax = NOMINAL.sensor_points_m[0][0]
    pose = np.array([PITCH_M / 4 - ax, 0.0, 0.0, 0.0, 0.0, 0.0])  # A_x at theta = pi/2
    v = hall.volts(pose)
    assert p.omega[0] * (v[0] - p.offset_v[0]) == pytest.approx(1.0, rel=1e-12)


def test_paper_decoder_switching_sensors_does_not_jump() -> None:
    """Section III: "a sensor switching is required at every quarter pitch". With the field's
    harmonics the two sensors of a pair disagree at the switching point; the decoder must not
    pass that disagreement on as a jump (it would kick the loop): on a slow, smooth move across
    several switching points the decoded increments stay close to the true ones."""
    rig = NOMINAL  # harmonics 1, 5, 9 (DESIGN.md section 5)
    start = np.array([-0.02, 0.003, 0.0, 0.0, 0.0, 0.0])
    dec = PaperDecoder(exact_params(rig), start_pose=start)
    hall, laser = _models(rig)
    path = _x_sweep(start, PITCH_M, 2000)  # one pitch: four switching points, ~25 um a sample
    out = np.array([dec.decode(hall.volts(p), laser.distances(p)).pose[0] for p in path])
    steps = np.diff(out)
    true_step = PITCH_M / 1999
    # the harmonic-blind decoder's slope varies (cyclic error), but nowhere by a jump: no
    # increment beyond twice the true one (a switch without the carried offset jumps by
    # hundreds of micrometres)
    assert np.all(np.abs(steps) < 2.0 * true_step), np.abs(steps).max() / true_step


def _rotate_psi_path(step: int = 2) -> np.ndarray:
    """The reference poses of the shipped rotate-psi experiment (Fig. 6(a)), every ``step`` ms."""
    from positioner.run.experiments import load_experiment

    exp = load_experiment("rotate-psi")
    t = np.arange(0.0, exp.duration_s, step * 1e-3)
    return exp.trajectory().sample(t)[0]


def _wave_angles(rig: RigParams, pose: np.ndarray) -> np.ndarray:
    """Electrical angles of the channels A_y, B_y, C_x at a pose (field origin at 0)."""
    pts = np.asarray(rig.sensor_points_m)
    c, s = math.cos(pose[5]), math.sin(pose[5])
    wx = pose[0] + c * pts[:, 0] - s * pts[:, 1]
    wy = pose[1] + s * pts[:, 0] + c * pts[:, 1]
    return rig.gamma1 * np.array([wy[0], wy[1], wx[2]])


def _from_zero_crossing(a: np.ndarray) -> np.ndarray:
    return np.abs((a + math.pi / 2) % math.pi - math.pi / 2)


def test_rotate_psi_turns_where_eq_8_keeps_its_sensitivity() -> None:
    """Why rotate-psi turns at y = -6.53 mm: eq. 8 reads psi from A's and B's y channels. At
    home, B's channel and C's x channel both reach a wave peak (no slope) near +9 deg, where
    neither triangle sees psi; at the experiment's centre A and B stay near a
    zero crossing (0.75 rad) over the whole 18.6 deg (Section V)."""
    rig = NOMINAL
    home = _wave_angles(rig, np.array([0, 0, 0, 0, 0, math.radians(9.0)]))
    assert np.all(_from_zero_crossing(home[1:]) > math.pi / 2 - 0.15)
    path = _rotate_psi_path()
    assert math.degrees(np.ptp(path[:, 5])) == pytest.approx(18.6, abs=0.01)  # Fig. 6(a)
    turning = path[np.abs(path[:, 5]) > math.radians(0.5)]
    worst = max(_from_zero_crossing(_wave_angles(rig, p)[:2]).max() for p in turning)
    assert worst < 0.75  # cos^2 > 0.5: at least the slope at a sensor switching point


def test_paper_decoder_follows_the_18_6_deg_sweep() -> None:
    """Section V: "a rotation angle of 18.6 deg about the z-axis" (Fig. 6(a)). Along the
    shipped experiment's path the harmonic-blind decoder's psi error stays under 0.5 deg and
    moves smoothly (no jump a loop would kick at). Closed, the loop then turns the decoded psi
    through the commanded 18.6 deg (tests/system/test_paper_reproduction.py)."""
    rig = NOMINAL
    path = _rotate_psi_path()
    err = _track(PaperDecoder(exact_params(rig), start_pose=path[0]), rig, path)
    psi_err = np.degrees(err[:, 5])
    assert np.max(np.abs(psi_err)) < 0.5
    assert np.max(np.abs(np.diff(psi_err))) < 0.01  # per 2 ms; the sweep turns 0.004 deg
