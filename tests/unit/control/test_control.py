"""Control: the lead-lag bank against eq. 13-16's transfer functions, loop margins of the
x/y design (Section IV), the allocation inverse of eq. 9, the Kalman observer, and the closed
loop with the simulated stage against Section V's 100 um step."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal
from support import exact_params

from positioner.control.allocation import Allocator
from positioner.control.controller import PositionController
from positioner.control.leadlag import PAPER_DESIGNS, XY, ControllerBank, LeadLagDesign
from positioner.control.loops import AxisPlant, margins, plant_response
from positioner.control.observer import AxisObserver, ObserverTuning
from positioner.control.settings import ControllerConfig
from positioner.control.trajectory import Step, Trajectory
from positioner.stage.dynamics import RigidBody
from positioner.stage.motor import ArmatureGeometry
from positioner.stage.params import GAMMA1, MOTOR_K_N_PER_A, NOMINAL, Z0_M
from positioner.stage.simulator import StageSimulator

# --- lead-lag bank, eqs. 13-16 --------------------------------------------------------------


def _tf(d: LeadLagDesign) -> tuple[np.ndarray, np.ndarray]:
    """gain (z - a)(z - c) / ((z - b)(z - 1)) as polynomial coefficients (eq. 13 form)."""
    return d.gain * np.polymul([1.0, -d.lead_zero], [1.0, -d.lag_zero]), \
        np.polymul([1.0, -d.lead_pole], [1.0, -1.0])


def test_designs_are_the_papers_equations() -> None:
    x, y, z, th, ph, _ = PAPER_DESIGNS

    def coeffs(d: LeadLagDesign) -> tuple[float, float, float, float]:
        return (d.gain, d.lead_zero, d.lead_pole, d.lag_zero)

    assert coeffs(x) == (1.51e5, 0.9673, 0.3433, 0.9901)  # eq. 13
    assert y == x  # eq. 13 serves x and y
    assert coeffs(z) == (298600, 0.879, 0.379, 0.988)  # eq. 14
    assert coeffs(th) == (854, 0.905, 0.470, 0.988)  # eq. 15
    assert coeffs(ph) == (1020, 0.905, 0.470, 0.988)  # eq. 16


def test_bank_equals_the_transfer_functions_on_random_errors() -> None:
    rng = np.random.default_rng(13)
    err = rng.normal(size=(400, 6)) * np.array([1e-5, 1e-5, 1e-6, 1e-5, 1e-5, 1e-4])
    bank = ControllerBank()
    out = np.array([bank.step(e) for e in err])
    for axis, d in enumerate(PAPER_DESIGNS):
        b, a = _tf(d)  # eqs. 13-16, all proper of degree 2: same arrays in z^-1
        expected = signal.lfilter(b, a, err[:, axis])
        np.testing.assert_allclose(out[:, axis], expected, rtol=1e-9,
                                   atol=1e-9 * np.max(np.abs(expected)))


def test_step_response_equals_dlti_of_eq_13() -> None:
    b, a = _tf(XY)
    _, (y,) = signal.dstep(signal.dlti(b, a, dt=1e-3), n=200)
    bank = ControllerBank((XY,) * 6)
    out = np.array([bank.step(np.ones(6))[0] for _ in range(200)])
    np.testing.assert_allclose(out, y.ravel(), rtol=1e-9)


def test_integrator_ramps_at_the_dc_rate_of_eq_13() -> None:
    # eq. 13 on a unit step error: the pure integrator at z = 1 makes the output ramp; the
    # increment per sample tends to K (1 - a)(1 - c)/(1 - b) (lead section's DC gain times c)
    bank = ControllerBank((XY,) * 6)
    out = np.array([bank.step(np.ones(6))[0] for _ in range(300)])
    rate = 1.51e5 * (1 - 0.9673) * (1 - 0.9901) / (1 - 0.3433)  # eq. 13 by hand
    np.testing.assert_allclose(np.diff(out)[-50:], rate, rtol=1e-9)
    assert out[0] == pytest.approx(1.51e5)  # first sample: the gain alone (direct term)


def test_saturated_axis_holds_its_integrator() -> None:
    bank = ControllerBank()
    for _ in range(50):  # past the lead transient: the integrator ramps the output up
        bank.step(np.ones(6))
    held = bank.out1.copy()
    sat = np.array([True, False, False, False, False, False])
    out = bank.step(np.ones(6), saturated=sat)
    assert out[0] == held[0]  # conditional integration: no further growth while clipped
    assert out[1] > held[1]
    # an output moving back out of saturation is not held
    out = bank.step(-np.ones(6), saturated=np.ones(6, dtype=bool))
    assert out[0] < held[0]


# --- loop margins, Section IV ---------------------------------------------------------------

PLANT_XY = AxisPlant(inertia=1.52)  # eq. 10: 1/(M s^2), M = 1.52 kg (Section IV)


def test_xy_crossover_is_near_the_papers_25_27_hz() -> None:
    m = margins(XY, PLANT_XY, period=1e-3, delay=0.2e-3)  # DESIGN.md 4: d = 0.2 ms
    assert m.crossover_hz == pytest.approx(25.27, rel=0.10)  # Section IV: 25.27 Hz
    assert 40.0 < m.phase_margin_deg < 73.1  # stable, and below the paper's 73.1 deg (next test)


def test_papers_73_deg_phase_margin_is_unreachable_on_a_double_integrator() -> None:
    """Section IV reports 73.1 deg of phase margin for eq. 13 at 25.27 Hz. On the plant of
    eq. 10, 1/(M s^2), that is impossible: the plant contributes -180 deg and its sampling
    (zero-order hold) and the command delay only add lag, so PM = 180 + arg C + arg P <=
    max arg C; and eq. 13's controller never leads by 73.1 deg anywhere in 1-200 Hz."""
    f = np.linspace(1.0, 200.0, 4000)
    z = np.exp(2j * np.pi * f * 1e-3)
    phase_c = np.degrees(np.angle(XY.response(z)))
    assert np.max(phase_c) < 73.1  # Section IV's phase margin exceeds the lead available
    # the sampled plant (ZOH, with or without the 0.2 ms delay) lags at least 180 deg
    for delay in (1e-9, 0.2e-3):
        phase_p = np.degrees(np.unwrap(np.angle(plant_response(PLANT_XY, f, 1e-3, delay))))
        phase_p -= 360.0 * np.round((phase_p[0] + 180.0) / 360.0)  # branch near -180 at 1 Hz
        assert np.all(phase_p <= -180.0 + 1e-6)
        # hence PM <= max arg C: margins() must agree with this bound
        m = margins(XY, PLANT_XY, period=1e-3, delay=delay)
        assert m.phase_margin_deg <= np.max(phase_c) + 1e-6
        assert m.phase_margin_deg < 73.1


