"""The options that several commands share, declared once as `Annotated` aliases, and the
enums behind every choice option.

Each option sits in one help panel; the commands' own options use the same panel names, so
`--help` reads Input, Camera, Model, Distance, Tracking, Output for every command.
"""

from __future__ import annotations

import math
from enum import Enum, StrEnum
from pathlib import Path
from typing import Annotated

import typer

from monodist.distance import available_methods

# Help panels.
INPUT = "Input"  # what is read: sources, data folders, frame selection
CAMERA = "Camera"  # intrinsics: calib files, focal length, field of view
MODEL = "Model"  # which detector runs (or is trained or exported), its thresholds, where it runs
DISTANCE = "Distance"  # how distances are estimated from boxes
TRACKING = "Tracking"  # tracks, closing speed, time to collision, warnings
OUTPUT = "Output"  # what is written or printed


def finite(value: float | None) -> float | None:
    """Typer callback: refuse nan and inf, which pass every min/max check."""
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"must be a finite number, got {value}")
    return value


# ---------------------------------------------------------------------------------------------
# Choices.


class Device(StrEnum):
    """Where onnxruntime runs the model (auto: CUDA when this onnxruntime has it, else OpenVINO
    where its plugin is installed and the CPU runs bf16, else the CPU provider)."""

    cpu = "cpu"
    openvino = "openvino"
    cuda = "cuda"
    auto = "auto"


# One member per registered distance method (monodist.distance), so --help lists them.
DistanceName = Enum("DistanceName", {name: name for name in available_methods()}, type=str)


class LabelFormat(StrEnum):
    kitti = "kitti"


class TrackFormat(StrEnum):
    mot = "mot"


class Precision(StrEnum):
    """Which shipped model runs: auto picks int8 where the CPU has VNNI and int8 is as accurate
    as fp32 (monodist.cpu)."""

    auto = "auto"
    fp32 = "fp32"
    int8 = "int8"


class Engine(StrEnum):
    local = "local"
    ray = "ray"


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
    mse = "mse"
    percentile = "percentile"


class Assign(StrEnum):
    """Label assignment: YOLOv7's SimOTA-style ("ota") or YOLOv5's ratio rule."""

    ota = "ota"
    yolov5 = "yolov5"


# ---------------------------------------------------------------------------------------------
# Input

FpsOpt = Annotated[
    float,
    typer.Option(
        callback=finite,
        help="Frame rate of image sequences, and of videos whose header has none.",
        rich_help_panel=INPUT,
    ),
]
VidStrideOpt = Annotated[
    int, typer.Option(min=1, help="Keep every N-th frame.", rich_help_panel=INPUT)
]
MaxFramesOpt = Annotated[
    int | None,
    typer.Option(
        min=1, help="Stop each input after N frames.", show_default=False, rich_help_panel=INPUT
    ),
]
MaxMegapixelsOpt = Annotated[
    float,
    typer.Option(
        callback=finite,
        min=0.0,
        help="Refuse images and videos above this many megapixels a frame, read from the file "
        "header before decoding (a small PNG can decode to gigabytes). 0: no limit.",
        rich_help_panel=INPUT,
    ),
]
RealtimeOpt = Annotated[
    bool,
    typer.Option(
        "--realtime",
        help="Live sources (camera, stream, -): process only the newest frame, dropping those "
        "that arrive while one is processed, so latency stays bounded (the summary counts "
        "them). Default: every frame, in order.",
        rich_help_panel=INPUT,
    ),
]
ReconnectOpt = Annotated[
    int,
    typer.Option(
        min=0,
        help="Live sources: reconnect a lost stream up to N times (waiting 0.5 s, doubling up "
        "to 8 s) before it fails. 0: fail at once.",
        rich_help_panel=INPUT,
    ),
]

# ---------------------------------------------------------------------------------------------
# Camera

CameraOpt = Annotated[
    str,
    typer.Option(
        help="Camera to read from a KITTI calib: P0..P3, P_rect_02, K_02.", rich_help_panel=CAMERA
    ),
]

# ---------------------------------------------------------------------------------------------
# Model

