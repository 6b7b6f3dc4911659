"""Stage physics: constants of Tables I/II and Section IV, the matrix field, the Hall and A/D
path, seeded noise, the exact ZOH rigid body of eqs. 10-12, and the simulator's D/A timing."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from positioner.stage import params as P
from positioner.stage.build import built_rig
from positioner.stage.dynamics import RigidBody, axis_coefficients
from positioner.stage.field import sensor_field
from positioner.stage.harmonics import harmonic_amplitudes, harmonic_ratios
from positioner.stage.noise import NoiseSource, quantize
from positioner.stage.params import NOMINAL, RigParams
from positioner.stage.sensors import HallModel, HallSensors, LaserModel
from positioner.stage.simulator import StageSimulator

NS = 1_000_000  # one 1 kHz sample period in ns (Section IV: "sampling frequency of 1 kHz")


def _quiet(rig: RigParams = NOMINAL) -> RigParams:
    """The rig with every disturbance and every damping term removed (pure eqs. 10-12)."""
    return rig.with_(disturbance=replace(
        rig.disturbance, bias_wrench=(0.0,) * 6, force_noise_n=0.0, torque_noise_nm=0.0,
        damping_n_s_per_m=0.0, damping_nm_s_per_rad=0.0, vertical_damping_ratio=0.0))


# --- Table I / Table II / Section IV constants ----------------------------------------------

def test_table_i_wave_number_and_motor_constant() -> None:
    assert P.PITCH_M == pytest.approx(50.977e-3)  # Table I: pitch l = 50.977 mm
    assert P.GAMMA1 == pytest.approx(2 * math.pi / 50.977e-3, rel=1e-12)  # Table I: 2 pi/l
    assert P.GAMMA1 == pytest.approx(123.25, abs=0.01)  # Table I: 123.25 1/m (as printed)
    assert NOMINAL.gamma1 == P.GAMMA1
    assert P.Z0_M == pytest.approx(2.3e-3)  # Table I: nominal motor air gap z0 = 2.3 mm
    # eq. 9: K = 1/2 mu0M0 eta0 Nm G with Table I mu0M0 = 0.71 T, eta0 = 3.5246e6 turns/m^2,
    # Nm = 1/2 and Section IV G = 1.072e-5 m^3; by hand 0.5*0.71*3.5246e6*0.5*1.072e-5
    assert P.MOTOR_K_N_PER_A == pytest.approx(6.7065, rel=1e-4)
    assert NOMINAL.armature.k_n_per_a == pytest.approx(6.71, abs=0.005)  # DESIGN.md 5: ~6.7 N/A


def test_section_iv_platen_constants() -> None:
    assert NOMINAL.mass_kg == 1.52  # Section IV: total platen mass M = 1.52 kg
    assert NOMINAL.inertia == (0.0037, 0.0019, 0.0022)  # Section IV: Ixx, Iyy, Izz in kg m^2
    assert NOMINAL.k_z == 620.0  # Section IV: Kz = 620 N/m
    assert NOMINAL.k_theta == 65.0  # Section IV: K_theta = 65 N m/rad
    assert NOMINAL.k_phi == 87.0  # Section IV: K_phi = 87 N m/rad
    assert NOMINAL.sample_period_s == 1e-3  # Section IV: 1 kHz sampling
    assert P.AB_M == pytest.approx(63.5e-3)  # Section III eq. 8: AB = 63.5 mm
    pts = np.array(NOMINAL.sensor_points_m)
    assert np.hypot(*(pts[1] - pts[0])) == pytest.approx(63.5e-3)  # eq. 8's AB


def test_table_ii_hall_sensitivity_and_offsets() -> None:
    h = NOMINAL.hall
    assert h.sensitivity_v_per_t == pytest.approx(0.400)  # Table II: 400 mV/T
    assert len(h.offsets_v) == 6
    assert max(abs(o) for o in h.offsets_v) <= 3e-3  # Table II: offset voltage +-3 mV
    assert h.resolution_t == pytest.approx(2e-6)  # Table II: resolution 2 uT
    assert h.adc_bits == 16  # Section V: NI-6221, 16-bit A/D


# --- field (DESIGN.md section 5) ------------------------------------------------------------

def test_fundamental_amplitude_at_surface_and_motor_gap() -> None:
    bn = harmonic_amplitudes(NOMINAL.mu0_ms_t, (1, 5, 9))
    assert NOMINAL.mu0_ms_t == pytest.approx(0.355)  # DESIGN.md 5: 0.71 T split in two
    assert bn[0] == pytest.approx(0.253, abs=0.001)  # DESIGN.md 5: b1 ~ 0.253 T at surface
    b1_gap = bn[0] * math.exp(-P.GAMMA1 * 2.3e-3)
    assert b1_gap == pytest.approx(0.19, abs=0.005)  # DESIGN.md 5: ~0.19 T at 2.3 mm
    # DESIGN.md 5: harmonic signs s1 = +1, s5 = -1, s9 = +1
    assert bn[0] > 0 and bn[1] < 0 and bn[2] > 0
    ratio = bn[1] * math.exp(-5 * P.GAMMA1 * 2.3e-3) / b1_gap
    assert ratio == pytest.approx(-0.08, abs=0.005)  # DESIGN.md 5: b5/b1 ~ -0.08 at 2.3 mm


def test_harmonic_amplitudes_refuse_non_matrix_harmonics() -> None:
    with pytest.raises(ValueError):
        harmonic_amplitudes(0.355, (1, 3))  # DESIGN.md 5: only n = 1, 5, 9, ...


def _series(b: np.ndarray, orders: tuple[int, ...], gap: float, w: float) -> float:
    """DESIGN.md 5: sum_n bn e^(-n gamma1 z) sin(n gamma1 w), term by term."""
    return sum(bn * math.exp(-n * P.GAMMA1 * gap) * math.sin(n * P.GAMMA1 * w)
               for bn, n in zip(b, orders))


def test_sensor_field_is_the_series_along_each_sensors_axes() -> None:
    """The field at three sensors placed, turned and raised anywhere, against the series of
    DESIGN.md section 5 written out by hand, relative to b1 e^(-gamma1 z) at each sensor."""
    rng = np.random.default_rng(11)
    orders = (1, 5, 9)
    bn = harmonic_amplitudes(0.355, orders)
    origin = (0.01, -0.02)
    for _ in range(20):
        x, y, psi = rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(-0.2, 0.2)
        points = rng.uniform(-0.06, 0.06, (3, 2))
        rotations = rng.uniform(-0.05, 0.05, 3)
        gaps = rng.uniform(1e-3, 5e-3, 3)
        out, jac = np.empty(6), np.empty(18)
        sensor_field(x, y, psi, gaps, points, rotations, harmonic_ratios(orders),
                     np.array(orders, float), P.GAMMA1, origin[0], origin[1], out, jac)
        c, s = math.cos(psi), math.sin(psi)
        for k in range(3):
            wx = x + c * points[k, 0] - s * points[k, 1] - origin[0]
            wy = y + s * points[k, 0] + c * points[k, 1] - origin[1]
            bx, by = _series(bn, orders, gaps[k], wx), _series(bn, orders, gaps[k], wy)
            a = psi + rotations[k]
            fund = bn[0] * math.exp(-P.GAMMA1 * gaps[k])
            assert out[2 * k] * fund == pytest.approx(math.cos(a) * bx + math.sin(a) * by,
                                                      rel=1e-12, abs=1e-16)
            assert out[2 * k + 1] * fund == pytest.approx(-math.sin(a) * bx + math.cos(a) * by,
                                                          rel=1e-12, abs=1e-16)
        # the Jacobian with respect to (x, y, psi) against central differences
        for i, h in enumerate((1e-7, 1e-7, 1e-7)):
            d = np.zeros(3)
            d[i] = h
            up, dn = np.empty(6), np.empty(6)
            sensor_field(x + d[0], y + d[1], psi + d[2], gaps, points, rotations,
                         harmonic_ratios(orders), np.array(orders, float), P.GAMMA1,
                         origin[0], origin[1], up, np.empty(18))
            sensor_field(x - d[0], y - d[1], psi - d[2], gaps, points, rotations,
                         harmonic_ratios(orders), np.array(orders, float), P.GAMMA1,
                         origin[0], origin[1], dn, np.empty(18))
            np.testing.assert_allclose(jac.reshape(6, 3)[:, i], (up - dn) / (2 * h), rtol=1e-6,
                                       atol=1e-4)


# --- Hall sensors and the A/D ---------------------------------------------------------------

def test_hall_volts_are_400_mv_per_tesla_plus_offset() -> None:
    rig = NOMINAL.with_(hall=replace(NOMINAL.hall, gains=(1.0,) * 6))
    model = HallModel(rig)
    rng = np.random.default_rng(3)
    for _ in range(5):
        pose = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0, 0, 0, 0])
        b = model.field(pose)
        # Table II: 400 mV/T sensitivity; offsets within +-3 mV
        np.testing.assert_allclose(model.volts(pose), 0.400 * b + np.array(rig.hall.offsets_v),
                                   atol=1e-15)
        # psi = 0: sensor A reads the matrix field at its own world point, by hand
        ax, _ = rig.sensor_points_m[0]
        zs = rig.z0_m + rig.hall.height_offsets_m[0]
        b1 = harmonic_amplitudes(rig.mu0_ms_t, (1, 5, 9))
        bx = sum(bn * math.exp(-n * rig.gamma1 * zs) * math.sin(n * rig.gamma1 * (pose[0] + ax))
                 for bn, n in zip(b1, (1, 5, 9)))
        assert b[0] == pytest.approx(bx, abs=1e-12)


def test_hall_axes_turn_with_the_platen() -> None:
    model = HallModel(NOMINAL)
    pose = np.array([0.013, -0.021, 0.0, 0.0, 0.0, 0.0])
    b0 = model.field(pose)
    # a rotation of the platen about sensor A keeps A's magnitude |B| (its axes only turn)
    psi = 0.1
    ax, ay = NOMINAL.sensor_points_m[0]
    c, s = math.cos(psi), math.sin(psi)
    world_a = pose[:2] + np.array([ax, ay])
    rotated = np.array([world_a[0] - (c * ax - s * ay), world_a[1] - (s * ax + c * ay),
                        0.0, 0.0, 0.0, psi])
    b1 = model.field(rotated)
    assert np.hypot(b1[0], b1[1]) == pytest.approx(np.hypot(b0[0], b0[1]), rel=1e-12)
    assert b1[0] == pytest.approx(c * b0[0] + s * b0[1], abs=1e-12)


def test_adc_lsb_rounding_and_clipping() -> None:
    # Section V: NI-6221 16-bit A/D; DESIGN.md 5: on the +-0.2 V range LSB = 2*0.2/65536
    lsb = 2 * 0.2 / 65536
    assert lsb == pytest.approx(6.1035e-6, rel=1e-4)
    rng = np.random.default_rng(5)
    v = rng.uniform(-0.19, 0.19, 1000)
    q = quantize(v, 0.2, 16)
    assert np.max(np.abs(q - v)) <= lsb / 2 + 1e-15
    np.testing.assert_allclose(q / lsb, np.round(q / lsb), atol=1e-9)  # on the code grid
    clipped = quantize(np.array([0.5, -0.5, 0.2, -0.2]), 0.2, 16)
    # bipolar converter: codes -32768 .. 32767
    np.testing.assert_allclose(clipped, [32767 * lsb, -32768 * lsb, 32767 * lsb, -32768 * lsb])


def test_hall_read_without_noise_is_quantized_volts() -> None:
    rig = NOMINAL.with_(hall=replace(NOMINAL.hall, resolution_t=0.0, electronics_noise_v=0.0))
    sensors = HallSensors(rig, NoiseSource(0))
    pose = np.array([0.031, 0.007, 1e-5, 2e-4, -1e-4, 0.02])
    v = sensors.model.volts(pose)
    read = sensors.read(pose)
    np.testing.assert_array_equal(read, quantize(v, 0.2, 16))
    assert np.max(np.abs(read - v)) <= 2 * 0.2 / 65536 / 2 + 1e-15  # half an LSB


def test_hall_read_clips_at_the_adc_range() -> None:
    # a 100x sensitivity drives the channels past the +-0.2 V range of the A/D (Section V)
    rig = NOMINAL.with_(hall=replace(NOMINAL.hall, resolution_t=0.0, electronics_noise_v=0.0,
                                     sensitivity_v_per_t=40.0))
    read = HallSensors(rig, NoiseSource(0)).read(np.array([0.01, 0.02, 0, 0, 0, 0]))
    lsb = 2 * 0.2 / 65536
    assert np.all(read <= 32767 * lsb + 1e-15) and np.all(read >= -0.2 - 1e-15)
    assert np.any(np.isclose(np.abs(read), 0.2, atol=lsb))


def test_laser_reads_local_gap() -> None:
    lm = LaserModel(NOMINAL)
    z, theta, phi = 1e-4, 1e-3, -5e-4
    d = lm.distances(np.array([0.05, -0.02, z, theta, phi, 0.0]))
    pts = np.array(NOMINAL.laser.points_m)
    # gap = z0 + z + y theta - x phi (small tilts, psi = 0), z0 from Table I
    np.testing.assert_allclose(d, 2.3e-3 + z + pts[:, 1] * theta - pts[:, 0] * phi, atol=1e-15)


# --- seeded noise ---------------------------------------------------------------------------

def test_noise_source_same_seed_same_stream() -> None:
    a, b = NoiseSource(42), NoiseSource(42)
    np.testing.assert_array_equal(a.normal("hall.field", 100), b.normal("hall.field", 100))
    assert not np.array_equal(NoiseSource(43).normal("hall.field", 100),
                              NoiseSource(42).normal("hall.field", 100))


def test_noise_streams_by_name_are_independent() -> None:
    a, b = NoiseSource(7), NoiseSource(7)
    ref = a.normal("laser", 50)
    b.normal("airflow", 1000)  # drawing from another stream first changes nothing
    np.testing.assert_array_equal(b.normal("laser", 50), ref)
    x = NoiseSource(7).normal("laser", 20000)
    y = NoiseSource(7).normal("airflow", 20000)
    assert abs(np.corrcoef(x, y)[0, 1]) < 0.03  # ~ 1/sqrt(20000) = 0.007 for independence
    assert np.std(NoiseSource(7).normal("laser", 20000, sigma=3.0)) == pytest.approx(3.0, rel=0.03)


# --- rigid body, eqs. 10-12 -----------------------------------------------------------------

def test_free_axis_with_constant_force_is_f_t2_over_2m() -> None:
    body = RigidBody(_quiet())
    f = np.array([0.7, -0.4, 0.0, 0.0, 0.0, 3e-3])
    q, dq = np.zeros(6), np.zeros(6)
    for _ in range(50):
        q, dq = body.step(q, dq, f, 1e-3)
    t = 0.05
    # eq. 10: M x'' = f_x, I_zz psi'' = M_oz; M = 1.52 kg, I_zz = 0.0022 (Section IV)
    assert q[0] == pytest.approx(0.7 * t * t / (2 * 1.52), rel=1e-9)
    assert q[1] == pytest.approx(-0.4 * t * t / (2 * 1.52), rel=1e-9)
    assert q[5] == pytest.approx(3e-3 * t * t / (2 * 0.0022), rel=1e-9)
    assert dq[0] == pytest.approx(0.7 * t / 1.52, rel=1e-9)


def test_spring_axes_oscillate_at_sqrt_k_over_m() -> None:
    rig = NOMINAL  # default vertical damping ratio (assumed) is small
    zeta = rig.disturbance.vertical_damping_ratio
    assert 0.0 < zeta <= 0.2
    body = RigidBody(rig)
    # eqs. 11-12 with Kz = 620 N/m, K_theta = 65, K_phi = 87 N m/rad; M, Ixx, Iyy (Section IV)
    cases = [(2, 1.52, 620.0, 0.31), (3, 0.0037, 65.0, 0.013), (4, 0.0019, 87.0, -0.0087)]
    for axis, m, k, force in cases:
        wrench = np.zeros(6)
        wrench[axis] = force
        q, dq = np.zeros(6), np.zeros(6)
        wn = math.sqrt(k / m)
        wd = wn * math.sqrt(1 - zeta ** 2)
        for n in range(1, 801):
            q, dq = body.step(q, dq, wrench, 1e-3)
            if n % 80 == 0:
                t = n * 1e-3
                # step response of a damped spring-mass from rest
                exact = force / k * (1 - math.exp(-zeta * wn * t)
                                     * (math.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2)
                                        * math.sin(wd * t)))
                assert q[axis] == pytest.approx(exact, rel=1e-7, abs=1e-12 * abs(force / k))
    # and the free oscillation period is 2 pi / sqrt(Kz/M) (damping shifts it by < 1 %)
    q, dq = np.zeros(6), np.zeros(6)
    q[2] = 1e-4
    zs = []
    for _ in range(1000):
        q, dq = body.step(q, dq, np.zeros(6), 1e-3)
        zs.append(q[2])
    zs = np.array(zs)
    up = np.where((zs[:-1] < 0) & (zs[1:] >= 0))[0]
    crossings = (up + 1 - zs[up + 1] / (zs[up + 1] - zs[up])) * 1e-3  # linear interpolation
    period = float(np.mean(np.diff(crossings)))
    assert period == pytest.approx(2 * math.pi / math.sqrt(620 / 1.52) / math.sqrt(1 - zeta ** 2),
                                   rel=2e-3)


def test_derivative_is_eqs_10_to_12() -> None:
    rig = NOMINAL
    body = RigidBody(rig)
    _, _, c = axis_coefficients(rig)
    rng = np.random.default_rng(9)
    q, dq, w = rng.normal(size=6) * 1e-3, rng.normal(size=6) * 1e-2, rng.normal(size=6)
    acc = body.derivative(q, dq, w)
    m, (ixx, iyy, izz) = 1.52, (0.0037, 0.0019, 0.0022)  # Section IV
    expected = np.array([
        (w[0] - c[0] * dq[0]) / m,  # eq. 10 (+ assumed air-film drag)
        (w[1] - c[1] * dq[1]) / m,  # eq. 10
        (w[2] - 620.0 * q[2] - c[2] * dq[2]) / m,  # eq. 11, Kz = 620
        (w[3] - 65.0 * q[3] - c[3] * dq[3]) / ixx,  # eq. 12, K_theta = 65
        (w[4] - 87.0 * q[4] - c[4] * dq[4]) / iyy,  # eq. 12, K_phi = 87
        (w[5] - c[5] * dq[5]) / izz,  # eq. 10
    ])
    np.testing.assert_allclose(acc, expected, rtol=1e-12)
    # the exact ZOH step agrees with the derivative over a very short step
    dt = 1e-7
    _, dq1 = body.step(q, dq, w, dt)
    np.testing.assert_allclose((dq1 - dq) / dt, acc, rtol=1e-4, atol=1e-9)


# --- simulator ------------------------------------------------------------------------------

def _x_currents(amps: float) -> np.ndarray:
    """Phases of the two x-armatures carrying T i = [amps, 0] (eq. 9), the third idle."""
    i = np.zeros(9)
    i[0:3] = i[3:6] = (amps, -amps / 2, -amps / 2)
    return i


def test_command_waits_for_its_arrival_time() -> None:
    sim = StageSimulator(_quiet(), seed=1, start_pose=np.array([-0.030, 0, 0, 0, 0, 0]))
    cmd = _x_currents(1.0)
    sim.command(cmd, sim.t_ns + 200_000)  # DESIGN.md 4: arrives d = 0.2 ms after t_k
    sim.step(sim.t_ns + 150_000)
    assert np.all(sim.currents == 0.0)  # the D/A still holds the previous (zero) command
    assert np.all(sim.q == np.array([-0.030, 0, 0, 0, 0, 0])) and np.all(sim.dq == 0.0)
    sim.step(NS)
    np.testing.assert_array_equal(sim.currents, sim.dac(cmd))
    # the force acted for the last 0.8 ms only: x = F t^2 / 2M with F from eq. 9 by hand:
    # two x-armatures at s = 0 (x = -30 mm puts them on the field origin), T i = [1, 0]
    f = 2 * P.MOTOR_K_N_PER_A * math.exp(-P.GAMMA1 * 2.3e-3) * 1.0
    assert sim.q[0] + 0.030 == pytest.approx(f * 0.8e-3 ** 2 / (2 * 1.52), rel=1e-3)


def test_previous_command_held_until_the_next_arrives() -> None:
    sim = StageSimulator(NOMINAL, seed=2)
    a, b = _x_currents(0.5), _x_currents(-0.25)
    sim.command(a, 200_000)
    sim.step(NS)
    sim.command(b, NS + 200_000)
    sim.step(NS + 199_000)
    np.testing.assert_array_equal(sim.currents, sim.dac(a))  # held through t_k + d
    sim.step(2 * NS)
    np.testing.assert_array_equal(sim.currents, sim.dac(b))
    sim.step(3 * NS)  # no new command: a deadline miss holds b (DESIGN.md 4)
    np.testing.assert_array_equal(sim.currents, sim.dac(b))


def test_dac_quantizes_and_clips_currents() -> None:
    sim = StageSimulator(NOMINAL, seed=0)
    a = NOMINAL.armature
    lsb_a = 2 * 10.0 / 65536 * a.amp_a_per_v  # Section V: NI-6703 16 bit, +-10 V
    out = sim.dac(np.array([0.123456, -7.0, 7.0, 0, 0, 0, 0, 0, 0]))
    assert abs(out[0] - 0.123456) <= lsb_a / 2 + 1e-15
    assert out[1] == -a.max_current_a and out[2] == a.max_current_a


def test_safe_state_zeroes_currents_and_drops_pending() -> None:
    sim = StageSimulator(NOMINAL, seed=3)
    sim.command(_x_currents(1.0), 100_000)
    sim.step(NS)
    sim.command(_x_currents(2.0), NS + 500_000)
    sim.safe_state()
    assert np.all(sim.currents == 0.0)
    sim.step(2 * NS)
    assert np.all(sim.currents == 0.0)  # the dropped command never arrives


@pytest.mark.parametrize("bad", [
    np.array([0.1] * 8 + [np.nan]),
    np.array([np.inf] + [0.0] * 8),
    np.zeros(8),
])
def test_bad_command_is_refused(bad: np.ndarray) -> None:
    sim = StageSimulator(NOMINAL, seed=4)
    with pytest.raises(ValueError):
        sim.command(bad, 200_000)
    assert np.all(sim.currents == 0.0)


def _run(seed: int, n: int = 15) -> list[np.ndarray]:
    sim = StageSimulator(NOMINAL, seed=seed)
    out = []
    for k in range(n):
        s = sim.sample()
        out += [s.hall_v, s.laser_m, s.pose]
        sim.command(_x_currents(0.1 * math.sin(k)), sim.t_ns + 200_000)
        sim.step(sim.t_ns + NS)
    return out


def test_same_seed_same_samples_different_seed_differs() -> None:
    a, b, c = _run(5), _run(5), _run(6)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
    assert any(not np.array_equal(u, v) for u, v in zip(a, c))


# --- scalar per-sample path (the simulator's float code equals the array forms) -------------

def test_block_draws_equal_per_call_draws() -> None:
    """NoiseSource draws each stream ahead in blocks; the numbers, in order, must be the ones
    per-call draws of the same generator give, for any split of the calls (and across the
    block boundary, and for one call larger than a block)."""
    from positioner.stage.noise import BLOCK

    rng = np.random.default_rng(2)
    for seed in (0, 1, 2010):
        buffered, raw = NoiseSource(seed), NoiseSource(seed)
        for name in ("hall.field", "hall.electronics", "laser", "airflow"):
            sizes = list(rng.integers(1, 13, 700)) + [BLOCK + 5, 3, 6]
            for k, size in enumerate(sizes):
                expect = raw.stream(name).standard_normal(int(size))  # one numpy call per draw
                if k % 3 == 0:
                    got = buffered.normal(name, int(size), sigma=2.5)
                    np.testing.assert_array_equal(got, expect * 2.5)
                else:
                    got = buffered.normals(name, int(size))
                    assert isinstance(got, list) and all(type(v) is float for v in got)
                    np.testing.assert_array_equal(np.array(got), expect)


def _converter_reference(v: np.ndarray, full_scale: float, bits: int) -> np.ndarray:
    """An ideal bipolar converter written with numpy: round to the LSB (ties to even), clip
    to the 2**bits codes."""
    lsb = 2.0 * full_scale / (1 << bits)
    codes = np.clip(np.round(v / lsb), -(1 << (bits - 1)), (1 << (bits - 1)) - 1)
    return codes * lsb


def test_converter_is_round_to_the_lsb_and_clip() -> None:
    """Section V's 16-bit A/D on +-0.2 V (and the D/A): ties, both clips, the sign of a zero
    code, NaN and infinities as numpy's round-and-clip gives them."""
    rng = np.random.default_rng(8)
    lsb = 2 * 0.2 / 65536
    v = np.concatenate([[0.25, -0.25, 0.2, -0.2, -1e-9, 1e-9, -0.0, math.inf, -math.inf,
                         math.nan], rng.uniform(-0.21, 0.21, 5000),
                        (np.round(rng.uniform(-0.2, 0.2, 1000) / lsb) + 0.5) * lsb])
    got = quantize(v, 0.2, 16)
    ref = _converter_reference(v, 0.2, 16)
    np.testing.assert_array_equal(got, ref)  # NaN == NaN here
    np.testing.assert_array_equal(np.signbit(got), np.signbit(ref))  # -0.0 stays -0.0


