"""The `monodist` command line: wiring only; every command parses, calls library code, exits.

    monodist detect SOURCES... [options]   boxes + distances -> CSV, annotated frames, videos
    monodist batch ROOT --out DIR          detect over a whole archive, resumable, in parallel
    monodist eval --data DIR               detection AP and distance accuracy on KITTI
    monodist info MODEL                    what an exported ONNX model holds
    monodist train / train-distance        train the detector / the distance regressor (torch)
    monodist export                        a checkpoint to ONNX (torch)

One module per command (detect, batch, eval, info, train, export); the options several commands
share are declared once in `options`, each in a help panel (Input, Camera, Model, Distance,
Tracking, Output), and the helpers they share live in `common`.

Errors caused by input are `MonodistError`s: printed as one line `error: <message>` on stderr,
exit status 2, no traceback unless `--debug` (given before the command, `monodist --debug
detect ...`, or after it, `monodist detect ... --debug`). Option errors that typer finds while
parsing (a value out of range, an unknown option) get the same one line, pointing at --help,
instead of typer's boxed panel.

Importing this package is cheap and never imports torch: the library modules a command needs are
imported inside it, and the torch commands (train, export) import `monodist.train` only when
they run.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import typer

try:  # typer 0.2x carries its own copy of click (and keeps Abort apart); older ones use click
    from typer._click import exceptions as _click
    from typer.exceptions import Abort
except ImportError:  # pragma: no cover - depends on the installed typer
    from click import exceptions as _click
    from click.exceptions import Abort

# The command modules, not their functions: `from monodist.cli.detect import detect` here would
# hide the module monodist.cli.detect behind the function of the same name.
from monodist.cli import batch, detect, export, info, train
from monodist.cli import eval as evaluation  # `eval` would shadow the builtin
from monodist.cli.options import (
    Arch,
    Assign,
    Calibration,
    DebugOpt,
    Device,
    DistanceName,
    Engine,
    LabelFormat,
    Precision,
    TrackFormat,
)
from monodist.errors import MonodistError

__all__ = [
    "Arch",
    "Assign",
    "Calibration",
    "Device",
    "DistanceName",
    "Engine",
    "LabelFormat",
    "Precision",
    "TrackFormat",
    "app",
    "main",
]

app = typer.Typer(
    name="monodist",
    help="Find vehicles with a CBAM-YOLOv7 detector and tell how far away each one is.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",  # docstring paragraphs re-wrap instead of keeping line breaks
)


@app.callback()
def _root(ctx: typer.Context, debug: DebugOpt = False) -> None:
    """Find vehicles with a CBAM-YOLOv7 detector and tell how far away each one is."""
    ctx.obj = {"debug": debug}


app.command()(detect.detect)
app.command()(batch.batch)
app.command("eval")(evaluation.eval_)
app.command()(info.info)
app.command()(train.train)
app.command("train-distance")(train.train_distance)
app.command()(export.export)


def main(argv: Sequence[str] | None = None) -> None:
    """Console-script entry point (`monodist`, `python -m monodist`)."""
    try:
        code = app(
            args=None if argv is None else list(argv), prog_name="monodist", standalone_mode=False
        )
    except getattr(_click, "NoArgsIsHelpError", ()):  # `monodist` alone: the help is printed
        sys.exit(2)
    except _click.UsageError as e:
        where = e.ctx.command_path if e.ctx is not None else "monodist"
        print(f"error: {e.format_message()} (see '{where} --help')", file=sys.stderr)
        sys.exit(e.exit_code)
    except _click.ClickException as e:
        print(f"error: {e.format_message()}", file=sys.stderr)
        sys.exit(e.exit_code)
    except Abort:  # Ctrl-C while the options were parsed, before a command ran
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    except MonodistError as e:  # raised outside a command body (should not happen)
        print(f"error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    if isinstance(code, int) and code != 0:  # typer.Exit(n) returns n without standalone mode
        sys.exit(code)
