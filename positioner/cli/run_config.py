"""Command-line options into the run config (``run.config.RunConfig``), where every
value is checked; a refused one is reported under the option's name, in one line."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import typer

from .errors import fail

if TYPE_CHECKING:
    from positioner.run.config import ConfigError, RunConfig


def on_off(flag: str, text: str | None) -> bool | None:
    """``on``/``off`` as a bool (None stays None)."""
    if text is None:
        return None
    if text not in ("on", "off"):
        raise fail(f"{flag} {text!r}: choose on or off")
    return text == "on"


def given(section: Mapping[str, object]) -> dict[str, object]:
    """The options that were given (None: not given, so the config's default applies)."""
    return {k: v for k, v in section.items() if v is not None}


def build(mapping: Mapping[str, Mapping[str, object]], flags: Mapping[str, str]) -> RunConfig:
    """The run config of ``mapping``; a refused value exits with one line that names the
    option (``flags``: config key -> option)."""
    from positioner.run.config import ConfigError, RunConfig

    try:
        return RunConfig.from_mapping({k: given(v) for k, v in mapping.items()})
    except ConfigError as e:
        raise refused(e, flags) from None


def refused(e: ConfigError, flags: Mapping[str, str]) -> typer.Exit:
    """A refused config value as a one-line error naming the option it came from."""
    return fail(e.text(spell=lambda key: flags.get(key, key), show=_shown))


def _shown(v: object) -> str:
    if isinstance(v, list | tuple):  # a comma-separated option
        text = ",".join(map(str, v))
    else:
        text = f"{v:g}" if isinstance(v, float) else str(v)
    return text if text.isprintable() and text else repr(v)