def test_sensor_reads_are_the_field_with_noise_and_the_converter() -> None:
    """HallSensors.read: Table II's sensitivity (and each channel's gain) times the field plus
    its 2 uT resolution noise, plus the offset and the electronics noise, through the 16-bit
    A/D; LaserSensors.read: the gap z0 + z + r_y theta - r_x phi plus its noise, on its 0.1 um
    grid. The noise drawn per call from the named streams."""
    from positioner.stage.sensors import LaserSensors

    rig = built_rig(4)
    hall, laser = HallSensors(rig, NoiseSource(3)), LaserSensors(rig, NoiseSource(3))
    raw = NoiseSource(3)
    h, lp = rig.hall, np.asarray(rig.laser.points_m)
    rng = np.random.default_rng(12)
    for _ in range(200):
        pose = np.array([rng.uniform(-0.11, 0.11), rng.uniform(-0.1, 0.1),
                         rng.uniform(-3e-4, 3e-4), rng.uniform(-1e-3, 1e-3),
                         rng.uniform(-1e-3, 1e-3), rng.uniform(-0.16, 0.16)])
        b = hall.model.field(pose) + raw.stream("hall.field").standard_normal(6) * h.resolution_t
        v = h.sensitivity_v_per_t * np.asarray(h.gains) * b + np.asarray(h.offsets_v)
        v = v + raw.stream("hall.electronics").standard_normal(6) * h.electronics_noise_v
        np.testing.assert_array_equal(hall.read(pose),
                                      _converter_reference(v, h.adc_range_v, h.adc_bits))
        c, s = math.cos(pose[5]), math.sin(pose[5])
        d = np.array([rig.z0_m + pose[2] + (s * px + c * py) * pose[3]
                      - (c * px - s * py) * pose[4] for px, py in lp])
        np.testing.assert_allclose(laser.model.distances(pose), d, rtol=0, atol=1e-18)
        d = laser.model.distances(pose) + raw.stream("laser").standard_normal(3) * \
            rig.laser.noise_m
        res = rig.laser.resolution_m
        np.testing.assert_array_equal(laser.read(pose), np.round(d / res) * res)


