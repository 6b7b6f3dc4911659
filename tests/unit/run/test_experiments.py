"""Experiment files: every shipped run loads and stays in range; bad files get one-line errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from positioner.control.trajectory import Staircase, Trapezoid
from positioner.run.experiments import (
    Experiment,
    ExperimentError,
    Suite,
    list_experiments,
    load_experiment,
)
from positioner.stage.limits import AXES, MAX_ACCEL_M_S2, MAX_SPEED_M_S, TRAVEL_M, TRAVEL_RAD

SHIPPED = [
    "hold", "step-x", "step-y", "stair-x", "stair-psi",
    "rotate-psi", "travel-x", "travel-y", "velocity-y",
]  # fmt: skip


def test_list_experiments_has_section_v_runs_and_paper_suite() -> None:
    assert set(list_experiments()) == {*SHIPPED, "paper", "calibration-scan"}


@pytest.mark.parametrize("name", [*SHIPPED, "calibration-scan"])
def test_shipped_experiment_loads_and_stays_in_range(name: str) -> None:
    exp = load_experiment(name)
    assert isinstance(exp, Experiment)
    traj = exp.trajectory()
    assert exp.duration_s >= traj.end_time, "the run must outlast its reference"
    assert exp.figures and exp.paper_ref
    t = np.linspace(0.0, exp.duration_s, 20001)
    pos, vel, acc = traj.sample(t)
    for i, axis in enumerate(AXES):
        low, high = TRAVEL_M[axis] if axis in TRAVEL_M else TRAVEL_RAD[axis]
        assert low - 1e-12 <= pos[:, i].min() and pos[:, i].max() <= high + 1e-12
        if axis in TRAVEL_M:
            assert np.abs(vel[:, i]).max() <= MAX_SPEED_M_S + 1e-12
            assert np.abs(acc[:, i]).max() <= MAX_ACCEL_M_S2 + 1e-12


def test_paper_suite_lists_every_experiment() -> None:
    suite = load_experiment("paper")
    assert isinstance(suite, Suite)
    assert list(suite.experiments) == SHIPPED
    assert [e.name for e in suite.load()] == SHIPPED


def test_calibration_scan_sweeps_two_pitches_at_8_mm_s_and_turns_psi() -> None:
    """DESIGN.md section 6: the scan moves the platen across at least two field pitches in x
    and in y at the paper's 8 mm/s scanning speed (Section V: "The scanning velocity was 8
    mm/s") and a few degrees in psi, one axis at a time, from home back to home."""
    from positioner.stage.params import PITCH_M

    exp = load_experiment("calibration-scan")
    assert isinstance(exp, Experiment) and exp.figures == ("calibration",)
    t = np.linspace(0.0, exp.duration_s, 41001)
    pos, vel, _ = exp.trajectory().sample(t)
    for i, axis in ((0, "x"), (1, "y")):
        assert np.ptp(pos[:, i]) >= 2 * PITCH_M, axis  # two pitches (Table I: 50.977 mm)
        scanning = np.isclose(np.abs(vel[:, i]), 8e-3, rtol=1e-9)
        # the two pitches are covered at 8 mm/s
        assert np.ptp(pos[scanning, i]) >= 2 * PITCH_M - 2e-3, axis
    assert np.degrees(np.ptp(pos[:, 5])) >= 5.0  # +-3 deg about z
    moving = np.abs(vel[:, [0, 1, 5]]) > 1e-12
    assert moving.sum(axis=1).max() == 1  # one axis at a time
    assert np.allclose(pos[0], 0.0) and np.allclose(pos[-1], 0.0, atol=1e-12)  # home


def test_paper_suite_begins_with_the_scan_when_uncalibrated() -> None:
    from positioner.run.schedule import asks_to_calibrate, load_run

    assert asks_to_calibrate("paper") and not asks_to_calibrate("step-x")
    assert [e.name for e in load_run("paper")[1]] == SHIPPED
    assert [e.name for e in load_run("paper", calibrate_first=True)[1]] == \
        ["calibration-scan", *SHIPPED]
    assert [e.name for e in load_run("step-x", calibrate_first=True)[1]] == ["step-x"]


def test_step_x_is_a_100_um_step_fig4a() -> None:
    exp = load_experiment("step-x")
    assert isinstance(exp, Experiment)
    pos, _, _ = exp.trajectory().sample(np.array([0.0, 0.5]))
    assert pos[1, 0] - pos[0, 0] == pytest.approx(100e-6)


def test_travel_x_spans_220_mm_at_8_mm_s_fig6b() -> None:
    exp = load_experiment("travel-x")
    assert isinstance(exp, Experiment)
    ext = exp.trajectory().extrema(exp.duration_s)
    assert ext.pos_max[0] - ext.pos_min[0] == pytest.approx(0.220)
    _, vel, _ = exp.trajectory().sample(np.array([16.0]))
    assert vel[0, 0] == pytest.approx(0.008)


def test_rotate_psi_spans_18_6_deg_fig6a() -> None:
    exp = load_experiment("rotate-psi")
    assert isinstance(exp, Experiment)
    ext = exp.trajectory().extrema(exp.duration_s)
    assert math.degrees(ext.pos_max[5] - ext.pos_min[5]) == pytest.approx(18.6, abs=0.01)


