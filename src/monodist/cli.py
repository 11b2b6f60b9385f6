"""The `monodist` command line: wiring only; every command parses, calls library code, exits.

    monodist detect SOURCES... [options]   boxes + distances -> CSV, annotated frames, videos
    monodist info MODEL                    what an exported ONNX model holds

Errors caused by input are `MonodistError`s: printed as one line `error: <message>` on stderr,
exit status 2, no traceback unless `--debug` (given before the command, `monodist --debug
detect ...`, or after it, `monodist detect ... --debug`).

Importing this module is cheap and never imports torch: the library modules a command needs are
imported inside it, and the torch commands (train, export) import `monodist.train` only when
they run.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import traceback
from collections.abc import Iterator, Sequence
from enum import Enum, StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from monodist.distance import available_methods
from monodist.errors import MonodistError

if TYPE_CHECKING:
    from monodist.track.stage import TrackingOptions

app = typer.Typer(
    name="monodist",
    help="Find vehicles with a CBAM-YOLOv7 detector and tell how far away each one is.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",  # docstring paragraphs re-wrap instead of keeping line breaks
)


class Device(StrEnum):
    """Where onnxruntime runs the model (auto: CUDA when this onnxruntime has it, else CPU)."""

    cpu = "cpu"
    cuda = "cuda"
    auto = "auto"


# One member per registered distance method (monodist.distance), so --help lists them.
DistanceName = Enum("DistanceName", {name: name for name in available_methods()}, type=str)
DistanceOpt = Annotated[DistanceName, typer.Option(help="How distances are estimated from boxes.")]

# ---------------------------------------------------------------------------------------------
# Shared options, declared once.


def _finite(value: float | None) -> float | None:
    """Typer callback: refuse nan and inf, which pass every min/max check."""
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"must be a finite number, got {value}")
    return value


DebugOpt = Annotated[
    bool, typer.Option("--debug", help="Show the full traceback of an error.", show_default=False)
]
QuietOpt = Annotated[
    bool, typer.Option("--quiet", "-q", help="No progress bar and no summary line.")
]
ModelOpt = Annotated[
    Path | None,
    typer.Option(
        "--model",
        "-m",
        help="Exported monodist ONNX model. Default: the model installed with monodist.",
        dir_okay=False,
        show_default=False,
    ),
]
NamesOpt = Annotated[
    Path | None,
    typer.Option(
        help="Class names, one per line: overrides the model's (needed for a plain YOLOv7 ONNX).",
        dir_okay=False,
        show_default=False,
    ),
]
CameraOpt = Annotated[
    str, typer.Option(help="Camera to read from a KITTI calib: P0..P3, P_rect_02, K_02.")
]
ImgszOpt = Annotated[
    int | None,
    typer.Option(min=32, help="Long side of the network input. Default: the model's (640)."),
]
ConfOpt = Annotated[
    float, typer.Option(callback=_finite, min=0.0, max=1.0, help="Score threshold.")
]
IouOpt = Annotated[
    float, typer.Option(callback=_finite, min=0.0, max=1.0, help="NMS IoU threshold.")
]
ClassesOpt = Annotated[
    str | None, typer.Option(help="Keep only these classes, comma separated: car,van,truck.")
]
FpsOpt = Annotated[
    float,
    typer.Option(
        callback=_finite, help="Frame rate of image sequences, and of videos whose header has none."
    ),
]
VidStrideOpt = Annotated[int, typer.Option(min=1, help="Keep every N-th frame.")]
MaxFramesOpt = Annotated[
    int | None, typer.Option(min=1, help="Stop each input after N frames.", show_default=False)
]
MaxMegapixelsOpt = Annotated[
    float,
    typer.Option(
        callback=_finite,
        min=0.0,
        help="Refuse images and videos above this many megapixels a frame, read from the file "
        "header before decoding (a small PNG can decode to gigabytes). 0: no limit.",
    ),
]
CameraHeightOpt = Annotated[
    float | None,
    typer.Option(
        callback=_finite,
        min=0.01,
        help="Camera height above the road in metres, for the ground and fused methods. "
        "Default: KITTI's 1.65.",
        show_default=False,
    ),
]
DistanceModelOpt = Annotated[
    Path | None,
    typer.Option(
        help="Distance regressor written by `monodist train-distance`, for the learned and fused "
        "methods. Default: the shipped one.",
        dir_okay=False,
        exists=True,
        show_default=False,
    ),
]
TrackOpt = Annotated[
    bool,
    typer.Option(
        "--track/--no-track",
        help="Track boxes through videos and image sequences: ids, smoothed depth, closing "
        "speed, time to collision, forward-collision warnings.",
    ),
]
LaneOpt = Annotated[
    float,
    typer.Option(
        callback=_finite, min=0.01, help="In the ego path within this lateral offset (m)."
    ),
]
TtcCautionOpt = Annotated[
    float, typer.Option(callback=_finite, min=0.01, help="Caution below this TTC (s).")
]
TtcDangerOpt = Annotated[
    float, typer.Option(callback=_finite, min=0.01, help="Danger below this TTC (s).")
]
MinDistanceOpt = Annotated[
    float,
    typer.Option(
        callback=_finite,
        min=0.0,
        help="Caution for an in-path vehicle nearer than this (m), not receding.",
    ),
]
DeviceOpt = Annotated[Device, typer.Option(help="Run the model on cpu, cuda or auto.")]


class LabelFormat(StrEnum):
    kitti = "kitti"


SaveLabelsOpt = Annotated[
    LabelFormat | None,
    typer.Option(
        help="Also write per-frame result files: kitti writes OUT/labels/STEM/FRAME.txt in the "
        "KITTI results format (score as the 16th field), for the devkit or `eval --pred`.",
        show_default=False,
    ),
]


class Precision(StrEnum):
    """Which shipped model runs: auto picks int8 where the CPU has VNNI and int8 is as accurate
    as fp32 (monodist.cpu)."""

    auto = "auto"
    fp32 = "fp32"
    int8 = "int8"


PrecisionOpt = Annotated[
    Precision,
    typer.Option(
        help="Precision of the shipped model: auto takes int8 where the CPU has VNNI "
        "(about 2x faster there) and the int8 copy is within 0.01 AP50 / 0.02 AP70 of fp32 "
        "on validation (models/README.md), else fp32. Not with --model."
    ),
]
ThreadsOpt = Annotated[
    int | None,
    typer.Option(min=1, help="onnxruntime threads. Default: all cores.", show_default=False),
]


@contextlib.contextmanager
def _user_errors(debug: bool) -> Iterator[None]:
    """Turn a MonodistError into `error: <message>` on stderr and its exit status."""
    try:
        yield
    except MonodistError as e:
        if debug:
            traceback.print_exc()
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(e.exit_code) from None
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        raise typer.Exit(130) from None


class _EchoHandler(logging.Handler):
    """Log records as `warning: ...` / `error: ...` lines on stderr, above any progress bar."""

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm

        try:
            tqdm.write(f"{record.levelname.lower()}: {record.getMessage()}", file=sys.stderr)
        except Exception:
            self.handleError(record)


@contextlib.contextmanager
def _cli_logging(debug: bool) -> Iterator[None]:
    """Show monodist's warnings and errors (debug messages too with --debug) while a command
    runs; the handler is removed afterwards so repeated in-process calls do not stack up."""
    logger = logging.getLogger("monodist")
    handler = _EchoHandler()
    old_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG if debug else logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)


def _debug(ctx: typer.Context, debug: bool) -> bool:
    return debug or bool((ctx.obj or {}).get("debug"))


@app.callback()
def _root(ctx: typer.Context, debug: DebugOpt = False) -> None:
    """Find vehicles with a CBAM-YOLOv7 detector and tell how far away each one is."""
    ctx.obj = {"debug": debug}


# ---------------------------------------------------------------------------------------------
# detect


def _quiet_opencv() -> None:
    """OpenCV and its FFmpeg print their own lines for damaged videos; monodist reports them
    itself, in one line. Must be set before OpenCV opens its first video."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")


