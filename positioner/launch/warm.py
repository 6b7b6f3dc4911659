"""The compiled-kernel cache, warmed once per version of the compiled sources.

The first run after an install would otherwise compile inside each node process at once, past
the launcher's start-up timeout, and a node's first sample would wait for it. ``ensure``
compiles once, in a process of its own (``python -m positioner.nodes.warmup``: the launcher
itself loads no numba), and leaves a marker in the cache so later runs skip it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

MARKER = ".positioner-warm"
WARM_TIMEOUT_S = 900.0  # a first compile takes 1-2 minutes on a 2-core machine


class WarmError(RuntimeError):
    """The kernels could not be compiled; the message is one line."""


def cache_dir() -> Path:
    return Path(os.environ.get("NUMBA_CACHE_DIR", ""))


def warmed() -> bool:
    """Whether this version's kernels are in the cache already."""
    return (cache_dir() / MARKER).is_file()


def ensure(status: Callable[[str], None] | None = None) -> float | None:
    """Compile every kernel a run uses, unless this version's are cached already; returns the
    seconds it took (None: they were). ``status`` hears that it is compiling."""
    if warmed():
        return None
    if status is not None:
        status("compiling the 1 kHz kernels (first run after an install, about a minute)")
    done = subprocess.run([sys.executable, "-m", "positioner.nodes.warmup"],
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=WARM_TIMEOUT_S, check=False)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise WarmError(f"compiling the 1 kHz kernels failed: {last}")
    d = cache_dir()
    if str(d):
        try:
            d.mkdir(parents=True, exist_ok=True)
            (d / MARKER).write_text(f"{time.time():.0f}\n")
        except OSError:
            pass  # an unwritable cache: numba keeps the code in memory only
        prune(d)
    return float(done.stdout.strip() or 0.0)


def prune(keep: Path, max_age_s: float = 14 * 86400.0) -> list[Path]:
    """Remove the caches of other source versions (each checkout or edit makes one) that no
    run has warmed for ``max_age_s``; returns what went. Another checkout's recent cache stays."""
    gone: list[Path] = []
    now = time.time()
    for d in keep.parent.iterdir() if keep.parent.is_dir() else []:
        marker = d / MARKER
        if d == keep or not d.is_dir() or len(d.name) != 16:
            continue
        try:
            age = now - (marker.stat().st_mtime if marker.exists() else d.stat().st_mtime)
            if age > max_age_s:
                shutil.rmtree(d)
                gone.append(d)
        except OSError:
            pass  # in use or already gone: another run's business
    return gone