ModelOpt = Annotated[
    Path | None,
    typer.Option(
        "--model",
        "-m",
        help="Exported monodist ONNX model. Default: the model installed with monodist.",
        dir_okay=False,
        show_default=False,
        rich_help_panel=MODEL,
    ),
]
PrecisionOpt = Annotated[
    Precision,
    typer.Option(
        help="Precision of the shipped model: auto takes int8 where the CPU has VNNI "
        "(about 2x faster there) and the int8 copy is within 0.01 AP50 / 0.02 AP70 of fp32 "
        "on validation (models/README.md), else fp32. Not with --model.",
        rich_help_panel=MODEL,
    ),
]
NamesOpt = Annotated[
    Path | None,
    typer.Option(
        help="Class names, one per line: overrides the model's (needed for a plain YOLOv7 ONNX).",
        dir_okay=False,
        show_default=False,
        rich_help_panel=MODEL,
    ),
]
# Beyond these a run cannot be meant: a 100000 px input asks for tens of GB before the first
# frame, and onnxruntime stalls creating 100000 threads.
MAX_IMGSZ = 8192
MAX_THREADS = 1024
ImgszOpt = Annotated[
    int | None,
    typer.Option(
        min=32,
        max=MAX_IMGSZ,
        help="Network input size: the long side before the frame fills its rectangle (KITTI "
        "at 640 runs at 736x224). Default: the model's (640).",
        rich_help_panel=MODEL,
    ),
]
TtaOpt = Annotated[
    bool,
    typer.Option(
        "--tta",
        help="Also run the mirrored frame and average the two passes' boxes: twice the model "
        "time for tighter boxes and better distances (models/README.md).",
        rich_help_panel=MODEL,
    ),
]
ConfOpt = Annotated[
    float,
    typer.Option(callback=finite, min=0.0, max=1.0, help="Score threshold.", rich_help_panel=MODEL),
]
IouOpt = Annotated[
    float,
    typer.Option(
        callback=finite, min=0.0, max=1.0, help="NMS IoU threshold.", rich_help_panel=MODEL
    ),
]
ClassesOpt = Annotated[
    str | None,
    typer.Option(
        help="Keep only these classes, comma separated: car,van,truck.", rich_help_panel=MODEL
    ),
]
DeviceOpt = Annotated[
    Device,
    typer.Option(
        help="Run the model on cpu (onnxruntime's CPU provider), openvino (needs "
        "monodist[openvino]; fastest on CPUs with bf16), cuda, or auto: cuda if this "
        "onnxruntime has it, else openvino where installed and the CPU has bf16, else cpu.",
        rich_help_panel=MODEL,
    ),
]
ThreadsOpt = Annotated[
    int | None,
    typer.Option(
        min=1,
        max=MAX_THREADS,
        help="onnxruntime threads. Default: all cores.",
        show_default=False,
        rich_help_panel=MODEL,
    ),
]

StreamsOpt = Annotated[
    int | None,
    typer.Option(
        min=1,
        max=64,
        help="Frames of a folder or video in the model at once, each on --threads threads. "
        "Default: 2 on the CPU provider with 2 or more cores, each on half of them; 1 with "
        "--threads, OpenVINO, CUDA, a single image or a live source.",
        show_default=False,
        rich_help_panel=MODEL,
    ),
]

# ---------------------------------------------------------------------------------------------
# Distance

DistanceOpt = Annotated[
    DistanceName,
    typer.Option(help="How distances are estimated from boxes.", rich_help_panel=DISTANCE),
]
CameraHeightOpt = Annotated[
    float | None,
    typer.Option(
        callback=finite,
        min=0.01,
        help="Camera height above the road in metres, for the ground and fused methods. "
        "Default: KITTI's 1.65.",
        show_default=False,
        rich_help_panel=DISTANCE,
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
        rich_help_panel=DISTANCE,
    ),
]

# ---------------------------------------------------------------------------------------------
# Tracking

TrackOpt = Annotated[
    bool,
    typer.Option(
        "--track/--no-track",
        help="Track boxes through videos and image sequences: ids, smoothed depth, closing "
        "speed, time to collision, forward-collision warnings.",
        rich_help_panel=TRACKING,
    ),
]
LaneOpt = Annotated[
    float,
    typer.Option(
        callback=finite,
        min=0.01,
        help="In the ego path within this lateral offset (m).",
        rich_help_panel=TRACKING,
    ),
]
TtcCautionOpt = Annotated[
    float,
    typer.Option(
        callback=finite, min=0.01, help="Caution below this TTC (s).", rich_help_panel=TRACKING
    ),
]
TtcDangerOpt = Annotated[
    float,
    typer.Option(
        callback=finite, min=0.01, help="Danger below this TTC (s).", rich_help_panel=TRACKING
    ),
]
MinDistanceOpt = Annotated[
    float,
    typer.Option(
        callback=finite,
        min=0.0,
        help="Caution for an in-path vehicle nearer than this (m), not receding.",
        rich_help_panel=TRACKING,
    ),
]

# ---------------------------------------------------------------------------------------------
# Output

SaveLabelsOpt = Annotated[
    LabelFormat | None,
    typer.Option(
        help="Also write per-frame result files: kitti writes OUT/labels/STEM/FRAME.txt in the "
        "KITTI results format (score as the 16th field), for the devkit or `eval --pred`.",
        show_default=False,
        rich_help_panel=OUTPUT,
    ),
]
SaveTracksOpt = Annotated[
    TrackFormat | None,
    typer.Option(
        help="Also write the tracks of each video or image sequence: mot writes "
        "OUT/tracks/STEM.txt in the MOTChallenge format (frame,id,x,y,w,h,conf,-1,-1,-1, "
        "1-based frames), for MOT tools or `eval --pred-tracks`.",
        show_default=False,
        rich_help_panel=OUTPUT,
    ),
]
EventsOpt = Annotated[
    bool | None,
    typer.Option(
        "--events/--no-events",
        help="Write OUT/events.csv: one row per episode of a collision warning or of an in-path "
        "vehicle nearer than --min-distance, with a thumbnail of its worst frame (in events/) "
        "and a timeline PNG per video with a warning (needs matplotlib). Needs tracking. "
        "Default: on when tracking.",
        show_default=False,
        rich_help_panel=OUTPUT,
    ),
]
QuietOpt = Annotated[
    bool,
    typer.Option(
        "--quiet", "-q", help="No progress bar and no summary line.", rich_help_panel=OUTPUT
    ),
]
DebugOpt = Annotated[
    bool,
    typer.Option(
        "--debug",
        help="Show the full traceback of an error.",
        show_default=False,
        rich_help_panel=OUTPUT,
    ),
]
