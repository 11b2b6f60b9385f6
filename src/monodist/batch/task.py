"""One input through the detect pipeline, in whichever process runs it.

`process_input` is what a worker (a local process or a Ray task) runs: it opens the input, runs
detector -> distance -> sinks exactly as `monodist detect` does, and publishes the outputs only
when they are complete: each is written under a temporary name (`.partial`) and renamed at the
end, so a killed run leaves no file under a final name that is not whole. It never raises for a
bad input: the result says `failed` with a one-line reason. An input some of whose frames could
not be decoded keeps the others' outputs and says `partial`, with the skipped frames counted and
the first few named. An input with collision-warning events (monodist.io.events) also gets its
events.csv and events/ folder; one without gets neither (the run's OUT/events.csv indexes all).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import shutil
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from monodist.errors import MonodistError
from monodist.io.sinks import FrameResult, Sink
from monodist.io.sources import MAX_PIXELS
from monodist.names import printable
from monodist.track.stage import TrackingOptions

if TYPE_CHECKING:
    from monodist.io.events import EventSink

# Classes whose nearest box is the summary's "closest vehicle" (KITTI and COCO names).
VEHICLE_NAMES = frozenset({"car", "van", "truck", "bus"})
PARTIAL = ".partial"
NAMED_SKIPS = 10  # skipped frames named in a manifest line (all are counted)


@dataclass(frozen=True)
class DetectOptions:
    """What every input is run with: detect's model, distance and output options."""

    model: Path
    precision: str = ""  # how the model was chosen, e.g. "int8 (VNNI)" (in every manifest line)
    names: tuple[str, ...] | None = None
    imgsz: int | None = None
    tta: bool = False  # also the mirrored frame, boxes fused (monodist.detector.flip_fused)
    conf: float = 0.25
    iou: float = 0.45
    classes: tuple[str, ...] | None = None
    distance: str = "fused"
    camera_height_m: float | None = None
    distance_model: Path | None = None  # a train-distance regressor instead of the shipped one
    camera: str = "P2"
    fps: float = 10.0
    vid_stride: int = 1
    max_frames: int | None = None
    max_pixels: int | None = MAX_PIXELS
    save_video: bool = False
    save_labels: str | None = None  # "kitti": OUT/<input>/labels/<stem>/<frame>.txt
    save_tracks: str | None = None  # "mot": OUT/<input>/tracks/<stem>.txt (tracked inputs)
    threads: int = 1  # onnxruntime intra-op threads per worker
    device: str = "cpu"  # what runs the model (monodist.detector: cpu, openvino, cuda, auto)
    tracking: TrackingOptions | None = None
    events: bool = True  # with tracking: OUT/<input>/events.csv and events/ (monodist.io.events)

    def settings(self) -> dict[str, str]:
        """The options that decide an input's outputs, as text for the manifest: `--resume`
        refuses to add inputs made otherwise to a run (how many threads did them does not
        count). A model is known by its name and size, so a retrained best.pt is not taken for
        the one before."""
        values = asdict(self)
        for key in ("threads", "precision"):  # speed only; precision's model is in "model"
            del values[key]
        for key in ("model", "distance_model"):
            path = getattr(self, key)
            if path is not None:
                size = path.stat().st_size if path.is_file() else "?"
                values[key] = f"{printable(path.name)} ({size} bytes)"
        return {key: str(value) for key, value in values.items()}


@dataclass(frozen=True)
class InputTask:
    """One input, as sent to a worker: everything is a plain value, so it pickles to Ray."""

    rel: str
    kind: str
    path: str
    calib: str | None
    out_dir: str  # the input's own output folder, DIR/<rel>


