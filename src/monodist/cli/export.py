"""`monodist export`: a checkpoint to the ONNX file `monodist detect` runs.

A torch command: it imports `monodist.train` inside the function body only, so
`import monodist.cli` never loads torch. Options left unset (None) take
export_from_checkpoint's own defaults.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from monodist.cli.common import (
    check_output_file,
    cli_logging,
    require_torch,
    user_errors,
    wants_debug,
)
from monodist.cli.options import (
    INPUT,
    MAX_IMGSZ,
    MODEL,
    OUTPUT,
    Arch,
    Calibration,
    DebugOpt,
    NamesOpt,
    QuietOpt,
)
from monodist.errors import MonodistError


def export(
    ctx: typer.Context,
    # Input
    weights: Annotated[
        Path | None,
        typer.Option(
            help="Checkpoint (best.pt). Without it: random weights of --arch (smoke tests).",
            dir_okay=False,
            show_default=False,
            rich_help_panel=INPUT,
        ),
    ] = None,
    calib_images: Annotated[
        Path | None,
        typer.Option(
            help="Images to calibrate --int8 on (a folder or one file).", rich_help_panel=INPUT
        ),
    ] = None,
    # Model
    arch: Annotated[
        Arch | None,
        typer.Option(help="Architecture (needed for random weights).", rich_help_panel=MODEL),
    ] = None,
    num_classes: Annotated[
        int | None,
        typer.Option(
            min=1, help="Classes of random weights (without --names).", rich_help_panel=MODEL
        ),
    ] = None,
    names: NamesOpt = None,
    imgsz: Annotated[
        int,
        typer.Option(min=32, max=MAX_IMGSZ, help="Default input long side.", rich_help_panel=MODEL),
    ] = 640,
    opset: Annotated[int, typer.Option(min=11, help="ONNX opset.", rich_help_panel=MODEL)] = 17,
    int8: Annotated[
        bool,
        typer.Option(
            "--int8",
            help="Also write a static int8 copy, STEM-int8.onnx.",
            rich_help_panel=MODEL,
        ),
    ] = False,
    calibration: Annotated[
        Calibration,
        typer.Option(
            help="How --int8 sets activation ranges (mse: least rounding error, closest to fp32).",
            rich_help_panel=MODEL,
        ),
    ] = Calibration.mse,
    training_data: Annotated[
        str | None,
        typer.Option(
            help="Description of the training data, for the metadata.", rich_help_panel=MODEL
        ),
    ] = None,
    # Output
    out: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "--out",
            "-o",
            help="ONNX file to write. Default: WEIGHTS with .onnx.",
            dir_okay=False,
            rich_help_panel=OUTPUT,
        ),
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite",
            help="Replace an existing OUT (and its int8 copy).",
            rich_help_panel=OUTPUT,
        ),
    ] = False,
    verify: Annotated[
        bool,
        typer.Option(
            "--verify/--no-verify",
            help="Check onnxruntime against PyTorch.",
            rich_help_panel=OUTPUT,
        ),
    ] = True,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Export a checkpoint to the ONNX file `monodist detect` runs, verified against PyTorch."""
    debug = wants_debug(ctx, debug)
    with user_errors(debug), cli_logging(debug):
        if out is None:
            if weights is None:
                raise MonodistError("pass a checkpoint, or --arch ARCH --out FILE (random weights)")
            out = weights.with_suffix(".onnx")
        require_torch()
        from monodist.detector import read_names_file
        from monodist.train.export import export_from_checkpoint, int8_path

        for target in (out, int8_path(out)) if int8 else (out,):
            check_output_file(target, overwrite)

        report = export_from_checkpoint(
            weights,
            None if arch is None else arch.value,
            out,
            imgsz=imgsz,
            opset=opset,
            int8=int8,
            calib_images=calib_images,
            calibration=calibration.value,
            num_classes=num_classes,
            names=None if names is None else read_names_file(names),
            training_data=training_data,
            verify=verify,
        )
        if quiet:
            return
        meta = report.metadata
        typer.echo(
            f"wrote {report.path} ({report.file_bytes / 1e6:.1f} MB, {meta.arch}, opset "
            f"{report.opset}, classes {', '.join(meta.names)}) in {report.export_s:.1f} s"
        )
        for p in report.parity:
            typer.echo(
                f"  verified at {p.batch}x3x{p.height}x{p.width}: max relative difference "
                f"{p.max_rel_diff:.2e}"
            )
        if report.int8 is not None:
            q = report.int8
            typer.echo(
                f"wrote {q.path} ({q.int8_bytes / 1e6:.1f} MB, {q.size_ratio:.2f}x the size; "
                f"{q.int8_ms:.1f} ms vs {q.fp32_ms:.1f} ms fp32 at {q.timing_hw[1]}x"
                f"{q.timing_hw[0]}, {q.num_calib_images} calibration images)"
            )
