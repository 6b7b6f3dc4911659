"""What a writer counts per channel by sample ``seq``: messages, gaps, missing and
out-of-order seqs (DESIGN.md section 8: the logger counts gaps by ``seq`` per channel and
says so)."""

from __future__ import annotations

from typing import TypedDict

import numpy as np


class SeqCounts(TypedDict):
    """One channel's counts: ``gaps`` are seq jumps > 1, ``missing`` the seqs they skip."""

    count: int
    gaps: int
    missing: int
    first_seq: int | None  # None: no message
    last_seq: int | None
    out_of_order: int


class SeqStats:
    """The running counts of one channel (``checked``: JSON channels carry no seq, so only
    their count means anything)."""

    __slots__ = ("checked", "count", "first_seq", "gaps", "last_seq", "missing", "out_of_order")

    def __init__(self, checked: bool) -> None:
        self.count = self.gaps = self.missing = self.out_of_order = 0
        self.first_seq: int | None = None
        self.last_seq = 0
        self.checked = checked

    def add(self, sequence: int) -> None:
        """Count one message of this seq (gaps, missing and out-of-order seqs)."""
        if self.count and self.checked:
            step = sequence - self.last_seq
            if step != 1:
                if step > 1:
                    self.gaps += 1
                    self.missing += step - 1
                else:
                    self.out_of_order += 1
        elif not self.count:
            self.first_seq = sequence
        self.last_seq = sequence
        self.count += 1

    def add_block(self, seq: np.ndarray) -> None:
        """``add`` of every seq of a block, in order, in numpy."""
        steps = np.diff(np.concatenate([[self.last_seq], seq])) if self.count else \
            np.diff(seq)
        if self.checked:
            self.gaps += int((steps > 1).sum())
            self.missing += int(np.maximum(steps - 1, 0).sum())
            self.out_of_order += int((steps < 1).sum())
        if not self.count:
            self.first_seq = int(seq[0])
        self.last_seq = int(seq[-1])
        self.count += int(seq.size)

    def as_dict(self) -> SeqCounts:
        return {"count": self.count, "gaps": self.gaps, "missing": self.missing,
                "first_seq": self.first_seq, "last_seq": self.last_seq if self.count else None,
                "out_of_order": self.out_of_order}


__all__ = ["SeqCounts", "SeqStats"]
