"""Repair a truncated recording (DESIGN.md section 8).

A killed logger leaves ``<run>.mcap.part``: complete chunks, no summary. ``recover`` copies
every complete record it holds -- schemas verbatim, channels, metadata, messages with their
times and sequence numbers -- into a finalised MCAP written under a temporary name and renamed
into place, so the result is indexed and readable by every MCAP tool. Recovering in place
(``dst == src``) is safe: the source stays open while the copy is written elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.reader import Recording


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> dict[str, Any]:
    """Rewrite what ``src`` holds into a proper MCAP at ``dst``; returns what was kept."""
    dst = Path(dst)
    tmp = dst.with_name(dst.name + ".recovering")
    with Recording(src) as rec:
        writer = RunWriter(tmp, part_path=f"{tmp}.part", fsync=False)
        try:
            ids: dict[int, int] = {}
            for cid, ch in rec.channels.items():
                schema = rec.schemas.get(ch.schema_id)
                ids[cid] = writer.add_channel(
                    ch.topic, schema.name if schema else "", schema.encoding if schema else "",
                    schema.data if schema else b"", ch.message_encoding, ch.metadata)
            for name, data in rec.metadata().items():
                writer.metadata(name, data)
            total = 0
            for cid, seq, log, pub, data in rec.records():
                writer.write(ids[cid], data, log, pub, seq)
                total += 1
            stats = writer.stats()
            writer.close()
        except BaseException:
            writer.abort()
            Path(writer.part_path).unlink(missing_ok=True)
            raise
        truncated = rec.truncated
    os.replace(tmp, dst)
    return {"src": str(src), "dst": str(dst), "truncated": truncated, "messages": total,
            "counts": {t: s["count"] for t, s in stats.items()}, "stats": stats,
            "metadata": len(rec.metadata())}
