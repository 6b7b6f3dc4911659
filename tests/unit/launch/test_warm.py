"""The compiled-kernel cache: keyed by what numba checks, old versions pruned."""

from __future__ import annotations

import os
import time
from pathlib import Path

import positioner
from positioner.launch import warm


def test_cache_directory_follows_the_stamp_numba_checks(tmp_path: Path) -> None:
    """numba rejects a cached kernel whose source file has another mtime; a fresh checkout has
    new mtimes, so it must get a new directory (else the warm marker says "compiled" and every
    node compiles at start-up, past the launcher's timeout)."""
    src = Path(positioner.__file__).resolve().parent / "stage" / "field.py"
    before = positioner._numba_cache_dir()
    st = src.stat()
    try:
        os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
        assert positioner._numba_cache_dir() != before
    finally:
        os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert positioner._numba_cache_dir() == before


def test_prune_removes_only_stale_caches_of_other_versions(tmp_path: Path) -> None:
    keep, recent, stale, other = (tmp_path / n for n in
                                  ("a" * 16, "b" * 16, "c" * 16, "not-a-cache"))
    for d in (keep, recent, stale, other):
        d.mkdir()
        (d / warm.MARKER).write_text("0\n")
    old = time.time() - 30 * 86400
    os.utime(stale / warm.MARKER, (old, old))
    os.utime(other / warm.MARKER, (old, old))
    assert warm.prune(keep) == [stale]
    assert keep.is_dir() and recent.is_dir() and other.is_dir() and not stale.exists()
