"""`monodist eval`: detection AP and distance accuracy on labelled KITTI frames."""

from __future__ import annotations

import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Annotated

import typer

from monodist.cli.common import (
    check_output_file,
    check_output_folder,
    cli_logging,
    model_path,
    resolve_device,
    split_classes,
    user_errors,
    wants_debug,
)
from monodist.cli.options import (
    INPUT,
    MAX_IMGSZ,
    MODEL,
    OUTPUT,
    TRACKING,
    CameraHeightOpt,
    DebugOpt,
    Device,
    DeviceOpt,
    DistanceModelOpt,
    DistanceName,
    DistanceOpt,
    Precision,
    PrecisionOpt,
    QuietOpt,
    ThreadsOpt,
    TrackOpt,
    TtaOpt,
    finite,
)
from monodist.errors import MonodistError


def _kitti_classes(value: str | None) -> tuple[str, ...]:
    from monodist.kitti import DEFAULT_CLASSES

    names = split_classes(value)
    if names is None:
        return DEFAULT_CLASSES
    by_lower = {c.lower(): c for c in DEFAULT_CLASSES}
    unknown = [n for n in names if n.lower() not in by_lower]
    if unknown:
        raise MonodistError(
            f"--classes: unknown {', '.join(unknown)}; KITTI classes: {', '.join(DEFAULT_CLASSES)}"
        )
    return tuple(dict.fromkeys(by_lower[n.lower()] for n in names))


