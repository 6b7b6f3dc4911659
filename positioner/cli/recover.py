"""``positioner recover IN OUT``: a finalised, indexed copy of a truncated or damaged
recording (DESIGN.md section 8), and one line saying what was saved and what was lost."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from .analyze import Stages, check_input, show_progress, writable_file
from .errors import user_errors

if TYPE_CHECKING:
    from positioner.datasets.recover import Recovered


def recover(
    src: Annotated[Path, typer.Argument(help="the damaged recording (.mcap or .mcap.part)")],
    out: Annotated[Path, typer.Argument(help="the copy to write (.mcap)")],
    force: Annotated[bool, typer.Option("--force", help="replace OUT if it exists")] = False,
) -> None:
    """Copy every intact record of IN into a complete, indexed MCAP at OUT.

    A chunk that fails its CRC, does not decompress or is torn gives back the records that
    can be vouched for (the blocks before the damage, each record checked) and the rest is
    counted as lost. OUT is written under a temporary name and renamed, so it is never half a file."""
    from positioner.datasets.recover import recover as recover_file

    with user_errors():
        check_input(src)
        if out.resolve() == src.resolve():
            raise ValueError(f"{out}: OUT is IN; recover writes a copy, give it another name")
        if out.is_dir():
            raise ValueError(f"OUT {out}: is a directory; give a file name")
        if out.exists() and not force:
            raise ValueError(f"{out}: exists (--force replaces it)")
        writable_file(out, "OUT")
    with Stages(["recovering"], show_progress(src)) as stages, user_errors():
        result = recover_file(src, out, progress=stages.stage("recovering"))
    print(report_line(result))


def report_line(r: Recovered) -> str:
    """``recovered IN -> OUT: N messages saved, M lost, K chunks skipped (...); ...``."""
    skipped = [k for k in r["skipped_chunks"] if not k["kept"]]
    partial = [k for k in r["skipped_chunks"] if k["kept"]]
    lost = r["lost"] + r["orphans"]
    lost_text = f"{lost}{'+' if r['lost_unknown_chunks'] else ''} lost"
    head = (f"recovered {r['src']} -> {r['dst']}: {r['messages']} messages saved, {lost_text}, "
            f"{len(skipped)} chunk{'' if len(skipped) == 1 else 's'} skipped")
    reasons = sorted({k["reason"] for k in skipped})
    if reasons:
        head += f" ({', '.join(reasons)})"
    notes = []
    if partial:
        why = ", ".join(sorted({k["reason"].removesuffix(", salvaged in part")
                                for k in partial}))
        notes.append(f"{len(partial)} damaged chunk{'' if len(partial) == 1 else 's'} ({why}) "
                     f"salvaged in part: {r['salvaged']} of the saved messages from inside "
                     f"{'it' if len(partial) == 1 else 'them'}, each checked")
    if r["repaired"]:
        notes.append(f"{r['repaired']} chunk{'' if r['repaired'] == 1 else 's'} repaired "
                     "(one wrong byte, located by its CRC, confirmed by recompression)")
    if r["lost_unknown_chunks"]:
        n = r["lost_unknown_chunks"]
        notes.append(f"{n} damaged chunk{'s' if n > 1 else ''} without a readable index "
                     f"(what {'they' if n > 1 else 'it'} lost is uncounted)")
    if r["orphans"]:
        notes.append(f"{r['orphans']} messages of channels whose record is lost")
    if r["bad_records"]:
        notes.append(f"{r['bad_records']} schema/channel/metadata records unreadable")
    if r["garbage_bytes"]:
        notes.append(f"{r['garbage_bytes']} unreadable bytes stepped over")
    if r["tail_bytes"]:
        notes.append(f"a torn tail of {r['tail_bytes']} bytes dropped")
    if r["truncated"] and not r["tail_bytes"]:
        notes.append("the file ended without its summary")
    if r["missing"]:
        notes.append(f"{r['missing']} samples missing by seq")
    return head + ("; " + "; ".join(notes) if notes else "")


__all__ = ["recover", "report_line"]
