"""`monodist train` and `monodist train-distance`: the detector and the distance regressor.

Torch commands: they import `monodist.train` inside the function body only, so
`import monodist.cli` and `monodist detect` never load torch. Options left unset (None) take
TrainConfig's / RegressorConfig's own defaults, so the defaults live in one place.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from monodist.cli.common import (
    check_output_file,
    check_output_folder,
    cli_logging,
    require_torch,
    split_classes,
    user_errors,
    wants_debug,
)
from monodist.cli.options import (
    INPUT,
    MAX_IMGSZ,
    MODEL,
    OUTPUT,
    Arch,
    Assign,
    DebugOpt,
    QuietOpt,
    finite,
)
from monodist.errors import MonodistError


def _resume_options(options: dict[str, object]) -> dict[str, object]:
    """A resumed run keeps its saved settings: refuse options it would ignore, and take the
    architecture from the checkpoint unless --arch names it (a different one is refused)."""
    from monodist.train.checkpoint import arch_of, load_checkpoint
    from monodist.train.trainer import RESUME_OVERRIDES, TrainConfig

    ignored = sorted(k for k in options if k not in (*RESUME_OVERRIDES, "arch"))
    if ignored:
        flags = ", ".join("--" + k.replace("_", "-") for k in ignored)
        raise MonodistError(f"--resume continues with the run's saved settings; drop {flags}")
    if "arch" not in options:
        last = Path(options.get("out", TrainConfig.out)) / "last.pt"
        if last.is_file():
            options = {**options, "arch": arch_of(load_checkpoint(last))}
    return options


def train(
    ctx: typer.Context,
    # Input
    data: Annotated[
        Path,
        typer.Option(
            help="KITTI object folder with image_2/ and label_2/.",
            file_okay=False,
            exists=True,
            rich_help_panel=INPUT,
        ),
    ],
    val_data: Annotated[
        Path | None,
        typer.Option(
            help="Validate on this KITTI folder and train on all of --data (no split).",
            file_okay=False,
            exists=True,
            rich_help_panel=INPUT,
        ),
    ] = None,
    split: Annotated[
        float | None,
        typer.Option(
            callback=finite,
            min=0.0,
            max=1.0,
            help="Train fraction of the random split. Default: 0.7.",
            rich_help_panel=INPUT,
        ),
    ] = None,
    seed: Annotated[
        int | None, typer.Option(help="Random seed. Default: 0.", rich_help_panel=INPUT)
    ] = None,
    classes: Annotated[
        str | None,
        typer.Option(
            help="Classes to learn, comma separated. Default: Car,Van,Truck,Pedestrian,Cyclist.",
            rich_help_panel=INPUT,
        ),
    ] = None,
    workers: Annotated[
        int | None, typer.Option(min=0, help="Data loader workers.", rich_help_panel=INPUT)
    ] = None,
    augment: Annotated[
        bool | None,
        typer.Option(
            "--augment/--no-augment", help="Augmentation. Default: on.", rich_help_panel=INPUT
        ),
    ] = None,
    mosaic: Annotated[
        bool | None,
        typer.Option("--mosaic/--no-mosaic", help="Mosaic. Default: off.", rich_help_panel=INPUT),
    ] = None,
    zoom: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            max=1.0,
            rich_help_panel=INPUT,
            help="Share of samples shown as a near-vehicle close-up, not a mosaic. Default: 0.",
        ),
    ] = None,
    occlude: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            max=1.0,
            rich_help_panel=INPUT,
            help="Share of KITTI-shaped samples with a vehicle crop pasted in front of one of "
            "their vehicles, hiding part of it (needs --paste-positions). Default: 0.",
        ),
    ] = None,
    paste_positions: Annotated[
        Path | None,
        typer.Option(
            help="Copy-paste vehicle crops at these boxes (x1 y1 x2 y2 as frame fractions a line).",
            dir_okay=False,
            exists=True,
            rich_help_panel=INPUT,
        ),
    ] = None,
    # Model and how it is trained
    arch: Annotated[
        Arch | None,
        typer.Option(help="Architecture. Default: cbam-yolov7-tiny.", rich_help_panel=MODEL),
    ] = None,
    init: Annotated[
        Path | None,
        typer.Option(
            help="Start from the matching tensors of this checkpoint; 'default' is the shipped "
            "detector (fine-tune it on your data).",
            dir_okay=False,
            rich_help_panel=MODEL,
        ),
    ] = None,
    freeze: Annotated[
        list[str] | None,
        typer.Option(
            help="Keep this part of the --init model as it is: backbone or neck (repeatable). "
            "A frozen backbone halves the step time and spares a small folder's fine-tune "
            "from re-learning the features.",
            rich_help_panel=MODEL,
        ),
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue OUT/last.pt.", rich_help_panel=MODEL)
    ] = False,
    epochs: Annotated[
        int | None, typer.Option(min=1, help="Epochs. Default: 100.", rich_help_panel=MODEL)
    ] = None,
    batch: Annotated[
        int | None, typer.Option(min=1, help="Batch size. Default: 8.", rich_help_panel=MODEL)
    ] = None,
    imgsz: Annotated[
        int | None,
        typer.Option(
            min=32,
            max=MAX_IMGSZ,
            help="Input size (x32), as for detect. Default: 640.",
            rich_help_panel=MODEL,
        ),
    ] = None,
    lr0: Annotated[
        float | None,
        typer.Option(
            callback=finite, help="Initial learning rate. Default: 0.01.", rich_help_panel=MODEL
        ),
    ] = None,
    assign: Annotated[
        Assign | None,
        typer.Option(help="Label assignment. Default: ota.", rich_help_panel=MODEL),
    ] = None,
    val_every: Annotated[
        int | None,
        typer.Option(min=1, help="Validate every N epochs. Default: 1.", rich_help_panel=MODEL),
    ] = None,
    device: Annotated[
        str | None,
        typer.Option(help="auto, cpu, cuda or cuda:N. Default: auto.", rich_help_panel=MODEL),
    ] = None,
    # Output
    out: Annotated[
        Path | None,
        typer.Option(
            help="Run folder. Default: runs/train.", show_default=False, rich_help_panel=OUTPUT
        ),
    ] = None,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Train a detector on KITTI; writes OUT/best.pt, last.pt, results.csv and train.log."""
    debug = wants_debug(ctx, debug)
    with user_errors(debug), cli_logging(debug):
        require_torch()
        from monodist.train.trainer import TrainConfig
        from monodist.train.trainer import train as run_training

        given = {
            "out": out,
            "arch": None if arch is None else arch.value,
            "epochs": epochs,
            "batch": batch,
            "imgsz": imgsz,
            "device": device,
            "init": init,
            "split": split,
            "seed": seed,
            "classes": None if classes is None else tuple(split_classes(classes) or ()),
            "workers": workers,
            "lr0": lr0,
            "augment": augment,
            "mosaic": mosaic,
            "zoom": zoom,
            "occlude": occlude,
            "assign": None if assign is None else assign.value,
            "val_every": val_every,
            "val_data": val_data,
            "paste_positions": paste_positions,
            "freeze": None if not freeze else tuple(freeze),
        }
        options = {key: value for key, value in given.items() if value is not None}
        if out is not None:
            check_output_folder(out, "--out names the run folder")
        if resume:
            options = _resume_options(options)
        best = run_training(TrainConfig(data=data, resume=resume, **options), progress=not quiet)
        if not quiet:
            typer.echo(f"best checkpoint: {best}")


