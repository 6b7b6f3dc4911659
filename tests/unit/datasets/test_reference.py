"""Golden tests: the report of small reference recordings the simulator made (issue 10,
"Golden tests on small reference recordings that the project's simulator makes
deterministically (a script regenerates them)": tests/data/make_reference.py)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import pytest

DATA = Path(__file__).parents[2] / "data"
sys.path.insert(0, str(DATA))
import make_reference as ref

NAMES = [name for name, _ in ref.RUNS]


def differences(got: Any, want: Any, where: str = "") -> list[str]:
    """Where two JSON documents differ; numbers to 1e-9 relative (the last bits of a float
    may move with numpy's summation order), everything else exactly."""
    if isinstance(want, dict) and isinstance(got, dict):
        out = [f"{where}.{k}: missing" for k in want if k not in got]
        out += [f"{where}.{k}: unexpected" for k in got if k not in want]
        for k in want.keys() & got.keys():
            out += differences(got[k], want[k], f"{where}.{k}")
        return out
    if isinstance(want, list) and isinstance(got, list):
        if len(got) != len(want):
            return [f"{where}: {len(got)} items, expected {len(want)}"]
        return [d for i, (g, w) in enumerate(zip(got, want))
                for d in differences(g, w, f"{where}[{i}]")]
    if isinstance(want, float) or isinstance(got, float):
        if isinstance(got, bool) or not isinstance(got, int | float) \
                or not math.isclose(got, want, rel_tol=1e-9, abs_tol=1e-12):
            return [f"{where}: {got!r}, expected {want!r}"]
        return []
    return [] if got == want else [f"{where}: {got!r}, expected {want!r}"]


@pytest.mark.parametrize("name", NAMES)
def test_the_reference_recording_gives_the_reference_report(name: str) -> None:
    want = json.loads(ref.expected_path(name).read_text())
    got = json.loads(json.dumps(ref.report_of(ref.recording(name))))
    assert differences(got, want) == []
    # and it says something: the figure the experiment exists for is there
    (exp,) = got["experiments"]
    if name == "step-x":  # Fig. 4(a): two 100 um steps up and back
        est = next(s for s in exp["steps"] if s["source"] == "estimate")
        assert est["n_steps"] == 4 and est["size"] == pytest.approx(100.0, rel=0.05)
    elif name == "hold":  # Section V: noise of a hold
        assert exp["noise"]["estimate"]["x"]["rms"] > 0
    else:  # the resolution staircase: four 10 um steps
        assert [s["commanded"] for s in exp["staircases"][0]["steps"]] == \
            pytest.approx([10.0] * 4)


def test_the_differences_are_found() -> None:
    assert differences({"a": [1.0, 2]}, {"a": [1.0, 2]}) == []
    assert differences({"a": [1.0 + 1e-6, 2]}, {"a": [1.0, 2]}) == [(".a[0]: 1.000001, "
                                                                    "expected 1.0")]
    assert differences({"a": 1}, {"a": 1, "b": None}) == [".b: missing"]


@pytest.mark.slow
def test_the_script_regenerates_the_same_runs(tmp_path: Path) -> None:
    """The simulator, run again by the script, writes recordings whose reports are the
    committed ones: same seeds, same samples (no fastmath, DESIGN.md section 2)."""
    for path, name in zip(ref.make(tmp_path), NAMES):
        want = json.loads(ref.expected_path(name).read_text())
        assert differences(json.loads(json.dumps(ref.report_of(path))), want) == [], name