@dataclass
class InputResult:
    """What became of one input; one line of the manifest (with size and mtime added)."""

    rel: str
    status: str  # "done", "partial" or "failed" ("skipped" is written by the runner)
    error: str = ""
    frames: int = 0
    skipped_frames: int = 0  # frames that could not be decoded
    skipped: list[str] = field(default_factory=list)  # the first NAMED_SKIPS of them
    boxes: int = 0
    seconds: float = 0.0
    closest_vehicle_m: float | None = None
    collision_warnings: int = 0  # a track entering caution or danger
    events: int = 0  # rows of the input's events.csv (warning or near in-path episodes)
    min_ttc_s: float | None = None  # of in-path vehicles
    warnings: list[str] = field(default_factory=list)
    outputs: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


class _Stats(Sink):
    """Closest vehicle, collision warnings and the lowest TTC of the input, and frame progress
    reported every `every` frames."""

    def __init__(self, report: Callable[[int], None] | None, every: int = 10) -> None:
        self.closest = np.inf
        self.min_ttc = np.inf
        self.warnings = 0
        self._level: dict[int, int] = {}  # track id -> its warning level in the last frame
        self.report = report
        self.every = every
        self._unreported = 0

    def write(self, result: FrameResult) -> None:
        dets = result.detections
        names = np.array([n.lower() for n in dets.names], dtype=object)
        if len(dets) and dets.depth_m is not None:
            vehicle = np.isin(names[dets.class_id], list(VEHICLE_NAMES))
            depth = dets.depth_m[vehicle]
            depth = depth[np.isfinite(depth)]
            if depth.size:
                self.closest = min(self.closest, float(depth.min()))
        if "warning" in dets.data:
            ttc = dets.data["ttc_s"][dets.data["in_path"]]
            ttc = ttc[np.isfinite(ttc)]
            if ttc.size:
                self.min_ttc = min(self.min_ttc, float(ttc.min()))
            for track, level in zip(dets.data["track_id"], dets.data["warning"], strict=True):
                if track >= 0:
                    if level > 0 and self._level.get(int(track), 0) == 0:
                        self.warnings += 1
                    self._level[int(track)] = int(level)
        self._unreported += 1
        if self.report is not None and self._unreported >= self.every:
            self.report(self._unreported)
            self._unreported = 0

    def close(self) -> None:
        if self.report is not None and self._unreported:
            self.report(self._unreported)
            self._unreported = 0


@dataclass(frozen=True)
class _Partials:
    """The temporary names an input's outputs are written under, renamed by `_publish`.

    They carry the process id: a worker orphaned by a killed run may still be writing its own,
    and must not share a file with the run that resumes."""

    csv: Path
    video: Path  # folders: the sinks write files inside
    labels: Path
    tracks: Path
    events_csv: Path
    events: Path

    @classmethod
    def under(cls, out_dir: Path) -> _Partials:
        tag = f".{os.getpid()}{PARTIAL}"
        names = ("detections.csv", "video", "labels", "tracks", "events.csv", "events")
        return cls(*(out_dir / (name + tag) for name in names))

    def discard(self) -> None:
        """Remove whatever was not published."""
        for file in (self.csv, self.events_csv):
            file.unlink(missing_ok=True)
        for folder in (self.video, self.labels, self.tracks, self.events):
            shutil.rmtree(folder, ignore_errors=True)


def check_options(options: DetectOptions) -> None:
    """Open the model and distance method once, in the parent: a bad model, --names or
    --classes is one error before the run, not the same failure in every input."""
    _make_stages(options)


def _make_stages(options: DetectOptions) -> tuple:
    """(detector, distance method) for `options`."""
    from monodist.detector import OnnxDetector
    from monodist.distance import get_method

    detector = OnnxDetector(
        options.model,
        names=options.names,
        imgsz=options.imgsz,
        tta=options.tta,
        conf=options.conf,
        iou=options.iou,
        classes=options.classes,
        threads=options.threads,
        device=options.device,
    )
    method = get_method(options.distance, options.camera_height_m, options.distance_model)
    return detector, method


# made once per worker process and options
_stages = functools.lru_cache(maxsize=2)(_make_stages)