def _tracking_options(
    track: bool, lane_half_width: float, ttc_caution: float, ttc_danger: float, min_distance: float
) -> TrackingOptions | None:
    """The tracking stage's options, or None with --no-track."""
    if not track:
        return None
    from monodist.track.stage import TrackingOptions
    from monodist.track.warning import WarningConfig

    return TrackingOptions(
        warning=WarningConfig(lane_half_width, ttc_caution, ttc_danger, min_distance)
    )


def _max_pixels(megapixels: float) -> int | None:
    return None if megapixels == 0 else max(1, round(megapixels * 1e6))


def _split_classes(value: str | None) -> list[str] | None:
    if value is None:
        return None
    names = [name.strip() for name in value.split(",") if name.strip()]
    if not names:
        raise MonodistError("--classes needs at least one class name (e.g. car,van)")
    return names


def _model_path(model: Path | None, precision: Precision = Precision.auto) -> tuple[Path, str]:
    """The model file to run and how it was chosen, e.g. 'int8 (VNNI)' for the shipped one."""
    if model is not None:
        if precision != Precision.auto:
            raise MonodistError("--precision picks a shipped model; with --model the file decides")
        return model, "given"
    from monodist.cpu import choose_precision, cpu_features
    from monodist.detector import default_model_path, int8_loss_of

    cpu = cpu_features()
    int8 = default_model_path("int8") if precision == Precision.auto and cpu.vnni else None
    choice = choose_precision(precision.value, cpu, int8_loss_of(int8) if int8 else None)
    found = default_model_path(choice.precision)
    if found is None:
        raise MonodistError(f"no default model is installed ({choice.label()}); pass --model FILE")
    return found, choice.label()