def test_velocity_y_cruises_at_0_3_m_s_between_0_2_and_0_3_s_fig7() -> None:
    exp = load_experiment("velocity-y")
    assert isinstance(exp, Experiment)
    (move,) = exp.profiles["y"]
    assert isinstance(move, Trapezoid) and move.peak_speed == pytest.approx(0.3)
    _, vel, acc = exp.trajectory().sample(np.array([0.15, 0.2001, 0.2999]))
    assert vel[1:, 1] == pytest.approx([0.3, 0.3])
    assert acc[0, 1] == pytest.approx(3.6)


def test_stair_psi_has_0_1_and_0_01_deg_steps_fig5() -> None:
    exp = load_experiment("stair-psi")
    assert isinstance(exp, Experiment)
    coarse, fine = exp.profiles["psi"]
    assert isinstance(coarse, Staircase) and isinstance(fine, Staircase)
    assert math.degrees(coarse.height) == pytest.approx(0.1)
    assert math.degrees(fine.height) == pytest.approx(0.01)


def test_duration_override() -> None:
    exp = load_experiment("hold", duration_s=0.5)
    assert isinstance(exp, Experiment) and exp.duration_s == 0.5
    with pytest.raises(ExperimentError, match="duration_s"):
        load_experiment("hold", duration_s=-1.0)
    with pytest.raises(ExperimentError, match="suite"):
        load_experiment("paper", duration_s=1.0)


def test_a_run_refuses_a_duration_for_a_suite_in_the_words_of_its_option() -> None:
    """The refusal is load_experiment's (one check); a run says it as its --duration."""
    from positioner.run.schedule import load_run

    with pytest.raises(ValueError, match=r"^--duration applies to one experiment, not the "
                                         r"suite 'paper'$"):
        load_run("paper", 1.0)
    with pytest.raises(ExperimentError, match=r"duration_s: must be a number in \(0, 3600\]"):
        load_run("hold", 0.0)
    assert [e.duration_s for e in load_run("hold", 0.25)[1]] == [0.25]


def test_unknown_name_lists_the_known_ones() -> None:
    with pytest.raises(ExperimentError) as info:
        load_experiment("step-q")
    assert "step-q" in str(info.value) and "step-x" in str(info.value)
    assert "velocity-y" in str(info.value)


