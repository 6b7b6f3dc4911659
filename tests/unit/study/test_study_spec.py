"""A study's spec is checked whole before anything runs (one line naming the key, as the run
config does), and a run's identity is the hash of its inputs (the results table's key)."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest

from positioner.run.config import ConfigError
from positioner.study.spec import PARAMS, build_spec, load_spec, tolerance_spec

SPEC = """
name = "gain-sweep"
experiments = ["step-x", "hold"]
stage_seeds = [1, 2, 3]

[params]
duration_s = 1.5
noise_scale = 2.0

[sweep]
gain_scale = [0.8, 1.25]
tolerance_scale = [0.5, 1.0]
"""


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _refused(tmp_path: Path, text: str) -> str:
    with pytest.raises(ValueError) as e:
        load_spec(_write(tmp_path, text))
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"study spec {tmp_path / 's.toml'}: "), msg
    return msg


def test_a_spec_is_every_combination_of_seeds_experiments_and_swept_values(
        tmp_path: Path) -> None:
    spec = load_spec(_write(tmp_path, SPEC))
    assert spec.name == "gain-sweep"
    assert len(spec) == 3 * 2 * 2 * 2
    assert spec.swept == ("gain_scale", "tolerance_scale", "stage_seed")
    combos = {(r.experiment, r.stage_seed, r.params.gain_scale, r.params.tolerance_scale)
              for r in spec.runs}
    assert len(combos) == len(spec)
    assert all(r.params.noise_scale == 2.0 and r.params.duration_s == 1.5 for r in spec.runs)
    assert len({r.run_id for r in spec.runs}) == len(spec)


def test_a_seed_range_draws_count_rigs_from_first() -> None:
    spec = tolerance_spec(5, ["step-x"], first_seed=10)
    assert [r.stage_seed for r in spec.runs] == [10, 11, 12, 13, 14]
    assert spec.name == "tolerance" and spec.swept == ("stage_seed",)


@pytest.mark.parametrize(("text", "needles"), [
    ('experiments = ["step-x"]\nstage_seeds = [1]\nrigs = 3\n', ("rigs", "unknown key")),
    ('experiments = ["step-x"]\nstage_seeds = [1]\n[params]\ngain = 2.0\n',
     ("params.gain", "unknown key", "gain_scale")),
    ('experiments = ["step-x"]\nstage_seeds = [1]\n[sweep]\ngain_scale = [1.0, 9.0]\n',
     ("sweep.gain_scale = 9.0", "must be 0.25 to 4")),
    ('experiments = ["step-x"]\nstage_seeds = [1]\n[params]\ndecoder = "magic"\n',
     ("params.decoder = 'magic'", "choose one of paper, quadrature")),
    ('experiments = ["step-x"]\nstage_seeds = [1]\n[params]\nduration_s = -1.0\n',
     ("params.duration_s = -1.0",)),
    ('experiments = ["step-x"]\nstage_seeds = [1]\n[params]\ntilt_gain = true\n',
     ("params.tilt_gain = True", "must be a number")),
    ('experiments = ["step-x"]\nstage_seeds = [1]\n[sweep]\nnoise_scale = 2.0\n',
     ("sweep.noise_scale", "non-empty list")),
    ('experiments = ["step-x"]\nstage_seeds = [1, 1]\n', ("stage_seeds", "twice")),
    ('experiments = ["step-x"]\nstage_seeds = [-1]\n', ("stage_seeds", "must be >= 0")),
    ('experiments = ["step-x"]\nstage_seeds = { first = 1 }\n', ("stage_seeds",)),
    ('experiments = ["step-x"]\n', ("stage_seeds",)),
    ('stage_seeds = [1]\n', ("experiments",)),
    ('experiments = ["no-such-experiment"]\nstage_seeds = [1]\n', ("no-such-experiment",)),
    ('experiments = ["paper"]\nstage_seeds = [1]\n', ("experiments", "not suites")),
    ('experiments = ["step-x"]\nstage_seeds = [1]\nscan = "hold"\n',
     ("scan = 'hold'", "not a calibration scan")),
    ('experiments = ["step-x"]\nstage_seeds = [0]\n[params]\ntolerance_scale = 2.0\n',
     ("stage seed 0", "tolerance_scale")),
    ('experiments = ["step-x"]\nstage_seeds = [1]\n[params]\nseed = 1\n[sweep]\nseed = [1, 2]\n',
     ("sweep.seed", "fixed in [params]")),
    ('experiments = ["step-x"]\nstage_seeds = [1]\n[params]\nduration_s = 7200.0\n',
     ("params.duration_s = 7200.0",)),
    ('experiments = ["step-x"\n', ("not TOML",)),
])
def test_a_bad_spec_is_refused_in_one_line_naming_the_key(tmp_path: Path, text: str,
                                                          needles: tuple[str, ...]) -> None:
    msg = _refused(tmp_path, text)
    for n in needles:
        assert n in msg, msg


def test_a_refusal_is_a_config_error_as_the_run_configs_are(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        load_spec(_write(tmp_path, 'experiments = ["step-x"]\nstage_seeds = [1]\n'
                                   '[params]\nnoise_scale = 100.0\n'))
    assert e.value.key == "params.noise_scale"


def test_every_study_parameter_can_be_fixed_and_swept() -> None:
    assert PARAMS == ("decoder", "duration_s", "seed", "gain_scale", "tilt_gain",
                      "noise_scale", "tolerance_scale")


def _one(**params: object) -> str:
    return build_spec({"experiments": ["step-x"], "stage_seeds": [3], "params": params},
                      "t").runs[0].run_id


def test_a_runs_identity_is_the_hash_of_its_inputs_only() -> None:
    base = _one(duration_s=2.0)
    assert _one(duration_s=2.0) == base  # the same inputs, the same identity
    assert len(base) == 16 and int(base, 16) >= 0
    for change in ({"duration_s": 2.5}, {"duration_s": 2.0, "seed": 1},
                   {"duration_s": 2.0, "decoder": "paper"},
                   {"duration_s": 2.0, "gain_scale": 1.1},
                   {"duration_s": 2.0, "tilt_gain": 0.5},
                   {"duration_s": 2.0, "noise_scale": 1.5},
                   {"duration_s": 2.0, "tolerance_scale": 1.5}):
        assert _one(**change) != base, change
    # a default given explicitly is the same run
    assert _one(duration_s=2.0, gain_scale=1.0, decoder="quadrature") == base


def test_a_runs_identity_does_not_depend_on_the_specs_name_or_order(tmp_path: Path) -> None:
    a = load_spec(_write(tmp_path, SPEC, "a.toml"))
    swapped = SPEC.replace('name = "gain-sweep"', 'name = "other"').replace(
        "gain_scale = [0.8, 1.25]\ntolerance_scale = [0.5, 1.0]",
        "tolerance_scale = [1.0, 0.5]\ngain_scale = [1.25, 0.8]")
    b = load_spec(_write(tmp_path, swapped, "b.toml"))
    assert {r.run_id for r in a.runs} == {r.run_id for r in b.runs}


def test_an_edited_experiment_file_makes_new_runs(tmp_path: Path) -> None:
    exp = tmp_path / "mine.toml"
    shipped = Path(__file__).parents[3] / "positioner" / "run" / "experiments" / "step-x.toml"
    exp.write_text(shipped.read_text().replace('name = "step-x"', 'name = "mine"'))
    text = 'experiments = ["mine.toml"]\nstage_seeds = [1]\n'
    first = load_spec(_write(tmp_path, text)).runs[0]
    assert first.experiment == str(exp.resolve())
    exp.write_text(exp.read_text().replace("size_um = 100.0", "size_um = 50.0"))
    assert load_spec(_write(tmp_path, text)).runs[0].run_id != first.run_id


def test_a_run_travels_to_a_worker_and_keeps_its_identity() -> None:
    run = tolerance_spec(1, ["step-x"], params={"gain_scale": 1.5}).runs[0]
    back = pickle.loads(pickle.dumps(run))
    assert back == run and back.run_id == run.run_id


def test_a_runs_config_is_the_validated_in_process_run_config(tmp_path: Path) -> None:
    run = tolerance_spec(1, ["step-x"], first_seed=7, params={"duration_s": 1.0,
                                                            "seed": 4}).runs[0]
    spec = run.run_spec("step-x", tmp_path / "x.mcap")
    assert (spec.mode, spec.stage_seed, spec.seed, spec.duration_s) == ("in-process", 7, 4, 1.0)
    scan = run.run_spec(run.scan, tmp_path / "s.mcap")
    assert scan.target == "calibration-scan" and scan.duration_s is None  # the scan is whole
    paper = tolerance_spec(1, ["step-x"], params={"decoder": "paper"}).runs[0]
    assert paper.run_spec("step-x", tmp_path / "x.mcap").decoder == "paper"
    assert paper.run_spec(paper.scan, tmp_path / "s.mcap").decoder == "quadrature"


def test_runs_on_one_rig_share_its_calibration_and_only_they_do(tmp_path: Path) -> None:
    spec = load_spec(_write(tmp_path, SPEC))  # 2 experiments x 2 gains x 2 tolerances x 3
    keys = {r.calibration().key for r in spec.runs}
    # the experiment and the gain leave the scan alone: 2 tolerance scales x 3 rigs
    assert len(spec.runs) == 24 and len(keys) == 6
    base = tolerance_spec(1, ["step-x"], params={"duration_s": 2.0}).runs[0].calibration()

    def key(**params: object) -> str:
        run = tolerance_spec(1, ["step-x"], params={"duration_s": 2.0, **params}).runs[0]
        return run.calibration().key

    for same in ({"gain_scale": 1.1}, {"tilt_gain": 0.5}, {"decoder": "paper"},
                 {"duration_s": 1.0}):
        assert key(**same) == base.key, same
    for other in ({"seed": 1}, {"noise_scale": 1.5}, {"tolerance_scale": 1.5}):
        assert key(**other) != base.key, other
    assert tolerance_spec(1, ["step-x"], first_seed=2).runs[0].calibration().key != base.key


def test_an_edited_scan_file_makes_a_new_calibration(tmp_path: Path) -> None:
    scan = tmp_path / "scan.toml"
    quick = Path(__file__).parents[2] / "data" / "quick-scan.toml"
    scan.write_text(quick.read_text())
    text = 'experiments = ["step-x"]\nstage_seeds = [1]\nscan = "scan.toml"\n'
    first = load_spec(_write(tmp_path, text)).runs[0].calibration()
    scan.write_text(quick.read_text().replace("speed_mm_s = 100.0", "speed_mm_s = 90.0", 1))
    again = load_spec(_write(tmp_path, text)).runs[0].calibration()
    assert again.scan == first.scan and again.key != first.key