def train_distance(
    ctx: typer.Context,
    *,  # keyword-only, so the required --out can sit in the Output group below
    data: Annotated[
        list[Path],
        typer.Option(
            help="KITTI label folders: object (label_2/ + calib/) or tracking (label_02/ + "
            "calib/); repeat the option for several.",
            file_okay=False,
            exists=True,
            rich_help_panel=INPUT,
        ),
    ],
    epochs: Annotated[
        int | None, typer.Option(min=1, help="Epochs. Default: 120.", rich_help_panel=MODEL)
    ] = None,
    out: Annotated[
        Path,
        typer.Option(
            help="ONNX file to write (a card goes to OUT.json).",
            dir_okay=False,
            rich_help_panel=OUTPUT,
        ),
    ],
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite", help="Replace an existing OUT and its card.", rich_help_panel=OUTPUT
        ),
    ] = False,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Train the `learned` distance method's box-geometry regressor from KITTI labels alone."""
    debug = wants_debug(ctx, debug)
    with user_errors(debug), cli_logging(debug):
        folders = [folder.resolve() for folder in data]
        twice = next((d for d, r in zip(data, folders, strict=True) if folders.count(r) > 1), None)
        if twice is not None:  # its boxes would count twice in training and calibration
            raise MonodistError("--data names this folder twice", path=twice)
        if out.suffix == ".json":
            raise MonodistError("the card is written to OUT.json: name the model .onnx", path=out)
        for target in (out, out.with_suffix(".json")):
            check_output_file(target, overwrite)
        require_torch()
        from monodist.train.distance_regressor import RegressorConfig
        from monodist.train.distance_regressor import train_distance as run_training

        config = RegressorConfig() if epochs is None else RegressorConfig(epochs=epochs)
        report = run_training(
            list(data), out, config, log=(lambda _: None) if quiet else typer.echo
        )
        if not quiet:
            typer.echo(f"wrote {out} ({report.onnx_bytes / 1e3:.0f} kB)")