@app.command()
def detect(
    ctx: typer.Context,
    sources: Annotated[
        list[str],
        typer.Argument(
            help="Images, folders of images (a sequence), globs ('frames/*.png') or videos.",
            show_default=False,
        ),
    ],
    model: ModelOpt = None,
    precision: PrecisionOpt = Precision.auto,
    names: NamesOpt = None,
    calib: Annotated[
        Path | None,
        typer.Option(
            help="Calibration file (KITTI, OpenCV YAML/JSON, ...), or a folder with "
            "STEM.txt per image STEM.png.",
            show_default=False,
        ),
    ] = None,
    camera: CameraOpt = "P2",
    fx: Annotated[
        float | None,
        typer.Option(callback=_finite, help="Focal length in pixels (instead of --calib)."),
    ] = None,
    fy: Annotated[
        float | None, typer.Option(callback=_finite, help="Vertical focal length. Default: fx.")
    ] = None,
    cx: Annotated[
        float | None,
        typer.Option(callback=_finite, help="Principal point x. Default: the frame centre."),
    ] = None,
    cy: Annotated[
        float | None,
        typer.Option(callback=_finite, help="Principal point y. Default: the frame centre."),
    ] = None,
    hfov: Annotated[
        float | None,
        typer.Option(
            callback=_finite, help="Horizontal field of view in degrees (an ideal camera)."
        ),
    ] = None,
    imgsz: ImgszOpt = None,
    conf: ConfOpt = 0.25,
    iou: IouOpt = 0.45,
    classes: ClassesOpt = None,
    distance: DistanceOpt = DistanceName("fused"),  # type: ignore[assignment]
    camera_height: CameraHeightOpt = None,
    distance_model: DistanceModelOpt = None,
    device: DeviceOpt = Device.cpu,
    threads: ThreadsOpt = None,
    out: Annotated[Path, typer.Option(help="Run folder for all outputs.")] = Path("runs/detect"),
    no_frames: Annotated[
        bool, typer.Option("--no-frames", help="Do not write annotated frames.")
    ] = False,
    save_video: Annotated[
        bool,
        typer.Option(
            "--save-video", help="Write an H.264 OUT/STEM.mp4 per video or image sequence."
        ),
    ] = False,
    save_labels: SaveLabelsOpt = None,
    fps: FpsOpt = 10.0,
    vid_stride: VidStrideOpt = 1,
    max_frames: MaxFramesOpt = None,
    max_megapixels: MaxMegapixelsOpt = 100.0,
    track: TrackOpt = True,
    lane_half_width: LaneOpt = 1.8,
    ttc_caution: TtcCautionOpt = 4.0,
    ttc_danger: TtcDangerOpt = 2.0,
    min_distance: MinDistanceOpt = 5.0,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Detect vehicles and estimate their distance in images, image folders and videos.

    Writes OUT/detections.csv (one row per box), OUT/frames/STEM/FRAME.jpg (annotated)
    and, with --save-video, OUT/STEM.mp4 (STEM: the source's file or folder name).
    Exit status: 0 done, 1 some source failed or some frames could not be decoded (each is
    named; the others are kept), 2 bad input (nothing processed), 130 interrupted.
    """
    debug = _debug(ctx, debug)
    with _user_errors(debug), _cli_logging(debug):
        if not debug:
            _quiet_opencv()
        from monodist import pipeline
        from monodist.camera import CalibrationSource
        from monodist.detector import OnnxDetector, read_names_file
        from monodist.distance import get_method
        from monodist.io.sinks import CsvSink, FrameSink, Sink, VideoSink

        if not fps > 0:
            raise MonodistError(f"--fps must be a positive number, got {fps:g}")
        calibration = CalibrationSource.from_options(calib, camera, fx, fy, cx, cy, hfov)
        _check_distance_model(distance.value, distance_model)
        method = get_method(distance.value, camera_height, distance_model)
        # Sinks write nothing until the first frame is done; VideoSink checks for PyAV now.
        sinks: list[Sink] = [CsvSink(out / "detections.csv")]
        if not no_frames:
            sinks.append(FrameSink(out / "frames"))
        if save_video:
            sinks.append(VideoSink(out))
        if save_labels is LabelFormat.kitti:
            from monodist.io.kitti_results import KittiLabelSink

            sinks.append(KittiLabelSink(out / "labels"))
        model_file, chosen = _model_path(model, precision)
        detector = OnnxDetector(
            model_file,
            names=None if names is None else read_names_file(names),
            imgsz=imgsz,
            conf=conf,
            iou=iou,
            classes=_split_classes(classes),
            threads=threads,
            device=device.value,
        )
        tracking = _tracking_options(track, lane_half_width, ttc_caution, ttc_danger, min_distance)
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
            max_pixels=_max_pixels(max_megapixels),
            tracking=tracking,
        )
        if summary.frames == 0 and summary.failed and not summary.interrupted:
            raise typer.Exit(summary.exit_code)  # each failure has been printed already
        if not quiet or summary.interrupted:
            typer.echo(f"{summary.line()}; model {model_file.name}, {chosen}")
        raise typer.Exit(summary.exit_code)


# ---------------------------------------------------------------------------------------------
# batch


class Engine(StrEnum):
    local = "local"
    ray = "ray"


@app.command()
def batch(
    ctx: typer.Context,
    root: Annotated[
        Path,
        typer.Argument(help="Archive folder: videos and image folders, searched recursively."),
    ],
    out: Annotated[Path, typer.Option(help="Output folder (mirrors the archive's tree).")],
    calib: Annotated[
        Path | None,
        typer.Option(
            help="One calibration file for every input. Default: the nearest calib.txt / "
            "intrinsics.json / intrinsics.yaml in the input's folder or above.",
            dir_okay=False,
            show_default=False,
        ),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(min=1, help="Worker processes. Default: one per core.", show_default=False),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option("--resume", help="Skip inputs done in OUT/manifest.jsonl and unchanged."),
    ] = False,
    engine: Annotated[Engine, typer.Option(help="local processes or Ray tasks.")] = Engine.local,
    ray_address: Annotated[
        str | None,
        typer.Option(
            help="Ray cluster to join (auto, ray://HOST:10001). Default: a local Ray instance.",
            show_default=False,
        ),
    ] = None,
    model: ModelOpt = None,
    precision: PrecisionOpt = Precision.auto,
    names: NamesOpt = None,
    camera: CameraOpt = "P2",
    imgsz: ImgszOpt = None,
    conf: ConfOpt = 0.25,
    iou: IouOpt = 0.45,
    classes: ClassesOpt = None,
    distance: DistanceOpt = DistanceName("fused"),  # type: ignore[assignment]
    camera_height: CameraHeightOpt = None,
    distance_model: DistanceModelOpt = None,
    threads: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="onnxruntime threads per worker. Default: cores / workers.",
            show_default=False,
        ),
    ] = None,
    save_video: Annotated[
        bool, typer.Option("--save-video", help="Also write OUT/<input>/annotated.mp4.")
    ] = False,
    save_labels: SaveLabelsOpt = None,
    fps: FpsOpt = 10.0,
    vid_stride: VidStrideOpt = 1,
    max_frames: MaxFramesOpt = None,
    max_megapixels: MaxMegapixelsOpt = 100.0,
    track: TrackOpt = True,
    lane_half_width: LaneOpt = 1.8,
    ttc_caution: TtcCautionOpt = 4.0,
    ttc_danger: TtcDangerOpt = 2.0,
    min_distance: MinDistanceOpt = 5.0,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Run detect over a whole archive: resumable, in parallel, optionally on Ray.

    Writes OUT/<input>/detections.csv per video or image folder, OUT/manifest.jsonl (one
    line per finished input) and OUT/summary.csv. Exit status: 0 all done, 1 some input
    failed or is partial (frames that cannot be decoded), 2 bad arguments, 130 interrupted
    (finish with --resume).
    """
    debug = _debug(ctx, debug)
    with _user_errors(debug), _cli_logging(debug):
        if not debug:
            _quiet_opencv()  # also in the workers, which inherit the environment
        from monodist.batch.runner import BatchConfig, default_workers, run_batch
        from monodist.batch.task import DetectOptions
        from monodist.detector import read_names_file

        if not fps > 0:
            raise MonodistError(f"--fps must be a positive number, got {fps:g}")
        _check_distance_model(distance.value, distance_model)
        if distance_model is not None:  # a bad file fails here, once, not in every worker
            from monodist.distance import get_method

            get_method(distance.value, camera_height, distance_model)
        cores = default_workers()
        n_workers = workers or cores
        split = _split_classes(classes)
        model_file, chosen = _model_path(model, precision)
        options = DetectOptions(
            model=model_file.resolve(),
            precision=chosen,
            names=None if names is None else tuple(read_names_file(names)),
            imgsz=imgsz,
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
            max_pixels=_max_pixels(max_megapixels),
            save_video=save_video,
            save_labels=None if save_labels is None else save_labels.value,
            threads=threads or max(1, cores // n_workers),
            tracking=_tracking_options(
                track, lane_half_width, ttc_caution, ttc_danger, min_distance
            ),
        )
        if calib is not None:
            from monodist.camera import load_calib

            load_calib(calib, camera)  # a bad --calib fails now, not once per input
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


# ---------------------------------------------------------------------------------------------
# eval


def _kitti_classes(value: str | None) -> tuple[str, ...]:
    from monodist.kitti import DEFAULT_CLASSES

    names = _split_classes(value)
    if names is None:
        return DEFAULT_CLASSES
    by_lower = {c.lower(): c for c in DEFAULT_CLASSES}
    unknown = [n for n in names if n.lower() not in by_lower]
    if unknown:
        raise MonodistError(
            f"--classes: unknown {', '.join(unknown)}; KITTI classes: {', '.join(DEFAULT_CLASSES)}"
        )
    return tuple(dict.fromkeys(by_lower[n.lower()] for n in names))


@app.command("eval")
def eval_(
    ctx: typer.Context,
    data: Annotated[
        Path,
        typer.Option(
            help="KITTI object (image_2/, label_2/, calib/) or tracking (image_02/<seq>/, "
            "label_02/<seq>.txt, calib/<seq>.txt) folder.",
            show_default=False,
        ),
    ],
    model: Annotated[
        Path | None,
        typer.Option(
            help="ONNX detector to evaluate. Default: the shipped model.",
            dir_okay=False,
            show_default=False,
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
        ),
    ] = None,
    gt_boxes: Annotated[
        bool,
        typer.Option(
            "--gt-boxes",
            help="No detector: run the distance methods on the labelled boxes (no images needed).",
        ),
    ] = False,
    distance: DistanceOpt = DistanceName("fused"),  # type: ignore[assignment]
    camera_height: CameraHeightOpt = None,
    distance_model: DistanceModelOpt = None,
    classes: Annotated[
        str | None,
        typer.Option(help="KITTI classes to evaluate, comma separated. Default: all five."),
    ] = None,
    max_depth: Annotated[
        float, typer.Option(callback=_finite, help="Score objects with 0 < z <= this depth (m).")
    ] = 80.0,
    conf: Annotated[
        float,
        typer.Option(
            callback=_finite,
            min=0.0,
            max=1.0,
            help="Score threshold of the detections whose distances are scored.",
        ),
    ] = 0.25,
    imgsz: Annotated[
        int | None,
        typer.Option(min=32, help="Long side of the network input. Default: the model's."),
    ] = None,
    threads: ThreadsOpt = None,
    track: TrackOpt = True,
    fps: Annotated[
        float,
        typer.Option(callback=_finite, help="Frame rate of tracking sequences (KITTI's: 10)."),
    ] = 10.0,
    json_path: Annotated[
        Path | None,
        typer.Option("--json", help="Write the metrics as JSON.", dir_okay=False),
    ] = None,
    plots: Annotated[
        Path | None,
        typer.Option(help="Write PNG plots into this folder (needs matplotlib).", file_okay=False),
    ] = None,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Measure detection AP and distance accuracy on labelled KITTI frames.

    Prints the tables (also in the paper's Table 1 / Table 2 form, as markdown).
    Exit status: 0 done, 2 bad input.
    """
    debug = _debug(ctx, debug)
    with _user_errors(debug), _cli_logging(debug):
        from monodist.evaluate import EvalConfig, evaluate
        from monodist.report import full_report

        if gt_boxes + (model is not None) + (pred is not None) > 1:
            raise MonodistError("give one of --model, --pred and --gt-boxes")
        no_model = gt_boxes or pred is not None
        model_file, chosen = (None, "") if no_model else _model_path(model, precision)
        config = EvalConfig(
            data=data,
            model=model_file,
            pred=pred,
            precision=chosen,
            gt_boxes=gt_boxes,
            distance=distance.value,
            classes=_kitti_classes(classes),
            max_depth_m=max_depth,
            camera_height_m=camera_height,
            distance_model=distance_model,
            conf=conf,
            imgsz=imgsz,
            threads=threads,
            track=track,
            fps=fps,
        )
        result = evaluate(config, progress=None if quiet else _frame_bar)
        if json_path is not None:
            _write_json(json_path, result.to_json())
        if plots is not None:
            from monodist.plots import write_plots

            write_plots(result, plots)
        if not quiet:
            typer.echo(full_report(result))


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


# ---------------------------------------------------------------------------------------------
# info


@app.command()
def info(
    ctx: typer.Context,
    model: Annotated[
        Path, typer.Argument(help="ONNX model file.", dir_okay=False, show_default=False)
    ],
    debug: DebugOpt = False,
) -> None:
    """Show what an ONNX model holds: classes, input size, opset, outputs and metadata."""
    debug = _debug(ctx, debug)
    with _user_errors(debug):
        from monodist.detector import model_info

        details = model_info(model)
        width = max(map(len, details))
        for key, value in details.items():
            typer.echo(f"{key:<{width}}  {value}")


# ---------------------------------------------------------------------------------------------
# train / export: the torch commands. They import monodist.train inside the function body only,
# so `import monodist.cli` and `monodist detect` never load torch. Options left unset (None) take
# TrainConfig's / export_from_checkpoint's own defaults, so the defaults live in one place.


class Arch(StrEnum):
    """Detector architectures (monodist.train.model.ARCHS; a test keeps the two equal)."""

    yolov7 = "yolov7"
    yolov7_tiny = "yolov7-tiny"
    cbam_yolov7 = "cbam-yolov7"
    cbam_yolov7_tiny = "cbam-yolov7-tiny"


class Calibration(StrEnum):
    """int8 activation-range methods (monodist.train.export.CALIBRATIONS; a test keeps both)."""

    entropy = "entropy"
    minmax = "minmax"
    percentile = "percentile"


class Assign(StrEnum):
    """Label assignment: YOLOv7's SimOTA-style ("ota") or YOLOv5's ratio rule."""

    ota = "ota"
    yolov5 = "yolov5"


def _torch_available() -> None:
    import importlib.util

    if importlib.util.find_spec("torch") is None:
        raise MonodistError('this command needs PyTorch: pip install "monodist[train]"')


def _check_distance_model(method: str, model: Path | None) -> None:
    """--distance-model only means something to the methods that run the regressor."""
    if model is not None and method not in ("learned", "fused"):
        raise MonodistError(f"--distance-model is for --distance learned or fused, not {method}")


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


@app.command()
def train(
    ctx: typer.Context,
    data: Annotated[
        Path,
        typer.Option(
            help="KITTI object folder with image_2/ and label_2/.", file_okay=False, exists=True
        ),
    ],
    out: Annotated[
        Path | None, typer.Option(help="Run folder. Default: runs/train.", show_default=False)
    ] = None,
    arch: Annotated[
        Arch | None, typer.Option(help="Architecture. Default: cbam-yolov7-tiny.")
    ] = None,
    epochs: Annotated[int | None, typer.Option(min=1, help="Epochs. Default: 100.")] = None,
    batch: Annotated[int | None, typer.Option(min=1, help="Batch size. Default: 8.")] = None,
    imgsz: Annotated[
        int | None, typer.Option(min=32, help="Long side of the input (x32). Default: 640.")
    ] = None,
    device: Annotated[
        str | None, typer.Option(help="auto, cpu, cuda or cuda:N. Default: auto.")
    ] = None,
    init: Annotated[
        Path | None,
        typer.Option(
            help="Start from the matching tensors of this checkpoint; 'default' is the shipped "
            "detector (fine-tune it on your data).",
            dir_okay=False,
        ),
    ] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue OUT/last.pt.")] = False,
    split: Annotated[
        float | None,
        typer.Option(
            callback=_finite,
            min=0.0,
            max=1.0,
            help="Train fraction of the random split. Default: 0.7.",
        ),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed. Default: 0.")] = None,
    classes: Annotated[
        str | None,
        typer.Option(
            help="Classes to learn, comma separated. Default: Car,Van,Truck,Pedestrian,Cyclist."
        ),
    ] = None,
    workers: Annotated[int | None, typer.Option(min=0, help="Data loader workers.")] = None,
    lr0: Annotated[
        float | None, typer.Option(callback=_finite, help="Initial learning rate. Default: 0.01.")
    ] = None,
    augment: Annotated[
        bool | None, typer.Option("--augment/--no-augment", help="Augmentation. Default: on.")
    ] = None,
    mosaic: Annotated[
        bool | None, typer.Option("--mosaic/--no-mosaic", help="Mosaic. Default: off.")
    ] = None,
    assign: Annotated[Assign | None, typer.Option(help="Label assignment. Default: ota.")] = None,
    val_every: Annotated[
        int | None, typer.Option(min=1, help="Validate every N epochs. Default: 1.")
    ] = None,
    val_data: Annotated[
        Path | None,
        typer.Option(
            help="Validate on this KITTI folder and train on all of --data (no split).",
            file_okay=False,
            exists=True,
        ),
    ] = None,
    paste_positions: Annotated[
        Path | None,
        typer.Option(
            help="Copy-paste vehicle crops at these boxes (x1 y1 x2 y2 as frame fractions a line).",
            dir_okay=False,
            exists=True,
        ),
    ] = None,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Train a detector on KITTI; writes OUT/best.pt, last.pt, results.csv and train.log."""
    debug = _debug(ctx, debug)
    with _user_errors(debug), _cli_logging(debug):
        _torch_available()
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
            "classes": None if classes is None else tuple(_split_classes(classes) or ()),
            "workers": workers,
            "lr0": lr0,
            "augment": augment,
            "mosaic": mosaic,
            "assign": None if assign is None else assign.value,
            "val_every": val_every,
            "val_data": val_data,
            "paste_positions": paste_positions,
        }
        options = {key: value for key, value in given.items() if value is not None}
        if resume:
            options = _resume_options(options)
        best = run_training(TrainConfig(data=data, resume=resume, **options), progress=not quiet)
        if not quiet:
            typer.echo(f"best checkpoint: {best}")


@app.command("train-distance")
def train_distance(
    ctx: typer.Context,
    data: Annotated[
        list[Path],
        typer.Option(
            help="KITTI label folders: object (label_2/ + calib/) or tracking (label_02/ + "
            "calib/); repeat the option for several.",
            file_okay=False,
            exists=True,
        ),
    ],
    out: Annotated[
        Path, typer.Option(help="ONNX file to write (a card goes to OUT.json).", dir_okay=False)
    ],
    epochs: Annotated[int | None, typer.Option(min=1, help="Epochs. Default: 120.")] = None,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Train the `learned` distance method's box-geometry regressor from KITTI labels alone."""
    debug = _debug(ctx, debug)
    with _user_errors(debug), _cli_logging(debug):
        _torch_available()
        from monodist.train.distance_regressor import RegressorConfig
        from monodist.train.distance_regressor import train_distance as run_training

        config = RegressorConfig() if epochs is None else RegressorConfig(epochs=epochs)
        report = run_training(
            list(data), out, config, log=(lambda _: None) if quiet else typer.echo
        )
        if not quiet:
            typer.echo(f"wrote {out} ({report.onnx_bytes / 1e3:.0f} kB)")


@app.command()
def export(
    ctx: typer.Context,
    weights: Annotated[
        Path | None,
        typer.Option(
            help="Checkpoint (best.pt). Without it: random weights of --arch (smoke tests).",
            dir_okay=False,
            show_default=False,
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--output",
            "--out",
            "-o",
            help="ONNX file to write. Default: WEIGHTS with .onnx.",
            dir_okay=False,
        ),
    ] = None,
    arch: Annotated[
        Arch | None, typer.Option(help="Architecture (needed for random weights).")
    ] = None,
    imgsz: Annotated[int, typer.Option(min=32, help="Default input long side.")] = 640,
    opset: Annotated[int, typer.Option(min=11, help="ONNX opset.")] = 17,
    int8: Annotated[
        bool, typer.Option("--int8", help="Also write a static int8 copy, STEM-int8.onnx.")
    ] = False,
    calib_images: Annotated[
        Path | None, typer.Option(help="Images to calibrate --int8 on (a folder or one file).")
    ] = None,
    calibration: Annotated[
        Calibration,
        typer.Option(help="How --int8 sets activation ranges (entropy: closest to fp32)."),
    ] = Calibration.entropy,
    num_classes: Annotated[
        int | None, typer.Option(min=1, help="Classes of random weights (without --names).")
    ] = None,
    names: NamesOpt = None,
    training_data: Annotated[
        str | None, typer.Option(help="Description of the training data, for the metadata.")
    ] = None,
    verify: Annotated[
        bool, typer.Option("--verify/--no-verify", help="Check onnxruntime against PyTorch.")
    ] = True,
    quiet: QuietOpt = False,
    debug: DebugOpt = False,
) -> None:
    """Export a checkpoint to the ONNX file `monodist detect` runs, verified against PyTorch."""
    debug = _debug(ctx, debug)
    with _user_errors(debug), _cli_logging(debug):
        if out is None:
            if weights is None:
                raise MonodistError("pass a checkpoint, or --arch ARCH --out FILE (random weights)")
            out = weights.with_suffix(".onnx")
        _torch_available()
        from monodist.detector import read_names_file
        from monodist.train.export import export_from_checkpoint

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


def main(argv: Sequence[str] | None = None) -> None:
    """Console-script entry point (`monodist`, `python -m monodist`)."""
    try:
        app(args=None if argv is None else list(argv), prog_name="monodist")
    except MonodistError as e:  # raised outside a command body (should not happen)
        print(f"error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