def _array_simulator(rig: RigParams, seed: int, pose: np.ndarray, cmds: list[np.ndarray],
                     substep_ns: int) -> list[np.ndarray]:
    """The simulator's sample/command/step cycle written with numpy arrays and one noise call
    per draw: the integration scheme (the command at its arrival, a step at most
    ``substep_ns``, the wrench at the step's midpoint, the stops, the D/A), the reference the
    compiled simulator must reproduce bit for bit."""
    from positioner.stage.motor import ArmatureGeometry

    raw = NoiseSource(seed)

    def normal(name: str, size: int) -> np.ndarray:
        return raw.stream(name).standard_normal(size)

    body, geom, hall = RigidBody(rig), ArmatureGeometry(rig), HallModel(rig)
    h, a, d = rig.hall, rig.armature, rig.disturbance
    bias = np.array(d.bias_wrench)
    ar = math.exp(-2.0 * math.pi * d.noise_corner_hz * rig.sample_period_s)
    sig = np.array([d.force_noise_n] * 3 + [d.torque_noise_nm] * 3)
    dist = normal("airflow", 6) * sig
    q, dq, cur, t = pose.astype(float), np.zeros(6), np.zeros(9), 0
    out = []
    for cmd in cmds:
        b = hall.field(q) + normal("hall.field", 6) * h.resolution_t
        v = hall.scale * b + hall.offsets + normal("hall.electronics", 6) * h.electronics_noise_v
        lz = LaserModel(rig).distances(q) + normal("laser", 3) * rig.laser.noise_m
        out += [_converter_reference(v, h.adc_range_v, h.adc_bits),
                np.round(lz / rig.laser.resolution_m) * rig.laser.resolution_m, q.copy(),
                dq.copy()]
        volts = _converter_reference(cmd / a.amp_a_per_v, a.dac_range_v, a.dac_bits)
        pending = (t + 200_000, np.clip(volts * a.amp_a_per_v, -a.max_current_a, a.max_current_a))
        t_end = t + NS
        while t < t_end:
            if pending is not None and pending[0] <= t:
                cur, pending = pending[1], None
            t_next = min(pending[0] if pending is not None else t_end, t_end, t + substep_ns)
            dt = (t_next - t) * 1e-9
            w = geom.wrench(q + 0.5 * dt * dq, cur) + bias + dist  # (elementwise: in order)
            q, dq = body.step(q, dq, w, dt)
            if q[2] < 0.2e-3 - rig.z0_m:  # the hard stops
                q[2], dq[2] = 0.2e-3 - rig.z0_m, max(0.0, dq[2])
            for i in (3, 4):
                if abs(q[i]) > 5e-3:
                    q[i], dq[i] = math.copysign(5e-3, q[i]), 0.0
            t = t_next
        dist = ar * dist + sig * math.sqrt(1.0 - ar * ar) * normal("airflow", 6)
    return out


