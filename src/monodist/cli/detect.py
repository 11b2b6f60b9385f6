"""`monodist detect`: boxes and distances for images, image folders, videos and live streams."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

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
    EventsOpt,
    FpsOpt,
    ImgszOpt,
    IouOpt,
    LabelFormat,
    LaneOpt,
    MaxFramesOpt,
    MaxMegapixelsOpt,
    MinDistanceOpt,
    ModelOpt,
    NamesOpt,
    Precision,
    PrecisionOpt,
    QuietOpt,
    RealtimeOpt,
    ReconnectOpt,
    SaveLabelsOpt,
    SaveTracksOpt,
    StreamsOpt,
    ThreadsOpt,
    TrackFormat,
    TrackOpt,
    TtaOpt,
    TtcCautionOpt,
    TtcDangerOpt,
    VidStrideOpt,
    finite,
)
from monodist.errors import MonodistError

if TYPE_CHECKING:
    from monodist.io.events import EventSink
    from monodist.track.stage import TrackingOptions


def detect(
    ctx: typer.Context,
    sources: Annotated[
        list[str],
        typer.Argument(
            help="Images, folders of images (a sequence), globs ('frames/*.png'), videos, "
            "camera indices (0), stream URLs (rtsp://, http://) or - (a video on stdin).",
            show_default=False,
        ),
    ],
    # Input
    fps: FpsOpt = 10.0,
    vid_stride: VidStrideOpt = 1,
    max_frames: MaxFramesOpt = None,
    max_megapixels: MaxMegapixelsOpt = 100.0,
    realtime: RealtimeOpt = False,
    reconnect: ReconnectOpt = 5,
    # Camera
    calib: Annotated[
        Path | None,
        typer.Option(
            help="Calibration file (KITTI, OpenCV YAML/JSON, ...), or a folder with "
            "STEM.txt per image STEM.png.",
            show_default=False,
            rich_help_panel=CAMERA,
        ),
    ] = None,
    camera: CameraOpt = "P2",
    fx: Annotated[
        float | None,
        typer.Option(
            callback=finite,
            help="Focal length in pixels (instead of --calib).",
            rich_help_panel=CAMERA,
        ),
    ] = None,
    fy: Annotated[
        float | None,
        typer.Option(
            callback=finite, help="Vertical focal length. Default: fx.", rich_help_panel=CAMERA
        ),
    ] = None,
    cx: Annotated[
        float | None,
        typer.Option(
            callback=finite,
            help="Principal point x. Default: the frame centre.",
            rich_help_panel=CAMERA,
        ),
    ] = None,
    cy: Annotated[
        float | None,
        typer.Option(
            callback=finite,
            help="Principal point y. Default: the frame centre.",
            rich_help_panel=CAMERA,
        ),
    ] = None,
    hfov: Annotated[
        float | None,
        typer.Option(
            callback=finite,
            help="Horizontal field of view in degrees (an ideal camera).",
            rich_help_panel=CAMERA,
        ),
    ] = None,
    # Model
    model: ModelOpt = None,
    precision: PrecisionOpt = Precision.auto,
    names: NamesOpt = None,
    imgsz: ImgszOpt = None,
    tta: TtaOpt = False,
    conf: ConfOpt = 0.25,
    iou: IouOpt = 0.45,
    classes: ClassesOpt = None,
    device: DeviceOpt = Device.cpu,
    threads: ThreadsOpt = None,
    streams: StreamsOpt = None,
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
        Path, typer.Option(help="Run folder for all outputs.", rich_help_panel=OUTPUT)
    ] = Path("runs/detect"),
    no_frames: Annotated[
        bool,
        typer.Option("--no-frames", help="Do not write annotated frames.", rich_help_panel=OUTPUT),
    ] = False,
    save_video: Annotated[
        bool,
        typer.Option(
            "--save-video",
            help="Write an H.264 OUT/STEM.mp4 per video or image sequence.",
            rich_help_panel=OUTPUT,
        ),
    ] = False,
    save_labels: SaveLabelsOpt = None,
    save_tracks: SaveTracksOpt = None,
    events: EventsOpt = None,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Detect vehicles and estimate their distance in images, folders, videos and live streams.

    Writes OUT/detections.csv (one row per box), OUT/frames/STEM/FRAME.jpg (annotated)
    and, with --save-video, OUT/STEM.mp4 (STEM: the source's file or folder name); with
    tracking, OUT/events.csv and OUT/events/ (warning episodes, thumbnails, timelines).
    Exit status: 0 done, 1 some source failed or some frames could not be decoded (each is
    named; the others are kept), 2 bad input (nothing processed), 130 interrupted (Ctrl-C or
    SIGTERM).
    """
    debug = wants_debug(ctx, debug)
    with user_errors(debug), cli_logging(debug):
        if not debug:
            quiet_opencv()
        from monodist import pipeline
        from monodist.camera import CalibrationSource
        from monodist.cpu import model_streams
        from monodist.detector import OnnxDetector, read_names_file
        from monodist.distance import get_method
        from monodist.io.live import LiveOptions
        from monodist.io.sinks import CsvSink, FrameSink, Sink, optional_sinks

        if not fps > 0:
            raise MonodistError(f"--fps must be a positive number, got {fps:g}")
        _check_unique(sources)
        check_output_folder(out)
        calibration = CalibrationSource.from_options(calib, camera, fx, fy, cx, cy, hfov)
        check_distance_model(distance.value, distance_model)
        method = get_method(distance.value, camera_height, distance_model)
        tracking = tracking_options(track, lane_half_width, ttc_caution, ttc_danger, min_distance)
        # Sinks write nothing until the first frame is done; VideoSink checks for PyAV now.
        sinks: list[Sink] = [CsvSink(out / "detections.csv")]
        if not no_frames:
            sinks.append(FrameSink(out / "frames"))
        sinks += optional_sinks(
            video=out if save_video else None,
            labels=out / "labels" if save_labels is LabelFormat.kitti else None,
            tracks=out / "tracks" if save_tracks is TrackFormat.mot else None,
        )
        event_sink = _event_sink(events, tracking, out)
        if event_sink is not None:
            sinks.append(event_sink)
        device_name = resolve_device(device)
        if streams is None and not _many_frames(sources):
            streams = 1  # nothing to overlap: the model's one run gets every core
        streams, threads = model_streams(streams, threads, device_name)
        model_file, chosen = model_path(model, precision, device_name)
        detector = OnnxDetector(
            model_file,
            names=None if names is None else read_names_file(names),
            imgsz=imgsz,
            conf=conf,
            iou=iou,
            classes=split_classes(classes),
            threads=threads,
            device=device_name,
            streams=streams,
            tta=tta,
        )
        summary = pipeline.run(
            sources,
            detector,
            calibration,
            method,
            sinks,
            progress=not quiet,
            fps=fps,
            vid_stride=vid_stride,
            max_frames=max_frames,
            max_pixels=max_pixels(max_megapixels),
            tracking=tracking,
            live=LiveOptions(realtime=realtime, reconnects=reconnect),
            streams=streams,
        )
        if summary.frames == 0 and summary.failed and not summary.interrupted:
            raise typer.Exit(summary.exit_code)  # each failure has been printed already
        if not quiet or summary.interrupted:
            typer.echo(
                f"{summary.line()}{_events_note(event_sink)}; model {model_file.name}, {chosen}, "
                f"{detector.backend}{_streams_note(streams, threads)}"
            )
        raise typer.Exit(summary.exit_code)