def test_no_gain_puts_eq_13_within_10_percent_of_the_x_margin() -> None:
    """The issue asks for the x loop within 10 % of Section IV's 25.27 Hz and 73.1 deg. The
    controller's gain only moves the crossover along the loop's phase curve, so the best any
    gain can do is the loop's largest 180 + arg L over 22.7-27.8 Hz: on the sampled design
    model (eq. 10, ZOH, no delay) that is about 61 deg, short of the 65.8 deg the band needs.
    The y figure (66.3 deg +- 10 %: >= 59.7) is within reach: eq. 13 as given makes 60.7."""
    f = np.linspace(25.27 * 0.9, 25.27 * 1.1, 400)
    z = np.exp(2j * np.pi * f * 1e-3)
    loop = XY.response(z) * plant_response(PLANT_XY, f, 1e-3, 1e-9)
    best = 180.0 + np.max(np.degrees(np.angle(loop)))
    assert best < 73.1 * 0.9
    m = margins(XY, PLANT_XY, period=1e-3, delay=1e-9)
    assert m.phase_margin_deg == pytest.approx(66.3, rel=0.10)
    assert m.crossover_hz == pytest.approx(22.4, rel=0.10)



def _direct_margins(d: LeadLagDesign, p: AxisPlant, period: float, delay: float
                    ) -> tuple[float, float]:
    """The margins computed the long way: scipy's expm of the ZOH matrices and a 2 x 2 solve
    at every frequency, scipy's brentq on |L| = 1 over the last crossing of the same grid."""
    from scipy.linalg import expm
    from scipy.optimize import brentq

    def zoh(t: float) -> tuple[np.ndarray, np.ndarray]:
        a = np.array([[0.0, 1.0, 0.0], [-p.stiffness / p.inertia, -p.damping / p.inertia,
                                        p.gain / p.inertia], [0.0, 0.0, 0.0]])
        e = expm(a * t)
        return e[:2, :2], e[:2, 2]

    def loop(f: float) -> complex:
        phi, _ = zoh(period)
        _, ga = zoh(delay)
        pb, gb = zoh(period - delay)
        z = np.exp(2j * np.pi * f * period)
        x = np.linalg.solve(z * np.eye(2) - phi, gb + pb @ ga / z)[0]
        return complex(d.response(z) * x)

    grid = np.geomspace(1.0, 450.0, 400)
    mags = np.array([abs(loop(f)) for f in grid])
    i = np.where(np.diff(np.sign(mags - 1.0)) != 0)[0][-1]
    fc = brentq(lambda f: abs(loop(f)) - 1.0, grid[i], grid[i + 1])
    return fc, 180.0 + float(np.degrees(np.angle(loop(fc))))