def process_input(
    task: InputTask,
    options: DetectOptions,
    report: Callable[[int], None] | None = None,
) -> InputResult:
    """Run one input; `report(n)` is told every few frames that n more are done."""
    start = time.perf_counter()
    result = InputResult(rel=task.rel, status="failed")
    out_dir = Path(task.out_dir)
    _remove_stale(out_dir)
    partials = _Partials.under(out_dir)
    try:
        with _captured_warnings(result.warnings):
            _run(task, options, report, result, partials)
    except MonodistError as error:
        result.error = _reason(str(error), task)
    except Exception as error:  # one bad input never stops the run; say what it was
        last = traceback.extract_tb(error.__traceback__)[-1]
        result.error = f"{type(error).__name__}: {error} ({Path(last.filename).name}:{last.lineno})"
    finally:
        result.seconds = time.perf_counter() - start
        partials.discard()
    return result


def _reason(text: str, task: InputTask) -> str:
    """The one-line reason without the input's own path (the manifest names the input)."""
    for prefix in (printable(task.path), printable(task.rel)):
        if text.startswith(prefix + ": "):
            return text[len(prefix) + 2 :]
        if text.startswith(prefix + "/"):  # a file inside an image folder: keep its name
            return text[len(prefix) + 1 :]
    return text


@contextlib.contextmanager
def _captured_warnings(into: list[str]) -> Iterator[None]:
    """monodist's log warnings during one input go to its result, not to the terminal; its
    errors are the result's `error` already."""

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if record.levelno < logging.ERROR:
                into.append(record.getMessage())

    logger = logging.getLogger("monodist")
    handler, propagate = Collect(logging.WARNING), logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate


def _run(
    task: InputTask,
    options: DetectOptions,
    report: Callable[[int], None] | None,
    result: InputResult,
    partials: _Partials,
) -> None:
    from monodist import pipeline
    from monodist.camera import CalibrationSource
    from monodist.io.sinks import CsvSink, optional_sinks
    from monodist.io.sources import open_source

    if task.kind == "empty":
        raise MonodistError("folder holds no images or videos")
    if task.calib is None:
        raise MonodistError(
            "no calibration: no calib.txt, intrinsics.json or intrinsics.yaml in its folder or "
            "above, and no --calib"
        )
    calibration = CalibrationSource.from_options(
        Path(task.calib), options.camera, None, None, None, None, None
    )
    detector, method = _stages(options)
    source = open_source(
        task.path,
        fps=options.fps,
        vid_stride=options.vid_stride,
        max_frames=options.max_frames,
        max_pixels=options.max_pixels,
    )
    source.name = task.rel  # the CSV's source column: the same on every machine
    source.stem = Path(task.rel).name if task.rel != "." else "root"
    stats = _Stats(report)
    sinks: list[Sink] = [CsvSink(partials.csv), stats]
    sinks += optional_sinks(
        video=partials.video if options.save_video else None,
        labels=partials.labels if options.save_labels == "kitti" else None,
        tracks=partials.tracks if options.save_tracks == "mot" else None,
    )
    events = _event_sink(options, partials)
    if events is not None:
        sinks.append(events)
    # The finisher thread pays where the model's threads leave gaps (2+ threads); a 1-thread
    # worker beside others that fill the cores ran 4-5 % slower with it (docs/performance.md).
    summary = pipeline.run(
        [source], detector, calibration, method, sinks, progress=False,
        tracking=options.tracking, overlap=options.threads > 1,
    )  # fmt: skip
    if summary.interrupted:
        raise KeyboardInterrupt
    source_report = summary.sources[0]
    result.frames, result.boxes = source_report.frames, source_report.boxes
    if source_report.error:
        raise MonodistError(source_report.error)
    if source_report.cut_short:
        # the frames that decoded are kept, but the input is not whole: redo on --resume
        result.warnings.append(f"cut short: {source_report.cut_short}")
    if result.frames == 0:
        raise MonodistError("no frame decoded")
    result.skipped_frames = len(source_report.skipped)
    result.skipped = [_inside(name, task) for name in source_report.skipped[:NAMED_SKIPS]]
    result.closest_vehicle_m = _rounded(stats.closest)
    result.min_ttc_s = _rounded(stats.min_ttc)
    result.collision_warnings = stats.warnings
    result.events = 0 if events is None else events.events
    _publish(partials, result, events_on=events is not None)
    if source_report.cut_short:
        result.status = "failed"
        result.error = f"video ends early ({source_report.cut_short}); its frames are kept"
    elif result.skipped_frames:
        result.status = "partial"
        n = result.skipped_frames
        result.error = f"{n} frame{'s' * (n != 1)} cannot be decoded; the others are kept"
    else:
        result.status = "done"


