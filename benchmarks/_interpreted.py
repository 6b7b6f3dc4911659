"""Runs a benchmark script again with numba's JIT off (``NUMBA_DISABLE_JIT=1``), so that a
script can print the compiled kernels beside the same Python code interpreted.

The script prints one line ``JSON {...}`` of its figures when given ``--json``; this helper
parses it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys


def interpreted(script: str, *args: str) -> dict[str, float]:
    """The figures of ``script`` run with ``args --json`` and numba's JIT disabled."""
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    out = subprocess.run([sys.executable, script, *args, "--json"], env=env, check=True,
                         capture_output=True, text=True, timeout=1800).stdout
    for line in out.splitlines():
        if line.startswith("JSON "):
            return dict(json.loads(line[5:]))
    raise RuntimeError(f"{script}: no JSON line in its output:\n{out}")
