"""The ``positioner`` console script (typer). Commands are thin: they parse, call library
functions, and turn the errors a user can cause into one line on stderr and exit code 2.

A command's module is imported only when it is needed: ``positioner analyze ...`` builds an
app holding ``analyze`` alone (its module, not those of ``run``, ``monitor``, ...), so a short
command does not pay for the others' imports; ``positioner``, ``--help`` or anything else that
is not a command name builds the whole app, as does ``from positioner.cli.main import app``.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Iterable
from typing import IO, TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from typer._click.exceptions import UsageError

# command name -> (module in positioner.cli, function)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("run", "run"),
    "experiments": ("run", "experiments"),
    "calibrate": ("calibrate", "calibrate"),
    "analyze": ("analyze", "analyze"),
    "node": ("node", "node"),
    "router": ("router", "router"),
    "monitor": ("monitor", "monitor"),
    "replay": ("replay", "replay"),
    "recover": ("recover", "recover"),
    "runs": ("runs", "app"),  # a group: runs [DIR], runs index, runs compare, runs sql
    "view": ("view", "view"),
    "study": ("study", "study"),
}
HELP = ("Hall-effect-sensing 6-DOF maglev positioner (Yu & Kim 2010): simulate, control, "
        "record, analyse.")


def _usage_error_in_one_line(self: UsageError, file: IO[str] | None = None) -> None:
    """click's usage errors (an unknown option, a value that does not parse) as the one line
    every other refusal is (DESIGN.md section 8), naming the command's help, instead of the
    usage block, a hint line and the error."""
    hint = f" (see `{self.ctx.command_path} --help`)" if self.ctx is not None else ""
    print(f"positioner: error: {self.format_message()}{hint}", file=file or sys.stderr)


def build(names: Iterable[str] | None = None) -> typer.Typer:
    """The app with the given commands (default: all), in the order of ``COMMANDS``."""
    try:  # typer 0.29 runs its own copy of click; without it, click's three lines stay
        from typer._click.exceptions import UsageError
    except ImportError:  # pragma: no cover
        pass
    else:
        UsageError.show = _usage_error_in_one_line  # type: ignore[method-assign]
    wanted = set(COMMANDS) if names is None else set(names)
    app = typer.Typer(
        name="positioner",
        help=HELP,
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
        rich_markup_mode=None,  # plain click errors: a bad option is one "Error:" line, no box
    )
    for name, (module, function) in COMMANDS.items():
        if name in wanted:
            mod = importlib.import_module(f"positioner.cli.{module}")
            target = getattr(mod, function)
            if isinstance(target, typer.Typer):  # a group of subcommands
                app.add_typer(target, name=name)
            else:
                app.command(name)(target)
    if len(wanted) == 1:
        # typer runs a lone command as the app itself (no command name on the command line);
        # a callback keeps it a group, so `positioner analyze FILE` parses as with every
        # command registered
        app.callback()(_group)
    return app


def _group() -> None:
    pass


def __getattr__(name: str) -> typer.Typer:
    if name == "app":  # every command (tests' CliRunner, and anyone importing it)
        app = build()
        globals()["app"] = app
        return app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def main() -> None:  # pragma: no cover - console entry point
    args = sys.argv[1:]
    build([args[0]] if args and args[0] in COMMANDS else None)()


if __name__ == "__main__":  # python -m positioner.cli.main (how the launcher starts nodes)
    main()