@pytest.mark.parametrize(("design", "plant", "delay"), [
    (XY, PLANT_XY, 1e-9),
    (XY, AxisPlant(inertia=1.52, damping=2.0), 0.2e-3),
    (PAPER_DESIGNS[2], AxisPlant(inertia=1.52, stiffness=2.0e3, damping=30.0), 0.3e-3),
    (PAPER_DESIGNS[3], AxisPlant(inertia=0.01, damping=0.05, gain=2.0), 0.5e-3),
])
def test_margins_fast_path_matches_the_direct_computation(design: LeadLagDesign,
                                                          plant: AxisPlant,
                                                          delay: float) -> None:
    fc, pm = _direct_margins(design, plant, 1e-3, delay)
    m = margins(design, plant, period=1e-3, delay=delay)
    assert m.crossover_hz == pytest.approx(fc, rel=1e-9)
    assert m.phase_margin_deg == pytest.approx(pm, rel=1e-9)


def test_the_uncompiled_zoh_is_the_matrix_exponential() -> None:
    """stage.zoh.zoh_terms, as the loop analysis runs it (plain numpy), is e^(A dt) of
    A = [[0, 1, 0], [-k/m, -c/m, 1/m], [0, 0, 0]] (scipy's expm as the reference), over the
    axes of eqs. 10-12 and steps from 1 us to 1 s."""
    from scipy.linalg import expm

    from positioner.stage.zoh import zoh_terms

    for m, k, c in ((1.52, 0.0, 0.0), (1.52, 0.0, 2.0), (1.52, 3.2e4, 14.0), (0.02, 85.0, 0.1)):
        for dt in (1e-6, 2e-4, 8e-4, 1e-3, 0.1, 1.0):
            a = np.array([[0.0, 1.0, 0.0], [-k / m, -c / m, 1.0 / m], [0.0, 0.0, 0.0]]) * dt
            e = expm(a)
            want = (e[0, 0], e[0, 1], e[1, 0], e[1, 1], e[0, 2], e[1, 2])
            np.testing.assert_allclose(zoh_terms(m, k, c, dt), want, rtol=1e-11,
                                       atol=1e-14 * np.abs(e).max())


# --- allocation, eq. 9 ----------------------------------------------------------------------