def _many_frames(sources: list[str]) -> bool:
    """Whether every source is a folder, glob or video file, whose frames two model runs can
    overlap: a single image has one frame, and a live source wants each result as soon as it
    can have it (`monodist.cpu.model_streams`)."""
    from monodist.io.live import is_live
    from monodist.io.sources import IMAGE_SUFFIXES

    def single(spec: str) -> bool:
        path = Path(spec)
        return path.suffix.lower() in IMAGE_SUFFIXES and path.is_file()

    return not any(is_live(spec) or single(spec) for spec in sources)


def _streams_note(streams: int, threads: int | None) -> str:
    """How the model ran, where it ran more than one frame at once."""
    if streams == 1:
        return ""
    per_run = "" if threads is None else f" of {threads} thread{'s' * (threads > 1)}"
    return f", {streams} frames at once{per_run}"


def _event_sink(flag: bool | None, tracking: TrackingOptions | None, out: Path) -> EventSink | None:
    """The sink of OUT/events.csv, or None with --no-events or --no-track."""
    from monodist.io.events import EVENTS_CSV, EventSink, resolve_events

    if not resolve_events(flag, tracking is not None) or tracking is None:
        return None
    return EventSink(out / EVENTS_CSV, warning=tracking.warning)


def _events_note(sink: EventSink | None) -> str:
    """'; 2 events' for the summary line, when some source was tracked for events."""
    if sink is None or not sink.tracked:
        return ""
    return f"; {sink.events} event{'s' * (sink.events != 1)}"


def _check_unique(sources: list[str]) -> None:
    """A source given twice would write each of its rows twice, indistinguishable in the CSV."""
    seen: dict[str, str] = {}
    for source in sources:
        path = Path(source)
        key = str(path.resolve()) if path.exists() else source
        if key in seen:
            shown = "" if seen[key] == source else f" (as {seen[key]})"
            raise MonodistError(f"given twice{shown}: name each source once", path=source)
        seen[key] = source
