"""The ``positioner`` console script (typer). Commands are thin: they parse, call library
functions, and turn the errors a user can cause into one line on stderr and exit code 2."""

from __future__ import annotations

import typer

from . import analyze as _analyze
from . import calibrate as _calibrate
from . import monitor as _monitor
from . import node as _node
from . import recover as _recover
from . import replay as _replay
from . import router as _router
from . import run as _run

app = typer.Typer(
    name="positioner",
    help="Hall-effect-sensing 6-DOF maglev positioner (Yu & Kim 2010): simulate, control, "
         "record, analyse.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain click errors: a bad option is one "Error:" line, no box
)
app.command("run")(_run.run)
app.command("experiments")(_run.experiments)
app.command("calibrate")(_calibrate.calibrate)
app.command("analyze")(_analyze.analyze)
app.command("node")(_node.node)
app.command("router")(_router.router)
app.command("monitor")(_monitor.monitor)
app.command("replay")(_replay.replay)
app.command("recover")(_recover.recover)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # python -m positioner.cli.main (how the launcher starts nodes)
    main()
