"""positioner: software around the Hall-effect-sensing 6-DOF maglev positioner of Yu & Kim
(2010): simulation, decoding, control, a Zenoh pipeline and MCAP recordings."""

import hashlib
import os
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

try:
    __version__ = version("positioner")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

# The compiled kernels (numba) are cached on disk. numba checks a cached function against its
# own source file only (path, mtime and size), not against the files of the functions it
# calls, so a cache is kept per version of all the compiled sources: their contents, and the
# stamp numba itself checks, name the cache directory. A fresh checkout or a reinstall thus
# gets a fresh directory, and ``launch.warm`` compiles into it once, instead of every node
# finding its kernels stale at start-up. (Set NUMBA_CACHE_DIR to choose another place.)
_COMPILED = ("stage", "sensing", "control", "nodes/lockstep.py")


def _numba_cache_dir() -> Path:
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for dist in ("numba", "llvmlite", "numpy"):
        try:
            h.update(f"{dist}={version(dist)};".encode())
        except PackageNotFoundError:
            pass
    h.update(sys.version.encode())
    for part in _COMPILED:
        path = here / part
        for f in sorted(path.glob("*.py")) if path.is_dir() else [path]:
            st = f.stat()
            h.update(f"{f}:{st.st_mtime_ns}:{st.st_size}".encode())
            h.update(f.read_bytes())
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return root / "positioner" / "numba" / h.hexdigest()[:16]


if "NUMBA_CACHE_DIR" not in os.environ:
    _dir = str(_numba_cache_dir())
    os.environ["NUMBA_CACHE_DIR"] = _dir  # read by numba when it is first imported
    if "numba" in sys.modules:  # imported before us: set its live configuration too
        sys.modules["numba"].config.CACHE_DIR = _dir