def eval_(
    ctx: typer.Context,
    # Input
    data: Annotated[
        Path,
        typer.Option(
            help="KITTI object (image_2/, label_2/, calib/) or tracking (image_02/<seq>/, "
            "label_02/<seq>.txt, calib/<seq>.txt) folder.",
            show_default=False,
            rich_help_panel=INPUT,
        ),
    ],
    classes: Annotated[
        str | None,
        typer.Option(
            help="KITTI classes to evaluate, comma separated. Default: all five.",
            rich_help_panel=INPUT,
        ),
    ] = None,
    max_depth: Annotated[
        float,
        typer.Option(
            callback=finite,
            help="Score objects with 0 < z <= this depth (m).",
            rich_help_panel=INPUT,
        ),
    ] = 80.0,
    # Model: a detector, result files or the labelled boxes
    model: Annotated[
        Path | None,
        typer.Option(
            help="ONNX detector to evaluate. Default: the shipped model.",
            dir_okay=False,
            show_default=False,
            rich_help_panel=MODEL,
        ),
    ] = None,
    precision: PrecisionOpt = Precision.auto,
    pred: Annotated[
        Path | None,
        typer.Option(
            help="Score KITTI result files instead of running a model: one FRAME.txt per "
            "labelled frame (SEQ/FRAME.txt for tracking), from `detect --save-labels kitti` or "
            "any other tool. Distances are the files' locations.",
            file_okay=False,
            show_default=False,
            rich_help_panel=MODEL,
        ),
    ] = None,
    pred_tracks: Annotated[
        Path | None,
        typer.Option(
            help="Score MOTChallenge track files (SEQ.txt per sequence, from `detect "
            "--save-tracks mot` or any tracker) on a KITTI tracking folder: MOTA, IDF1 and ID "
            "switches of the vehicles, class-agnostic; no model run.",
            file_okay=False,
            show_default=False,
            rich_help_panel=MODEL,
        ),
    ] = None,
    gt_boxes: Annotated[
        bool,
        typer.Option(
            "--gt-boxes",
            help="No detector: run the distance methods on the labelled boxes (no images needed).",
            rich_help_panel=MODEL,
        ),
    ] = False,
    conf: Annotated[
        float,
        typer.Option(
            callback=finite,
            min=0.0,
            max=1.0,
            help="Score threshold of the detections whose distances and tracks are scored.",
            rich_help_panel=MODEL,
        ),
    ] = 0.25,
    iou: Annotated[
        float,
        typer.Option(
            callback=finite,
            min=0.0,
            max=1.0,
            help="NMS IoU of the detections whose distances and tracks are scored, as detect's "
            "--iou (AP ranks the boxes of NMS 0.6).",
            rich_help_panel=MODEL,
        ),
    ] = 0.45,
    imgsz: Annotated[
        int | None,
        typer.Option(
            min=32,
            max=MAX_IMGSZ,
            help="Network input size, as for detect. Default: the model's.",
            rich_help_panel=MODEL,
        ),
    ] = None,
    tta: TtaOpt = False,
    threads: ThreadsOpt = None,
    device: DeviceOpt = Device.cpu,
    # Distance
    distance: DistanceOpt = DistanceName("fused"),  # type: ignore[assignment]
    camera_height: CameraHeightOpt = None,
    distance_model: DistanceModelOpt = None,
    # Tracking
    track: TrackOpt = True,
    fps: Annotated[
        float,
        typer.Option(
            callback=finite,
            help="Frame rate of tracking sequences (KITTI's: 10).",
            rich_help_panel=TRACKING,
        ),
    ] = 10.0,
    # Output
    json_path: Annotated[
        Path | None,
        typer.Option(
            "--json", help="Write the metrics as JSON.", dir_okay=False, rich_help_panel=OUTPUT
        ),
    ] = None,
    intervals: Annotated[
        bool,
        typer.Option(
            "--intervals",
            help="Also give 95 % bootstrap intervals of AP, MOTA and IDF1 (2,000 resamples of the "
            "frames, tracking sequences in blocks of 10): how far chance moves them on these "
            "frames.",
            rich_help_panel=OUTPUT,
        ),
    ] = False,
    plots: Annotated[
        Path | None,
        typer.Option(
            help="Write PNG plots into this folder (needs matplotlib).",
            file_okay=False,
            rich_help_panel=OUTPUT,
        ),
    ] = None,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Measure detection AP and distance accuracy on labelled KITTI frames.

    Prints the tables (also in the paper's Table 1 / Table 2 form, as markdown).
    Exit status: 0 done, 2 bad input.
    """
    debug = wants_debug(ctx, debug)
    with user_errors(debug), cli_logging(debug):
        from monodist.evaluate import EvalConfig, evaluate
        from monodist.report import full_report

        given = (model, pred, pred_tracks)
        if gt_boxes + sum(v is not None for v in given) > 1:
            raise MonodistError("give one of --model, --pred, --pred-tracks and --gt-boxes")
        no_model = gt_boxes or pred is not None or pred_tracks is not None
        device_name = resolve_device(device)
        model_file, chosen = (None, "") if no_model else model_path(model, precision, device_name)
        config = EvalConfig(
            data=data,
            model=model_file,
            pred=pred,
            pred_tracks=pred_tracks,
            precision=chosen,
            gt_boxes=gt_boxes,
            distance=distance.value,
            classes=_kitti_classes(classes),
            max_depth_m=max_depth,
            camera_height_m=camera_height,
            distance_model=distance_model,
            conf=conf,
            iou=iou,
            imgsz=imgsz,
            tta=tta,
            threads=threads,
            device=device_name,
            track=track,
            fps=fps,
            intervals=intervals,
        )
        # the outputs checked before the frames run, and the report printed before they are
        # written: a path that fails at the end must not cost the evaluation
        if json_path is not None:
            check_output_file(json_path, overwrite=True)
        if plots is not None:
            from monodist.plots import pyplot

            pyplot()  # matplotlib installed
            check_output_folder(plots, "--plots names the folder of the plots")
        result = evaluate(config, progress=None if quiet else _frame_bar)
        if not quiet:
            typer.echo(full_report(result))
        if json_path is not None:
            _write_json(json_path, result.to_json())
        if plots is not None:
            from monodist.plots import write_plots

            write_plots(result, plots)


def _frame_bar(frames: Sequence) -> Iterator:
    from tqdm import tqdm

    return iter(tqdm(frames, desc="eval", unit="frame", file=sys.stderr, leave=False))


def _write_json(path: Path, report: dict) -> None:
    import json

    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(report, indent=1, allow_nan=False) + "\n", encoding="utf-8")
        tmp.replace(path)  # never a half-written report under the real name
    except OSError as error:
        raise MonodistError(f"cannot write the JSON report ({error})", path=path) from None
