"""`monodist batch`: detect over a whole archive, resumable, in parallel, optionally on Ray."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from monodist.cli.common import (
    check_distance_model,
    check_output_folder,
    cli_logging,
    max_pixels,
    model_path,
    quiet_opencv,
    resolve_device,
    split_classes,
    tracking_options,
    user_errors,
    wants_debug,
)
from monodist.cli.options import (
    CAMERA,
    INPUT,
    MAX_THREADS,
    MODEL,
    OUTPUT,
    CameraHeightOpt,
    CameraOpt,
    ClassesOpt,
    ConfOpt,
    DebugOpt,
    Device,
    DeviceOpt,
    DistanceModelOpt,
    DistanceName,
    DistanceOpt,
    Engine,
    EventsOpt,
    FpsOpt,
    ImgszOpt,
    IouOpt,
    LaneOpt,
    MaxFramesOpt,
    MaxMegapixelsOpt,
    MinDistanceOpt,
    ModelOpt,
    NamesOpt,
    Precision,
    PrecisionOpt,
    QuietOpt,
    SaveLabelsOpt,
    SaveTracksOpt,
    TrackOpt,
    TtaOpt,
    TtcCautionOpt,
    TtcDangerOpt,
    VidStrideOpt,
)
from monodist.errors import MonodistError


def batch(
    ctx: typer.Context,
    root: Annotated[
        Path,
        typer.Argument(help="Archive folder: videos and image folders, searched recursively."),
    ],
    *,  # keyword-only, so the required --out can sit in the Output group below
    # Input
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Skip inputs done in OUT/manifest.jsonl and unchanged.",
            rich_help_panel=INPUT,
        ),
    ] = False,
    fps: FpsOpt = 10.0,
    vid_stride: VidStrideOpt = 1,
    max_frames: MaxFramesOpt = None,
    max_megapixels: MaxMegapixelsOpt = 100.0,
    # Camera
    calib: Annotated[
        Path | None,
        typer.Option(
            help="One calibration file for every input. Default: the nearest calib.txt / "
            "intrinsics.json / intrinsics.yaml in the input's folder or above.",
            dir_okay=False,
            show_default=False,
            rich_help_panel=CAMERA,
        ),
    ] = None,
    camera: CameraOpt = "P2",
    # Model, and where it runs
    model: ModelOpt = None,
    precision: PrecisionOpt = Precision.auto,
    names: NamesOpt = None,
    imgsz: ImgszOpt = None,
    tta: TtaOpt = False,
    conf: ConfOpt = 0.25,
    iou: IouOpt = 0.45,
    classes: ClassesOpt = None,
    workers: Annotated[
        int | None,
        typer.Option(
            min=1,
            max=MAX_THREADS,
            help="Worker processes. Default: one per core.",
            show_default=False,
            rich_help_panel=MODEL,
        ),
    ] = None,
    threads: Annotated[
        int | None,
        typer.Option(
            min=1,
            max=MAX_THREADS,
            help="onnxruntime threads per worker. Default: cores / workers.",
            show_default=False,
            rich_help_panel=MODEL,
        ),
    ] = None,
    device: DeviceOpt = Device.cpu,
    engine: Annotated[
        Engine, typer.Option(help="local processes or Ray tasks.", rich_help_panel=MODEL)
    ] = Engine.local,
    ray_address: Annotated[
        str | None,
        typer.Option(
            help="Ray cluster to join (auto, ray://HOST:10001). Default: a local Ray instance.",
            show_default=False,
            rich_help_panel=MODEL,
        ),
    ] = None,
    # Distance
    distance: DistanceOpt = DistanceName("fused"),  # type: ignore[assignment]
    camera_height: CameraHeightOpt = None,
    distance_model: DistanceModelOpt = None,
    # Tracking
    track: TrackOpt = True,
    lane_half_width: LaneOpt = 1.8,
    ttc_caution: TtcCautionOpt = 4.0,
    ttc_danger: TtcDangerOpt = 2.0,
    min_distance: MinDistanceOpt = 5.0,
    # Output
    out: Annotated[
        Path,
        typer.Option(help="Output folder (mirrors the archive's tree).", rich_help_panel=OUTPUT),
    ],
    save_video: Annotated[
        bool,
        typer.Option(
            "--save-video", help="Also write OUT/<input>/annotated.mp4.", rich_help_panel=OUTPUT
        ),
    ] = False,
    save_labels: SaveLabelsOpt = None,
    save_tracks: SaveTracksOpt = None,
    events: EventsOpt = None,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Run detect over a whole archive: resumable, in parallel, optionally on Ray.

    Writes OUT/<input>/detections.csv per video or image folder, OUT/manifest.jsonl (one
    line per finished input) and OUT/summary.csv; with tracking, OUT/events.csv (the warning
    episodes of every input; thumbnails in OUT/<input>/events/). Exit status: 0 all done, 1
    some input failed or is partial (frames that cannot be decoded), 2 bad arguments, 130
    interrupted (finish with --resume).
    """
    debug = wants_debug(ctx, debug)
    with user_errors(debug), cli_logging(debug):
        if not debug:
            quiet_opencv()  # also in the workers, which inherit the environment
        from monodist.batch.runner import BatchConfig, default_workers, run_batch
        from monodist.batch.task import DetectOptions, check_options
        from monodist.detector import read_names_file
        from monodist.io.events import resolve_events

        if not fps > 0:
            raise MonodistError(f"--fps must be a positive number, got {fps:g}")
        check_distance_model(distance.value, distance_model)
        check_output_folder(out)
        tracking = tracking_options(track, lane_half_width, ttc_caution, ttc_danger, min_distance)
        cores = default_workers()
        n_workers = workers or cores
        split = split_classes(classes)
        device_name = resolve_device(device)
        model_file, chosen = model_path(model, precision, device_name)
        options = DetectOptions(
            model=model_file.resolve(),
            precision=chosen,
            names=None if names is None else tuple(read_names_file(names)),
            imgsz=imgsz,
            tta=tta,
            conf=conf,
            iou=iou,
            classes=None if split is None else tuple(split),
            distance=distance.value,
            camera_height_m=camera_height,
            distance_model=None if distance_model is None else distance_model.resolve(),
            camera=camera,
            fps=fps,
            vid_stride=vid_stride,
            max_frames=max_frames,
            max_pixels=max_pixels(max_megapixels),
            save_video=save_video,
            save_labels=None if save_labels is None else save_labels.value,
            save_tracks=None if save_tracks is None else save_tracks.value,
            threads=threads or max(1, cores // n_workers),
            device=device_name,
            tracking=tracking,
            events=resolve_events(events, tracking is not None),
        )
        check_options(options)  # a bad model or distance model fails now, not once per input
        if calib is not None:
            from monodist.camera import load_calib

            load_calib(calib, camera)  # a bad --calib too
        summary = run_batch(
            BatchConfig(
                root=root,
                out=out,
                options=options,
                calib=None if calib is None else calib.resolve(),
                workers=n_workers,
                resume=resume,
                engine=engine.value,
                ray_address=ray_address,
                progress=not quiet,
            )
        )
        table = summary.failed_table()
        if table:
            typer.echo(table, err=True)
        if not quiet or summary.interrupted:
            typer.echo(summary.discovery.line())
            typer.echo(summary.line())
        raise typer.Exit(summary.exit_code)