# eq. 9's maps, written out here as the reference the compiled allocation must invert
T_CLARKE = np.array([[2.0 / 3.0, -1.0 / 3.0, -1.0 / 3.0],
                     [0.0, 1.0 / math.sqrt(3.0), -1.0 / math.sqrt(3.0)]])


def rotation(a: float) -> np.ndarray:
    return np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    # brief: x +-0.11, y +-0.1 (Section V travel), psi +-0.16 rad (18.6 deg range), z, tilts
    return np.array([rng.uniform(-0.11, 0.11), rng.uniform(-0.1, 0.1),
                     rng.uniform(-3e-4, 3e-4), rng.uniform(-1e-3, 1e-3),
                     rng.uniform(-1e-3, 1e-3), rng.uniform(-0.16, 0.16)])


def test_allocation_round_trip_recovers_the_wrench() -> None:
    rng = np.random.default_rng(9)
    alloc, geom = Allocator(NOMINAL), ArmatureGeometry(NOMINAL)
    for _ in range(300):
        pose = _random_pose(rng)
        wrench = rng.uniform(-1, 1, 6) * np.array([2.0, 2.0, 2.0, 0.02, 0.02, 0.05])
        currents, clipped = alloc.currents(pose, wrench)
        assert not clipped and np.max(np.abs(currents)) < NOMINAL.armature.max_current_a
        np.testing.assert_allclose(geom.wrench(pose, currents), wrench, rtol=1e-9, atol=1e-12)


def test_allocation_is_the_minimum_norm_inverse_of_eq_9() -> None:
    rng = np.random.default_rng(10)
    alloc, geom = Allocator(NOMINAL), ArmatureGeometry(NOMINAL)
    for _ in range(100):
        pose = _random_pose(rng)
        wrench = rng.uniform(-1, 1, 6) * np.array([2.0, 2.0, 2.0, 0.02, 0.02, 0.05])
        currents, _ = alloc.currents(pose, wrench)
        # the minimum-norm current lies in the row space of T: it sums to zero per armature
        np.testing.assert_allclose(currents.reshape(3, 3).sum(axis=1), 0.0, atol=1e-12)
        forces = alloc.forces_for_wrench(pose, wrench)
        arms = geom.armatures(pose)
        for j in range(3):  # the pseudo-inverse of eq. 9's 2x3 map, by numpy
            _, _, s, _, gain = arms[j]
            m = gain * rotation(GAMMA1 * s) @ T_CLARKE
            np.testing.assert_allclose(currents[3 * j:3 * j + 3],
                                       np.linalg.pinv(m) @ forces[2 * j:2 * j + 2],
                                       rtol=1e-9, atol=1e-12)