HEAD = 'name = "bad"\nduration_s = 1.0\n'
BAD = {
    "unknown top-level key": (HEAD + "colour = 3\n", "colour"),
    "unknown start key": (HEAD + "[start]\nx_in = 1.0\n", "start.x_in"),
    "angle in mm": (HEAD + "[start]\npsi_mm = 1.0\n", "start.psi_mm"),
    "unknown profile key": (
        HEAD + '[[x]]\nkind = "step"\nat_s = 0.1\namplitude_um = 5\nwidth_um = 3\n',
        "x[0].width_um",
    ),
    "unknown kind": (HEAD + '[[x]]\nkind = "sine"\n', "x[0].kind"),
    "missing amplitude": (HEAD + '[[x]]\nkind = "step"\nat_s = 0.1\n', "x[0].amplitude_um"),
    "string amplitude": (
        HEAD + '[[x]]\nkind = "step"\nat_s = 0.1\namplitude_um = "100"\n',
        "x[0].amplitude_um",
    ),
    "two units": (
        HEAD + '[[x]]\nkind = "step"\nat_s = 0.1\namplitude_um = 1\namplitude_mm = 1\n',
        "amplitude_um",
    ),
    "negative time": (
        HEAD + '[[y]]\nkind = "step"\nat_s = -1\namplitude_um = 5\n',
        "y[0].at_s",
    ),
    "float count": (
        HEAD + '[[x]]\nkind = "staircase"\nat_s = 0\nsize_um = 10\ncount = 2.5\ndwell_s = 0.3\n',
        "x[0].count",
    ),
    "bool as number": (HEAD.replace("1.0", "true"), "duration_s"),
    "zero duration": (HEAD.replace("1.0", "0.0"), "duration_s"),
    "missing duration": ('name = "bad"\n', "duration_s"),
    "profiles not an array": (HEAD + "[x]\nkind = 'step'\n", "x"),
    "unknown figure": (HEAD + 'figures = ["bode"]\n', "figures"),
    "name unfit for a file name": ('name = "a b/c"\nduration_s = 1.0\n', "name"),
    "name not a string": ('name = 3\nduration_s = 1.0\n', "name"),
    "name ending in a newline": ('name = "ab\\n"\nduration_s = 1.0\n', "name: must be 1-64"),
    "out of travel": (
        HEAD + '[[x]]\nkind = "step"\nat_s = 0.1\namplitude_mm = 150\n',
        "x: reference reaches x = 150 mm, outside the travel [-110, 110] mm",
    ),
    "start out of travel": (HEAD + "[start]\npsi_deg = 10.0\n", "psi: reference reaches psi"),
    "offsets add beyond travel": (
        HEAD + "[start]\ny_mm = 90.0\n"
        '[[y]]\nkind = "step"\nat_s = 0.1\namplitude_mm = 20\n',
        "y = 110 mm",
    ),
    "too fast": (
        HEAD + '[[y]]\nkind = "trapezoid"\nat_s = 0\ndistance_mm = 50\n'
        "speed_m_s = 0.5\naccel_m_s2 = 3.6\n",
        "y[0].speed_m_s",
    ),
    "too much acceleration": (
        HEAD + '[[y]]\nkind = "scan"\nat_s = 0\nfrom_mm = 0\nto_mm = 50\n'
        "speed_mm_s = 8\naccel_m_s2 = 10\n",
        "y[0].accel_m_s2",
    ),
    "scan shorter than blends": (
        HEAD + '[[y]]\nkind = "scan"\nat_s = 0\nfrom_mm = 0\nto_mm = 0.001\n'
        "speed_mm_s = 300\naccel_m_s2 = 1\n",
        "y[0]: scan of",
    ),
    "overlapping scans too fast": (
        HEAD + '[[x]]\nkind = "scan"\nat_s = 0\nfrom_mm = 0\nto_mm = 50\n'
        "speed_m_s = 0.2\naccel_m_s2 = 2\n"
        '[[x]]\nkind = "scan"\nat_s = 0\nfrom_mm = 0\nto_mm = 50\n'
        "speed_m_s = 0.2\naccel_m_s2 = 2\n",
        "x: reference speed 0.4",
    ),
    "not toml": ("name = \n", "not valid TOML"),
    "repeat without period": (
        HEAD + '[[x]]\nkind = "step"\nat_s = 0.1\namplitude_um = 5\nrepeat = 3\n',
        "x[0].period_s: missing",
    ),
    "repeat not an integer": (
        HEAD + '[[x]]\nkind = "step"\nat_s = 0.1\namplitude_um = 5\nrepeat = 2.5\n'
        "period_s = 0.2\n", "x[0].repeat",
    ),
    "repeat of a hold": (HEAD + '[[x]]\nkind = "hold"\nvalue_um = 5\nrepeat = 2\n'
                         "period_s = 0.2\n", "x[0].repeat: a hold"),
    "zero period": (
        HEAD + '[[x]]\nkind = "step"\nat_s = 0.1\namplitude_um = 5\nrepeat = 2\n'
        "period_s = 0\n", "x[0].period_s",
    ),
    "repeats add beyond travel": (
        HEAD + '[[x]]\nkind = "step"\nat_s = 0.1\namplitude_mm = 60\nrepeat = 2\n'
        "period_s = 0.2\n", "x = 120 mm",
    ),
}


def test_a_repeated_entry_is_its_copies_period_apart(tmp_path: Path) -> None:
    """Issue 10: "a profile entry takes a repeat count and period, so eight repeated steps
    are one entry, not eight" -- the same reference as the entries written out."""
    entry = '[[x]]\nkind = "staircase"\nat_s = {at}\nsize_um = 100\ncount = 1\n' \
        'dwell_s = 0.4\nback_down = true\n'
    (tmp_path / "one.toml").write_text("duration_s = 6.6\n" + entry.format(at=0.2)
                                       + "repeat = 8\nperiod_s = 0.8\n")
    (tmp_path / "eight.toml").write_text("duration_s = 6.6\n" + "".join(
        entry.format(at=round(0.2 + 0.8 * k, 9)) for k in range(8)))
    one, eight = load_experiment(tmp_path / "one.toml"), load_experiment(tmp_path / "eight.toml")
    assert [p.t0 for p in one.profiles["x"]] == [p.t0 for p in eight.profiles["x"]]
    t = np.arange(6600) * 1e-3
    for a, b in zip(one.trajectory().sample(t), eight.trajectory().sample(t)):
        np.testing.assert_array_equal(a, b)
    # the shipped step-x is written so: eight 100 um steps up and back (Fig. 4(a))
    assert len(load_experiment("step-x").profiles["x"]) == 8


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_file_gives_one_line_error_naming_the_key(case: str, tmp_path: Path) -> None:
    text, expected = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ExperimentError) as info:
        load_experiment(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(path))
    assert expected in message


def test_name_defaults_to_the_stem_and_may_differ_from_it(tmp_path: Path) -> None:
    """Issue 10: writing one's own experiment is as easy as analysing it; a file's own name
    wins, and without one the stem names it."""
    (tmp_path / "mine.toml").write_text('name = "my-step-2"\nduration_s = 1.0\n')
    (tmp_path / "plain.toml").write_text("duration_s = 1.0\n")
    assert load_experiment(tmp_path / "mine.toml").name == "my-step-2"
    assert load_experiment(tmp_path / "plain.toml").name == "plain"


def test_suite_with_unknown_member_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text('name = "mine"\nsuite = ["hold", "nope"]\n')
    (tmp_path / "hold.toml").write_text('name = "hold"\nduration_s = 1.0\n')
    with pytest.raises(ExperimentError, match="unknown experiment 'nope'"):
        load_experiment(path)
