"""One-line errors for the CLI."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager

import typer


def fail(message: str, code: int = 2) -> typer.Exit:
    print(f"positioner: error: {message}", file=sys.stderr)
    return typer.Exit(code)


@contextmanager
def user_errors(*kinds: type[BaseException]) -> Iterator[None]:
    """Turn the errors a user can cause into one line on stderr and exit code 2."""
    caught: tuple[type[BaseException], ...] = (ValueError, OSError, *kinds)
    try:
        yield
    except caught as e:
        text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise fail(text) from None
