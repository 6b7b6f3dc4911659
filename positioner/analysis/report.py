"""Writing the paper-vs-measured table: JSON next to the recording, and plain text for logs."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from .paper import PaperTable


def json_path(recording: str | os.PathLike[str]) -> Path:
    """``<dir>/<stem>.paper.json`` for ``<dir>/<stem>.mcap`` (and for ``<stem>.mcap.part``)."""
    p = Path(recording)
    name = p.name.removesuffix(".part")
    stem = name[:-len(".mcap")] if name.endswith(".mcap") else Path(name).stem
    return p.with_name(f"{stem}.paper.json")


def write_json(table: PaperTable, path: str | os.PathLike[str] | None = None) -> Path:
    """Write ``table.to_json()`` atomically (temp file in the same directory, then rename).

    ``path`` is the recording (the JSON goes next to it as ``<stem>.paper.json``) or, if it
    ends in ``.json``, the output file itself; default: next to ``table.path``."""
    target = Path(path) if path is not None else table.path
    out = target if target.suffix == ".json" else json_path(target)
    text = json.dumps(table.to_json(), indent=2, sort_keys=False, allow_nan=False) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out


def summary_text(table: PaperTable) -> str:
    """One plain line per row, e.g. ``PASS step  x 100 um step ...: overshoot = 20.4 % (paper
    about 20 %; 15-25 %) [estimate, step-x]``, after a header line."""
    ok = {True: "PASS", False: "FAIL", None: "info"}
    head = (f"{table.path.name}: decoder {table.decoder}, experiments "
            f"{', '.join(table.experiments) or 'none'}"
            + (" (truncated)" if table.truncated else "")
            + f"; {sum(r.ok is True for r in table.rows)} pass, "
            f"{sum(r.ok is False for r in table.rows)} fail")
    lines = [head]
    for r in table.rows:
        unit = f" {r.unit}" if r.unit else ""
        where = f"{r.source}, {r.experiment}" if r.experiment else r.source
        lines.append(f"{ok[r.ok]} {r.figure:<13} {r.quantity} = {r.measured_text()}{unit} "
                     f"(paper {r.paper}; {r.criterion}) [{where}]")
    return "\n".join(lines)


__all__ = ["json_path", "summary_text", "write_json"]
