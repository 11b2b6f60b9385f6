"""`monodist info`: what an exported ONNX model holds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from monodist.cli.common import user_errors, wants_debug
from monodist.cli.options import DebugOpt


def info(
    ctx: typer.Context,
    model: Annotated[
        Path, typer.Argument(help="ONNX model file.", dir_okay=False, show_default=False)
    ],
    debug: DebugOpt = False,
) -> None:
    """Show what an ONNX model holds: classes, input size, opset, outputs and metadata."""
    debug = wants_debug(ctx, debug)
    with user_errors(debug):
        from monodist.detector import model_info

        details = model_info(model)
        width = max(map(len, details))
        for key, value in details.items():
            typer.echo(f"{key:<{width}}  {value}")
