"""The checks of a run's values, each written once: the run config (``config.py``) and the
experiment files (``experiments.py``, ``profiles.py``) refuse a bad number, integer, flag or
name with the same test.

A check takes any value (``object``: a TOML value, an option, a Python argument), returns it as
its field's type (a path string as a ``Path``, a list as a tuple) or raises :class:`Bad` saying
what is allowed. Where the value came from is the caller's to say: the run config prefixes its
key (``run config: source.watchdog_ms = -1: must be 1 to 10000``), an experiment file its path
and key, in the words its users and tests know.
"""

from __future__ import annotations

import contextlib
import math
import numbers
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from positioner.bus.security import NAME_RE
from positioner.datasets import channels as ch

__all__ = ["DURATION_S", "MAX_DURATION_S", "MAX_SEED", "NAME", "Bad", "Check", "choice", "flag", "integer",
           "names", "number", "optional", "path", "pattern", "rig", "text"]

MAX_DURATION_S = 3600.0  # assumed: one hour bounds any single run (an experiment, an override)
MAX_SEED = 2**63 - 1  # TOML integers are 64-bit

T = TypeVar("T")
Check = Callable[[object], T]


class Bad(Exception):
    """A refused value; ``why`` says what is allowed (``must be 1 to 10000``)."""

    def __init__(self, why: str) -> None:
        super().__init__(why)
        self.why = why


def integer(lo: int, hi: int) -> Check[int]:
    """An integer in [lo, hi] (a bool is no integer, nor is 1.0)."""
    def check(v: object) -> int:
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise Bad("must be an integer")
        n = int(v)
        if n < lo:
            raise Bad(f"must be >= {lo}")
        if n > hi:
            raise Bad(f"must be <= {hi}")
        return n
    return check


def number(lo: float, hi: float, *, open_low: bool = False) -> Check[float]:
    """A finite real number in [lo, hi], or (lo, hi] with ``open_low`` (a bool is no number;
    an integer too large for a float is refused as infinite)."""
    def check(v: object) -> float:
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise Bad("must be a number")
        try:
            x = float(v)
        except (OverflowError, ValueError):
            x = math.inf
        if not math.isfinite(x):
            raise Bad("must be a finite number")
        if not (lo < x if open_low else lo <= x) or not x <= hi:
            raise Bad(f"must be > {lo:g} and <= {hi:g}" if open_low
                      else f"must be {lo:g} to {hi:g}")
        return x
    return check


# an experiment's length, s: its file's ``duration_s``, a run's override of it
DURATION_S = number(0.0, MAX_DURATION_S, open_low=True)


def flag(v: object) -> bool:
    if not isinstance(v, bool):
        raise Bad("must be true or false")
    return v


def choice(options: tuple[str, ...]) -> Check[str]:
    def check(v: object) -> str:
        if not isinstance(v, str) or v not in options:
            raise Bad(f"choose one of {', '.join(options)}")
        return v
    return check


def text(v: object) -> str:
    if not isinstance(v, str) or not v or not v.isprintable() or len(v) > 4096:
        raise Bad("must be a non-empty string of printable characters")
    return v


def pattern(regex: re.Pattern[str], what: str) -> Check[str]:
    """A string the whole of which ``regex`` matches (``what`` describes it)."""
    def check(v: object) -> str:
        if not isinstance(v, str) or not regex.fullmatch(v):
            raise Bad(f"must be {what}")
        return v
    return check


# a user at the router, an experiment (it names the recording)
NAME = pattern(NAME_RE, "1-64 letters, digits, '_', '.' or '-'")


def rig(v: object) -> str:
    if isinstance(v, str):
        with contextlib.suppress(ValueError):
            return ch.check_rig(v)
    raise Bad("must be 1-64 letters, digits, '_' or '-'")


def path(suffix: str | None = None) -> Check[Path]:
    """A path (a string or an ``os.PathLike``), ending in ``suffix`` if one is given."""
    def check(v: object) -> Path:
        if isinstance(v, os.PathLike):
            v = os.fspath(v)
        if not isinstance(v, str) or not v or not v.isprintable() or len(v) > 4096:
            raise Bad("must be a path (a non-empty string of printable characters)")
        p = Path(v)
        if suffix is not None and p.suffix != suffix:
            raise Bad(f"must be a {suffix} file")
        return p
    return check


def names(v: object) -> tuple[str, ...]:
    """A list of node names (each once)."""
    if isinstance(v, str) or not isinstance(v, list | tuple) or not all(
            isinstance(x, str) and x in ch.NODE_NAMES for x in v):
        raise Bad(f"must be a list of node names ({', '.join(ch.NODE_NAMES)})")
    if len(set(v)) != len(v):
        raise Bad("names a node twice")
    return tuple(v)


def optional(check: Check[T]) -> Check[T | None]:
    """``check``, or None (not given: the default applies)."""
    def optional_check(v: object) -> T | None:
        return None if v is None else check(v)
    return optional_check
