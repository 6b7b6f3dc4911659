"""Write the reference recordings tests/data/reference-*.mcap and their expected reports.

Run from the repository root: ``python tests/data/make_reference.py``. Each recording is a short
run of a shipped experiment on the project's simulator, in process, with fixed seeds and the
datasheet calibration record: the same run gives the same samples on any machine (the kernels
are compiled without fastmath, DESIGN.md section 2). ``reference-<name>.report.json`` holds the
report ``positioner analyze --json`` made of it when it was written.

tests/unit/datasets/test_reference.py analyses the committed recordings and compares with the committed
reports (an analysis change that moves a figure fails there), and, as a slow test, runs this
script's ``make`` into a temporary directory to show the simulator still writes the same runs.
Regenerate only on purpose, and say why in the commit: ``--reports-only`` after a change of a
figure's definition (the recordings stay), no option after a change of the simulator.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).parent
# (experiment, --duration): step-x with its first two 100 um steps (Fig. 4(a)), a second of
# hold (Section V's noise), stair-x with four 10 um steps up (the resolution)
RUNS: tuple[tuple[str, float], ...] = (("step-x", 1.8), ("hold", 1.0), ("stair-x", 1.6))
SEED, STAGE_SEED = 3, 1
VOLATILE = ("recording",)  # keys of the report that name the file, not what it holds


def recording(name: str, directory: Path = HERE) -> Path:
    return directory / f"reference-{name}.mcap"


def expected_path(name: str) -> Path:
    return HERE / f"reference-{name}.report.json"


def make(directory: Path) -> list[Path]:
    """Run each reference experiment into ``directory`` (in a scratch working directory, so
    no calibration record of the caller's is picked up)."""
    out = []
    with tempfile.TemporaryDirectory(prefix="positioner-reference-") as cwd:
        for name, duration in RUNS:
            path = recording(name, directory)
            res = subprocess.run(
                [sys.executable, "-m", "positioner.cli.main", "run", name, "--in-process",
                 "--out", str(path), "--seed", str(SEED), "--stage-seed", str(STAGE_SEED),
                 "--duration", str(duration)],
                check=False, cwd=cwd, capture_output=True, text=True,
                env={**os.environ, "CI": "1"})
            if res.returncode:
                raise RuntimeError(f"positioner run {name} failed: {res.stderr.strip()}")
            path.with_name(path.name.removesuffix(".mcap") + ".paper.json").unlink(
                missing_ok=True)
            out.append(path)
    return out


def report_of(path: Path) -> dict[str, Any]:
    """The report as ``analyze --json`` prints it, less the keys that name the file."""
    from positioner.analysis.paper import report

    doc = report(path).to_json()
    for key in VOLATILE:
        doc.pop(key, None)
    return doc


def main() -> None:
    """``--reports-only``: rewrite the expected reports from the committed recordings (a
    figure's definition changed, the runs did not)."""
    if "--reports-only" in sys.argv[1:]:
        paths = [recording(name) for name, _ in RUNS]
    else:
        paths = make(HERE)
    for path, (name, _) in zip(paths, RUNS):
        expected_path(name).write_text(json.dumps(report_of(path), indent=1) + "\n")
        print(f"wrote {expected_path(name)} from {path} ({path.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