def test_eq_9_force_for_a_known_current_set() -> None:
    geom = ArmatureGeometry(NOMINAL)
    # x = -30 mm puts both x-armatures (platen x = +30 mm) at s = 0 of the field; y = 0 puts
    # the y-armature at s = 0; nominal gap z0 = 2.3 mm (Table I)
    pose = np.array([-0.030, 0.0, 0.0, 0.0, 0.0, 0.0])
    i = np.array([2.0, -1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0])
    f = geom.forces_from_currents(pose, i)
    k = 0.5 * 0.71 * 3.5246e6 * 0.5 * 1.072e-5 * math.exp(-123.25 * 2.3e-3)  # eq. 9, Table I
    # armature 1: T i = [2/3*2 + 1/3 + 1/3, 0] = [2, 0]; R(0) = I
    np.testing.assert_allclose(f[0:2], [2.0 * k, 0.0], rtol=1e-4)
    np.testing.assert_allclose(f[2:4], [0.0, 0.0], atol=1e-15)
    # armature 3: T i = [0 - 1/3 + 1/3, (1 + 1)/sqrt3] = [0, 2/sqrt3]
    np.testing.assert_allclose(f[4:6], [0.0, 2.0 / math.sqrt(3) * k], rtol=1e-4, atol=1e-12)
    # a quarter pitch further the commutation angle is pi/2: R = [[0, 1], [-1, 0]]
    pose_q = pose + np.array([math.pi / 2 / GAMMA1, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(geom.forces_from_currents(pose_q, i)[0:2], [0.0, -2.0 * k],
                               rtol=1e-4, atol=1e-9)
    # wrench: two equal x forces at +-58.45 mm cancel in Tz; Fx = 2 k, Ty = -h Fx
    w = geom.wrench(pose, np.concatenate([i[:3], i[:3], np.zeros(3)]))
    np.testing.assert_allclose(w[[0, 1, 2, 3, 5]], [4 * k, 0, 0, 0, 0], rtol=1e-4, atol=1e-9)
    assert w[4] == pytest.approx(-NOMINAL.armature.cm_height_m * 4 * k, rel=1e-4)
    assert MOTOR_K_N_PER_A * math.exp(-GAMMA1 * Z0_M) == pytest.approx(k, rel=1e-4)


# --- observer -------------------------------------------------------------------------------

def _observer(sigma: float = 4e-6, walk: float = 2e-3) -> AxisObserver:
    # eq. 10 x axis, M = 1.52 (Section IV), T = 1 ms, d = 0.2 ms (DESIGN.md 4)
    damping = NOMINAL.disturbance.damping_n_s_per_m
    return AxisObserver(1.52, damping, 1e-3, 0.2e-3, ObserverTuning(sigma, walk))


def test_observer_estimate_equals_noise_free_measurement_after_transients() -> None:
    """Closed loop, no noise: the plant (stage.dynamics, a separate integrator) feels the
    command at t_k + d plus an unknown constant force; once the force state has converged the
    filtered position equals the measurement."""
    rig = NOMINAL
    body = RigidBody(rig)
    obs = _observer()
    q, dq = np.zeros(6), np.zeros(6)
    u_prev, bias = 0.0, 0.05  # N, a constant bearing/cable force (Section IV) unknown to it
    diffs = []
    for k in range(3000):
        y = q[0]
        est = obs.update(y)
        diffs.append(est - y)
        u = -200.0 * (est - 1e-4 * math.sin(2 * math.pi * k / 500)) - 20.0 * obs.x[1]
        obs.predict(u)
        w = np.zeros(6)
        w[0] = u_prev + bias
        q, dq = body.step(q, dq, w, 0.2e-3)  # D/A holds the previous command until t_k + d
        w[0] = u + bias
        q, dq = body.step(q, dq, w, 0.8e-3)
        u_prev = u
    diffs = np.abs(np.array(diffs))
    assert diffs[:50].max() > 1e-8  # there is a transient to converge from
    assert diffs[-500:].max() < 1e-10
    assert obs.x[2] == pytest.approx(bias, rel=1e-3)  # the force state found the bias


def test_observer_lowers_white_measurement_noise() -> None:
    rng = np.random.default_rng(21)
    sigma = 4e-6  # controller default: ~Section V's 6 um rms noise of the paper's decoder
    obs = _observer(sigma=sigma)
    obs.reset(0.0)
    noise = rng.normal(size=4000) * sigma
    out = []
    for y in noise:  # the platen held at 0 with no force: only the noise moves
        out.append(obs.update(y))
        obs.predict(0.0)
    out = np.array(out[500:])
    assert np.std(out) < 0.7 * np.std(noise[500:])


# --- closed loop, Section V -----------------------------------------------------------------

def test_closed_loop_100_um_x_step_matches_section_v() -> None:
    rig = NOMINAL
    sim = StageSimulator(rig, seed=2010)
    traj = Trajectory(start=np.zeros(6), profiles={"x": [Step(100e-6, t0=0.05)]})  # Fig. 4(a)
    ctl = PositionController(rig, exact_params(rig), traj,
                             ControllerConfig(decoder="quadrature"))
    t, x = [], []
    for k in range(300):
        s = sim.sample()
        out = ctl.step(k * 1e-3, s.hall_v, s.laser_m)
        sim.command(out.currents, sim.t_ns + 200_000)  # DESIGN.md 4: d = 0.2 ms
        sim.step(sim.t_ns + 1_000_000)
        t.append(s.t)
        x.append(s.pose[0])
    t, x = np.array(t), np.array(x)
    base = np.mean(x[(t >= 0.03) & (t < 0.05)])
    rel = (x - base) / 100e-6
    assert np.all(np.abs(rel[(t >= 0.03) & (t < 0.05)]) < 0.1)  # held before the step
    overshoot = rel.max() - 1.0
    assert 0.15 <= overshoot <= 0.25  # Section V: "a maximum overshoot of about 20%"
    t10 = t[np.argmax(rel >= 0.1)]
    t90 = t[np.argmax(rel >= 0.9)]
    assert t90 - t10 < 25e-3  # Section V: "a rise time of less than 25 ms"
    assert t10 >= 0.05  # causal: nothing moves before the step


# --- the compiled kernels against reference formulas written out here -------------------------

def _bank_reference(designs: tuple[LeadLagDesign, ...], errors: np.ndarray,
                    saturated: np.ndarray) -> np.ndarray:
    """The bank as array code (elementwise numpy, conditional integration by np.sign)."""
    k, a, b, c = (np.array([getattr(d, f) for d in designs])
                  for f in ("gain", "lead_zero", "lead_pole", "lag_zero"))
    e1, lead1, out1 = np.zeros(6), np.zeros(6), np.zeros(6)
    rows = []
    for err, sat in zip(errors, saturated):
        lead = k * (err - a * e1) + b * lead1
        out = out1 + lead - c * lead1
        if np.any(sat):
            grow = sat & (np.sign(out - out1) == np.sign(out1))
            out = np.where(grow, out1, out)
        e1, lead1, out1 = err, lead, out
        rows.append(out)
    return np.array(rows)


def test_bank_with_saturation_equals_the_array_formula_bit_for_bit() -> None:
    """Eqs. 13-16 stepped with conditional integration: the same operations as elementwise
    numpy, so the same bits."""
    rng = np.random.default_rng(31)
    err = rng.normal(size=(500, 6)) * np.array([1e-5, 1e-5, 1e-6, 1e-5, 1e-5, 1e-4])
    err[100:140] = 1e-3  # a long one-sided error: the integrators ramp, saturation holds them
    err[200] = 0.0
    sat = rng.random((500, 6)) < 0.3
    sat[:50] = False
    expected = _bank_reference(PAPER_DESIGNS, err, sat)
    bank = ControllerBank()
    got = np.array([bank.step(e, s) for e, s in zip(err, sat)])
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(bank.out1, expected[-1])


def test_bank_saturation_hold_treats_zero_and_nan_as_np_sign_does() -> None:
    out1 = np.array([0.0, 0.0, 1.0, -1.0, math.nan, 1.0, 2.0])
    e1 = np.array([0.0, -1e-9, -1e-9, -1e-9, -1e-9, 0.0, 1e-9])
    err = np.array([0.0, 0.0, 0.0, 0.0, 0.0, math.nan, 0.0])
    designs = (XY,) * 7
    bank = ControllerBank(designs)
    bank.state[:] = np.concatenate([e1, np.zeros(7), out1])  # previous error, lead, output
    # the array formula from the same state, every axis saturated
    lead = XY.gain * (err - XY.lead_zero * e1)
    out = out1 + lead
    grow = np.sign(out - out1) == np.sign(out1)
    with np.errstate(invalid="ignore"):
        want = np.where(grow, out1, out)
    got = bank.step(err, np.ones(7, dtype=bool))
    np.testing.assert_array_equal(got, want)
    # zero move at zero output holds; NaN holds nothing; a move back out of saturation passes
    assert grow.tolist() == [True, False, True, False, False, False, False]


def test_observer_equals_the_matrix_formula() -> None:
    rng = np.random.default_rng(32)
    obs = _observer()
    obs.reset(0.01)
    x = obs.x
    u1 = 0.0
    a = obs.A
    g0, g1 = obs.terms[9:12], obs.terms[12:15]
    for _ in range(300):
        y = float(x[0] + rng.normal() * 4e-6)
        x = x + obs.gain * (y - x[0])  # a posteriori correction, as array code
        assert obs.update(y) == x[0]  # elementwise: the same operations, bit for bit
        np.testing.assert_array_equal(obs.x, x)
        u = float(rng.normal())
        x = a @ x + g0 * u + g1 * u1
        u1 = u
        obs.predict(u)
        # the 3x3 product: numpy (BLAS) may fuse multiply-adds; equal to rounding
        np.testing.assert_allclose(obs.x, x, rtol=1e-14, atol=1e-14 * np.abs(x).max())
        x = obs.x  # continue from the compiled state


def test_observer_models_the_plant_with_the_simulators_zoh() -> None:
    """The filter's plant (eq. 10 with the command at t_k + d) is ``stage.dynamics.zoh``,
    which is e^(A T) of the augmented matrix: checked against scipy's expm."""
    from scipy.linalg import expm

    from positioner.stage.dynamics import zoh

    for m, k, c, dt in ((1.52, 0.0, 2.0, 1e-3), (1.52, 620.0, 6.1, 2e-4),
                        (0.0037, 65.0, 0.0098, 8e-4), (1.52, 0.0, 0.0, 1e-3)):
        e = expm(np.array([[0.0, 1.0, 0.0], [-k / m, -c / m, 1.0 / m], [0.0, 0.0, 0.0]]) * dt)
        got = zoh(m, k, c, dt)
        np.testing.assert_allclose(got, [e[0, 0], e[0, 1], e[1, 0], e[1, 1], e[0, 2], e[1, 2]],
                                   rtol=1e-13, atol=1e-18)


def test_trajectory_reference_equals_the_vectorised_sample() -> None:
    from positioner.control.trajectory import Scan, Trapezoid
    traj = Trajectory(np.array([0.01, -0.02, 1e-5, 0.0, 0.0, 0.05]),
                      {"x": [Trapezoid(0.05, 0.3, 3.6, t0=0.1, return_dwell=0.1)],
                       "y": [Scan(0.0, 0.01, 0.008, 0.1, t0=0.2)],
                       "psi": [Step(0.01, t0=0.15)]})
    times = [-1.0, 0.0, 0.1, 0.15, 0.2] + np.linspace(-0.01, 2.0, 777).tolist()
    pos, vel, acc = traj.sample(np.array(times))
    for i, t in enumerate(times):
        p, v, a = traj.at(t)
        np.testing.assert_allclose(p, pos[i], rtol=1e-15, atol=1e-18)
        np.testing.assert_allclose(v, vel[i], rtol=1e-15, atol=1e-18)
        np.testing.assert_array_equal(a, acc[i])


def test_controller_logic_pairs_by_seq_and_emits_the_controllers_values() -> None:
    """The controller node's logic: Hall and laser payloads paired by seq in either order, a
    partner that never comes dropped, bad payloads answered by a fault event; the payloads it
    sends are the controller's values, packed."""
    from positioner.datasets import channels as ch
    from positioner.datasets.codec import codec, decode_json
    from positioner.nodes.controller_logic import ControllerLogic

    rig = NOMINAL
    cal = exact_params(rig)
    traj = Trajectory(start=np.zeros(6), profiles={"x": [Step(1e-4, t0=0.01)]})
    logic = ControllerLogic(rig, cal, traj, ControllerConfig(), np.zeros(6))
    twin = PositionController(rig, cal, traj, ControllerConfig(), np.zeros(6))
    hall, laser = codec("HallSample"), codec("LaserSample")
    sim = StageSimulator(rig, seed=8)
    samples = []
    for _ in range(40):
        s = sim.sample()
        samples.append((s.hall_v, s.laser_m))
        sim.step(sim.t_ns + 1_000_000)
    stamp = 1_000_000
    for k, (v, d) in enumerate(samples):
        h, l_ = hall.pack(stamp * k, k, v), laser.pack(stamp * k, k, d)
        if k == 5:  # its laser never comes
            assert logic.on_hall(h) == []
            continue
        hall_msg, laser_msg = ("positioner/sim0/sensors/hall", h), \
            ("positioner/sim0/sensors/laser", l_)
        first, second = (laser_msg, hall_msg) if k % 2 else (hall_msg, laser_msg)
        assert logic.on_sensor(*first) == []
        out = logic.on_sensor(*second)
        want = twin.step(stamp * k * 1e-9, v, d)
        assert [c for c, _ in out] == [ch.CURRENTS, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH]
        payloads = dict(out)
        assert payloads[ch.CURRENTS] == codec("PhaseCurrents").pack(stamp * k, k, want.currents)
        assert payloads[ch.WRENCH] == codec("Wrench").pack(stamp * k, k, want.wrench)
        assert payloads[ch.SETPOINT] == codec("SetpointPose").pack(stamp * k, k, *want.setpoint)
        dp = want.decoded
        assert payloads[ch.ESTIMATE] == codec("EstimatePose").pack(
            stamp * k, k, *want.estimate, dp.section_x, dp.section_y, dp.pitch_x, dp.pitch_y,
            dp.residual)
    assert logic.commands == 39 and logic.faults == 0
    assert logic._pending == {}  # the unpaired seq 5 went when seq 6 paired
    # bad payloads: a fault event each, no command
    (c, e), = logic.on_hall(b"\x01\x02junk")
    assert c == ch.EVENTS and decode_json(e)["type"] == "fault"
    v, d = samples[-1]
    nan = hall.pack(stamp * 40, 40, [math.nan, *v[1:]])
    assert logic.on_laser(laser.pack(stamp * 40, 40, d)) == []
    (c, e), = logic.on_hall(nan)
    assert decode_json(e)["detail"] == {"reason": "sensor value NaN or out of range", "seq": 40}
    assert logic.faults == 2 and logic.commands == 39
    # partners that never come: at most 8 kept, the oldest dropped
    for k in range(41, 60):
        logic.on_hall(hall.pack(stamp * k, k, v))
    assert sorted(logic._pending) == list(range(52, 60))


def test_controller_logic_commands_first_then_packs_the_log_the_same() -> None:
    """``on_sensor(..., log=False)`` answers the currents alone and ``log_out`` the estimate,
    setpoint and wrench of that sample: together the same bytes, in the same order, as
    ``on_sensor``'s whole answer (the node sends the command before it packs the log's)."""
    from positioner.datasets import channels as ch
    from positioner.datasets.codec import codec
    from positioner.nodes.controller_logic import ControllerLogic

    cal = exact_params(NOMINAL)
    traj = Trajectory(start=np.zeros(6), profiles={"x": [Step(1e-4, t0=0.01)]})
    whole, split = (ControllerLogic(NOMINAL, cal, traj, ControllerConfig(), np.zeros(6))
                    for _ in range(2))
    hall, laser = codec("HallSample"), codec("LaserSample")
    sim = StageSimulator(NOMINAL, seed=3)
    hk, lk = "positioner/sim0/sensors/hall", "positioner/sim0/sensors/laser"
    for k in range(30):
        s = sim.sample()
        h, l_ = hall.pack(1_000_000 * k, k, s.hall_v), laser.pack(1_000_000 * k, k, s.laser_m)
        sim.step(sim.t_ns + 1_000_000)
        assert whole.on_sensor(hk, h) == [] and split.on_sensor(hk, h, log=False) == []
        assert split.log_out() == []  # nothing commanded yet
        want = whole.on_sensor(lk, l_)
        got = split.on_sensor(lk, l_, log=False)
        assert [c for c, _ in got] == [ch.CURRENTS]
        assert got + split.log_out() == want
        assert split.log_out() == []  # once
    bad = split.on_sensor(hk, b"\x01junk", log=False)
    assert [c for c, _ in bad] == [ch.EVENTS] and split.log_out() == []
