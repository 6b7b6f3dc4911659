"""Outputs written whole or not at all: a temporary name beside the target, then a rename
(DESIGN.md section 8: a bad input or a crash never leaves a half-written file)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def write_text(out: Path, text: str, mode: int | None = None) -> Path:
    """Write ``text`` to ``out`` atomically (fsynced before the rename); ``mode`` sets the
    file's permission bits (mkstemp's are 0o600)."""
    return write_bytes(out, text.encode("utf-8"), mode)


def write_bytes(out: Path, data: bytes, mode: int | None = None) -> Path:
    """``write_text`` of bytes."""
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    try:
        if mode is not None:
            os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out