def _inside(name: str, task: InputTask) -> str:
    """A skipped frame's name relative to its input folder (the manifest names the input)."""
    prefix = printable(task.path).rstrip("/") + "/"
    return name[len(prefix) :] if name.startswith(prefix) else name


def _rounded(value: float) -> float | None:
    return round(value, 2) if np.isfinite(value) else None


def _remove_stale(out_dir: Path) -> None:
    """Partial outputs of earlier, killed runs of this input."""
    if out_dir.is_dir():
        for stale in out_dir.glob(f"*{PARTIAL}"):
            if stale.is_dir():
                shutil.rmtree(stale, ignore_errors=True)
            else:
                stale.unlink(missing_ok=True)


def _event_sink(options: DetectOptions, partials: _Partials) -> EventSink | None:
    """The input's events sink, or None without tracking or with --no-events."""
    if options.tracking is None or not options.events:
        return None
    from monodist.io.events import EventSink

    return EventSink(partials.events_csv, partials.events, warning=options.tracking.warning)


def _publish(partials: _Partials, result: InputResult, *, events_on: bool) -> None:
    """Rename the finished outputs to their final names (each rename is atomic; an earlier
    run's labels or tracks folder is removed first)."""
    out_dir = partials.csv.parent
    for partial, name in ((partials.labels, "labels"), (partials.tracks, "tracks")):
        if partial.is_dir():
            shutil.rmtree(out_dir / name, ignore_errors=True)
            os.replace(partial, out_dir / name)
            result.outputs.append(name)
    final_csv = out_dir / "detections.csv"
    if not partials.csv.exists():  # no frame had a box: still write the header-only CSV
        from monodist.io.sinks import CSV_HEADER

        partials.csv.parent.mkdir(parents=True, exist_ok=True)
        partials.csv.write_text(",".join(CSV_HEADER) + "\n", encoding="utf-8")
    _fsync(partials.csv)
    os.replace(partials.csv, final_csv)
    result.outputs.append(final_csv.name)
    if events_on:
        _publish_events(partials, result)
    for video in sorted(partials.video.glob("*.mp4")) if partials.video.is_dir() else []:
        final_video = out_dir / "annotated.mp4"
        _fsync(video)
        os.replace(video, final_video)
        result.outputs.append(final_video.name)


def _publish_events(partials: _Partials, result: InputResult) -> None:
    """events.csv and events/ when the input had events; an earlier run's are removed either
    way, so a redone input never keeps thumbnails of events it no longer has."""
    from monodist.io.events import EVENTS_CSV, EVENTS_DIR

    out_dir = partials.csv.parent
    shutil.rmtree(out_dir / EVENTS_DIR, ignore_errors=True)
    (out_dir / EVENTS_CSV).unlink(missing_ok=True)
    if not result.events:
        return
    if partials.events.is_dir():
        for file in partials.events.iterdir():
            _fsync(file)
        os.replace(partials.events, out_dir / EVENTS_DIR)
    _fsync(partials.events_csv)
    os.replace(partials.events_csv, out_dir / EVENTS_CSV)
    result.outputs.append(EVENTS_CSV)
    if (out_dir / EVENTS_DIR).is_dir():
        result.outputs.append(EVENTS_DIR)


def _fsync(path: Path) -> None:
    with path.open("rb") as f:
        os.fsync(f.fileno())
