"""What the detect loop keeps of the model's speed on a video: bare model loop against the path.

Alternating rounds over the first N frames of a video, frames per second of:

  bare      `OnnxDetector.infer` on the video's first frame, letterboxed once (the model alone)
  path      `monodist.pipeline.run` with no sinks and tracking off: decode (reader thread),
            undistortion straight to the network's size, letterbox, model, NMS, distance
  whole     the same with the whole frame undistorted first (what a drawing sink needs)
  path+csv  path with tracking on and the CSV sink (what `detect --no-frames` does, one frame
            in the model at once)
  detect    path+csv as `detect --no-frames` runs by default: the model `--precision auto`
            picks on this CPU (int8 with VNNI), two frames in the model at once
            (`monodist.cpu.model_streams`); its ratio is to the bare loop of --model (fp32 by
            default), the issue's measure
  path+csv before  the same with the letterbox, distance, tracking and the CSV in the loop's
            thread (the loop before the reader letterboxed and the finisher thread took over)
  +frames   path+csv with annotated JPEG frames written by their background thread (what
            `detect` does by default)
  +frames sync  the same, each frame encoded and written in the loop's thread (as before)
  +video    path+csv with the annotated H.264 video (`--save-video --no-frames`), encoded by
            the sink's background thread
  +video sync   the same, each frame encoded in the loop's thread (as before)

Ratios are medians over rounds of (variant / bare) within a round, so a change of machine load
hits both sides alike; each round starts with the next variant, so none always runs first.
Each variant is also paired with the first one listed, with the rounds it won: on a VM whose
speed wanders by 10 % between rounds, a 3 % difference needs a dozen rounds or more.
Prints the CPU and its flags.

Usage: python benchmarks/bench_video_loop.py examples/video/udacity_highway_1280x720.mp4
           --calib examples/video/udacity_highway_1280x720.intrinsics.json [--frames 38]
           [--rounds 8] [--threads 2] [--variants path+csv,+video,+video sync]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from monodist.camera import CalibrationSource
from monodist.cli.common import model_path
from monodist.cpu import cpu_features, model_streams
from monodist.detections import Detections
from monodist.detector import OnnxDetector, default_model_path
from monodist.distance import get_method
from monodist.io.sinks import CsvSink, FrameResult, FrameSink, Sink, VideoSink
from monodist.io.sources import open_source
from monodist.pipeline import run
from monodist.preprocess import letterbox
from monodist.track.stage import TrackingOptions


class SyncFrameSink(FrameSink):
    """FrameSink encoding and writing each frame in the loop's thread, for comparison."""

    def write(self, result: FrameResult) -> None:
        super().write(result)
        self._writer.drain()


class SyncVideoSink(VideoSink):
    """VideoSink encoding each frame in the loop's thread, for comparison."""

    def write(self, result: FrameResult) -> None:
        super().write(result)
        self._writer.drain()


class OneStep:
    """The detector without `preprocess`: the pipeline letterboxes in the loop's thread."""

    def __init__(self, detector: OnnxDetector) -> None:
        self.detector = detector
        self.fitted_size = detector.fitted_size

    def __call__(self, frame: np.ndarray) -> Detections:
        return self.detector(frame)


class WholeFrame:
    """The detector without `fitted_size`: the pipeline undistorts the whole frame first."""

    def __init__(self, detector: OnnxDetector) -> None:
        self.detector = detector

    def __call__(self, frame: np.ndarray) -> Detections:
        return self.detector(frame)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("video", type=Path)
    parser.add_argument("--calib", type=Path, required=True)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--frames", type=int, default=38)
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--variants", default=None, help="comma-separated subset (bare always)")
    args = parser.parse_args()
    model = args.model or default_model_path("fp32")
    detector = OnnxDetector(model, threads=args.threads)
    calibration = CalibrationSource.from_options(args.calib)
    distance = get_method("fused")
    first = next(iter(open_source(args.video, max_frames=1))).image
    tensor, _ = letterbox(first, detector.letterbox_hw or detector.imgsz, detector.stride)
    detector.infer(tensor)  # warm-up

    def path(
        det: object,
        csv: bool,
        extra: type[Sink] | None = None,
        overlap: bool = True,
        streams: int = 1,
    ) -> float:
        with tempfile.TemporaryDirectory() as tmp:
            sinks: list[Sink] = [CsvSink(Path(tmp) / "detections.csv")] if csv else []
            sinks += [extra(Path(tmp) / "out")] if extra else []
            source = open_source(args.video, max_frames=args.frames)
            start = time.perf_counter()
            summary = run(
                [source], det, calibration, distance, sinks, progress=False,
                tracking=TrackingOptions() if csv else None, overlap=overlap, streams=streams,
            )  # fmt: skip
            return summary.frames / (time.perf_counter() - start)

    streams, threads = model_streams(None, None, "cpu")
    auto_model, chosen = model_path(None)
    default = OnnxDetector(auto_model, threads=threads)
    print(f"detect variant: {auto_model.name} ({chosen}), {streams} frames at once")
    variants = {
        "detect": lambda: path(default, csv=True, streams=streams),
        "path": lambda: path(detector, csv=False),
        "whole": lambda: path(WholeFrame(detector), csv=False),
        "path+csv": lambda: path(detector, csv=True),
        "path+csv before": lambda: path(OneStep(detector), csv=True, overlap=False),
        "+frames": lambda: path(detector, csv=True, extra=FrameSink),
        "+frames sync": lambda: path(detector, csv=True, extra=SyncFrameSink),
        "+video": lambda: path(detector, csv=True, extra=VideoSink),
        "+video sync": lambda: path(detector, csv=True, extra=SyncVideoSink),
    }
    if args.variants:
        chosen = args.variants.split(",")
        unknown = set(chosen) - set(variants)
        if unknown:
            parser.error(f"--variants: unknown {', '.join(sorted(unknown))}")
        variants = {name: variants[name] for name in chosen}
    fps: dict[str, list[float]] = {"bare": [], **{name: [] for name in variants}}

    def bare() -> float:
        start = time.perf_counter()
        for _ in range(args.frames):
            detector.infer(tensor)
        return args.frames / (time.perf_counter() - start)

    runs = {"bare": bare, **variants}
    order = list(runs)
    for r in range(args.rounds):  # each round starts one variant later: no variant always first
        for name in order[r % len(order) :] + order[: r % len(order)]:
            fps[name].append(runs[name]())
    h, w = tensor.shape[2:]
    print(f"CPU: {cpu_features().describe()}; {model.name}, input {h}x{w}")
    first = next(name for name in fps if name != "bare")
    print(f"| variant | frames/s (median) | / bare | / {first} (rounds it is faster) |")
    print("|---|---:|---:|---:|")
    for name, values in fps.items():
        to_bare = [v / b for v, b in zip(values, fps["bare"], strict=True)]
        to_first = [v / f for v, f in zip(values, fps[first], strict=True)]
        wins = sum(r > 1 for r in to_first)
        print(
            f"| {name} | {statistics.median(values):.2f} | {statistics.median(to_bare):.3f} "
            f"| {statistics.median(to_first):.3f} ({wins}/{args.rounds}) |"
        )


if __name__ == "__main__":
    main()
