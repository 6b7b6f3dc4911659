"""A run is measured once (issue 17 item 6): the logger's report of the file it finalised
(``catalog.finish``, what its ``metrics`` record holds) is the report the run's summary
shows, handed over in process or, for a launched run, through the launcher's scratch
directory, and it is the report of the finalised file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from positioner.analysis.paper import report
from positioner.analysis.report import load_report, save_report
from positioner.launch.inprocess import run_in_process
from positioner.launch.metadata import RunResult
from positioner.run.config import RunSpec


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    folder = tmp_path_factory.mktemp("finish")
    return run_in_process(RunSpec("hold", duration_s=1.0, out=folder / "hold.mcap"))


def test_the_logger_report_is_the_report_of_the_finalised_file(run: RunResult) -> None:
    rep = run.report
    assert rep is not None
    assert rep.path == run.path and run.path.suffix == ".mcap" and not rep.truncated
    fresh = report(run.path)
    assert json.dumps(rep.to_json()) == json.dumps(fresh.to_json())


def test_a_saved_report_comes_back_only_for_its_recording(run: RunResult, tmp_path: Path
                                                         ) -> None:
    assert run.report is not None
    where = tmp_path / "report.pickle"
    assert load_report(where, run.path) is None  # none left
    save_report(run.report, where)
    back = load_report(where, run.path)
    assert back is not None and back.to_json() == run.report.to_json()
    assert load_report(where, run.path.with_name("other.mcap")) is None
