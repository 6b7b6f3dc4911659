"""The layering of DESIGN.md section 2 is a checked contract (import-linter), not a hope."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_import_linter_contracts_are_kept() -> None:
    exe = shutil.which("lint-imports") or str(Path(sys.executable).parent / "lint-imports")
    done = subprocess.run([exe, "--config", str(ROOT / "pyproject.toml")], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "broken" in done.stdout and "0 broken" in done.stdout


def test_no_forbidden_top_level_packages() -> None:
    # DESIGN.md section 2: no top-level modules named pipelines, datasets, calibration, cli (nor
    # the other generic names of the package's folders)
    import positioner

    pkg = Path(positioner.__file__).parent
    assert (pkg / "nodes").is_dir() and (pkg / "datasets").is_dir()
    assert not (pkg / "pipelines").exists()  # the layout of issue 15: bus/, nodes/, run/, launch/
    for name in ("pipelines", "datasets", "calibration", "cli", "bus", "nodes", "run", "launch"):
        assert not (ROOT / f"{name}.py").exists() and not (ROOT / name).exists()