@pytest.mark.parametrize("stops", [False, True])
def test_simulator_equals_the_array_reference(stops: bool) -> None:
    """Bit for bit over 300 samples: gentle sinusoidal currents on 1 ms steps; and currents
    past the amplifier limit, reversed every 0.1 s, on 0.25 ms substeps, which drive the
    platen into its z and tilt stops."""
    if stops:
        sign = np.where((np.arange(300) // 100) % 2 == 0, 1.0, -1.0)[:, None]
        cmds = list(sign * np.array([0.0, 3.5, -3.5, 0.0, -3.5, 3.5, 2.0, -1.0, -1.0]))
        substep_ns = 250_000
    else:
        k, j = np.arange(300)[:, None], np.arange(9)[None, :]
        cmds = list(0.4 * np.sin(0.05 * k * (j + 1) + 0.7 * j))
        substep_ns = NS
    start = np.array([0.01, -0.02, 0.0, 0.0, 0.0, 0.05])
    ref = _array_simulator(NOMINAL, 5, start, cmds, substep_ns)
    sim = StageSimulator(NOMINAL, seed=5, start_pose=start, max_substep_ns=substep_ns)
    got = []
    for cmd in cmds:
        s = sim.sample()
        got += [s.hall_v, s.laser_m, s.pose, s.twist]
        sim.command(cmd, sim.t_ns + 200_000)
        sim.step(sim.t_ns + NS)
    assert len(got) == len(ref)
    for g, r in zip(got, ref):
        assert g.tobytes() == r.tobytes()
    if stops:  # the stops were reached
        poses = np.array(got[2::4])
        assert poses[:, 2].min() == 0.2e-3 - NOMINAL.z0_m
        assert np.abs(poses[:, 3:5]).max() == 5e-3
