"""The detect loop, top to bottom: source -> undistort -> detector -> distance -> sinks.

    for each source, for each frame:
        frame, intrinsics = calibration.prepare_frame(frame)    # undistorted if calibrated so
        detections = distance(detector(frame), intrinsics, (w, h))
        detections = tracking(detections, frame.time_s)          # videos and image sequences
        every sink writes (frame, detections)

in three threads, frames in order: a reader decodes, undistorts and letterboxes frame i + 1
(`_prepare`), the loop's thread runs the model on frame i (`_detect`), a finisher does the
distance, tracking, drawing and sinks of frame i - 1 (`_finish`). The model and OpenCV release
the GIL, so the other stages' work runs in the gaps the model's threads leave, or on a spare
core (docs/performance.md: 1.00-1.13x the one-thread loop on two cores).

What can go wrong, and what happens:
- The calibration cannot give intrinsics for the first frame of the run: the MonodistError is
  raised before any output exists (nothing is written; the CLI exits 2).
- A frame cannot be decoded (a damaged image in a folder, a frame of a video): it is skipped
  with one warning line, the source goes on, tracking bridges the gap (time comes from the
  frame's number), and the summary counts and names the skipped frames. Exit code 1: the run
  finished, but part of the input was lost.
- A source is bad (missing, unreadable, not a video, a folder none of whose images decodes): it
  is logged as one error line, the frames it gave before are kept, and the run goes on with the
  next source. `RunSummary.exit_code` is then 1, or 2 if no frame at all was processed.
- A video ends before its header's frame count: its frames are kept and the summary says it was
  cut short.
- An output cannot be written (disk full, no permission): `OutputError` stops the run; the
  CSV keeps every frame flushed before it.
- Ctrl-C: the sinks are closed (the CSV holds every finished frame, videos are finalised) and
  the summary says the run was interrupted (exit code 130). It is how a live source (a camera,
  a stream) is normally stopped: its reader thread is stopped and its capture released too.
- A live stream is lost: it reconnects a few times (warning lines), then fails like a bad
  source, keeping its frames. With realtime, frames that arrived while another was processed
  are dropped on purpose: the summary counts them, the exit code does not change.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from monodist.annotate import BoxAnnotator
from monodist.detections import Detections
from monodist.distance import DistanceMethod
from monodist.errors import MonodistError, OutputError
from monodist.io.prefetch import Prefetch
from monodist.io.sinks import FrameResult, Sink
from monodist.io.sources import DEFAULT_FPS, MAX_PIXELS, Frame, FrameSource, open_source
from monodist.io.writer import BackgroundWriter
from monodist.names import printable
from monodist.preprocess import Letterbox

if TYPE_CHECKING:
    from monodist.camera import CalibrationSource, Intrinsics
    from monodist.io.live import LiveOptions
    from monodist.track.stage import TrackingOptions

_log = logging.getLogger(__name__)

PREFETCHED = frozenset({"images", "video"})  # source kinds read ahead by a thread


class Detector(Protocol):
    """Anything that turns a BGR frame into Detections (monodist.detector.OnnxDetector)."""

    def __call__(self, frame_bgr: np.ndarray) -> Detections: ...


@runtime_checkable
class TwoStepDetector(Detector, Protocol):
    """A detector whose preprocessing runs apart from its model (OnnxDetector): the loop
    letterboxes the next frame in its reader thread while the model runs on this one."""

    def preprocess(self, frame_bgr: np.ndarray) -> tuple[np.ndarray, Letterbox]: ...

    def detect_tensor(self, tensor: np.ndarray, box: Letterbox) -> Detections: ...


@dataclass
class SourceReport:
    """How one source went: frames and boxes written, cut short or failed (and why)."""

    name: str
    kind: str = ""
    stem: str = ""
    frames: int = 0
    boxes: int = 0
    cut_short: str = ""  # reason, e.g. "decoded 10 of 20 frames"; empty if it played in full
    error: str = ""  # the one-line error; empty if it did not fail
    skipped: list[str] = field(default_factory=list)  # frames that could not be decoded
    dropped: int = 0  # live frames replaced by newer ones before processing (realtime)


@dataclass
class RunSummary:
    """The outcome of `run`: per-source reports, totals, wall time and the outputs written."""

    sources: list[SourceReport] = field(default_factory=list)
    seconds: float = 0.0
    interrupted: bool = False
    outputs: list[Path] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return sum(s.frames for s in self.sources)

    @property
    def boxes(self) -> int:
        return sum(s.boxes for s in self.sources)

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    @property
    def failed(self) -> list[SourceReport]:
        return [s for s in self.sources if s.error]

    @property
    def cut_short(self) -> list[SourceReport]:
        return [s for s in self.sources if s.cut_short]

    @property
    def skipped(self) -> list[str]:
        return [frame for s in self.sources for frame in s.skipped]

    @property
    def dropped(self) -> int:
        return sum(s.dropped for s in self.sources)

    @property
    def exit_code(self) -> int:
        """130 interrupted, 2 every source failed before a frame, 1 some failed or some frames
        were skipped, else 0."""
        if self.interrupted:
            return 130
        if self.failed:
            return 2 if self.frames == 0 else 1
        return 1 if self.skipped else 0

    def line(self) -> str:
        """The one-line summary printed at the end of a run."""
        head = "interrupted: " if self.interrupted else ""
        text = (
            f"{head}{self.frames} frame{'s' * (self.frames != 1)}, {self.boxes} "
            f"box{'es' * (self.boxes != 1)} in {self.seconds:.2f} s ({self.fps:.1f} frames/s)"
        )
        if self.cut_short:
            cut = ", ".join(f"{s.name} ({s.cut_short})" for s in self.cut_short)
            text += f"; {len(self.cut_short)} cut short: {cut}"
        if self.skipped:
            text += f"; {len(self.skipped)} skipped (cannot be decoded): {few(self.skipped)}"
        if self.dropped:
            text += f"; {self.dropped} dropped (--realtime)"
        if self.failed:
            text += f"; {len(self.failed)} failed: {', '.join(s.name for s in self.failed)}"
        if self.outputs:
            text += f"; wrote {', '.join(str(p) for p in self.outputs)}"
        return text


def few(names: Sequence[str], n: int = 3) -> str:
    """The first `n` names, and how many more: "a.png, b.png, c.png and 4 more"."""
    more = f" and {len(names) - n} more" if len(names) > n else ""
    return ", ".join(names[:n]) + more


def unique_stem(stem: str, used: set[str]) -> str:
    """`stem`, or `stem_2`, `stem_3`, ... if an earlier source of this run already took it."""
    candidate, n = stem, 1
    while candidate in used:
        n += 1
        candidate = f"{stem}_{n}"
    used.add(candidate)
    return candidate


class _CalibrationFailed(Exception):
    """Internal: the run's first frame has no intrinsics; args[0] is the MonodistError."""


@dataclass
class _Stages:
    """The per-frame stages of a run, bundled so the loop functions stay short."""

    detector: Detector
    calibration: CalibrationSource
    distance: DistanceMethod
    sinks: Sequence[Sink]
    annotator: BoxAnnotator | None  # None when no sink wants annotated frames
    progress: bool
    tracking: TrackingOptions | None = None  # None: no tracking
    overlap: bool = True  # distance, tracking and sinks in a thread beside the detector
    streams: int = 1  # frames in the model at once (`run`'s `streams`)


def run(
    sources: Sequence[str | Path | FrameSource],
    detector: Detector,
    calibration: CalibrationSource,
    distance: DistanceMethod,
    sinks: Sequence[Sink] = (),
    *,
    progress: bool = True,
    annotator: BoxAnnotator | None = None,
    fps: float = DEFAULT_FPS,
    vid_stride: int = 1,
    max_frames: int | None = None,
    max_pixels: int | None = MAX_PIXELS,
    tracking: TrackingOptions | None = None,
    live: LiveOptions | None = None,
    overlap: bool = True,
    streams: int = 1,
) -> RunSummary:
    """Detect and measure every frame of every source, feeding the results to `sinks`.

    sources: paths as given on the command line (opened here with `fps`, `vid_stride`,
    `max_frames`, `max_pixels`) or FrameSource objects. The sinks are entered and closed
    here. tracking: track boxes through each video and image sequence (not single images),
    with a fresh tracker per source; None leaves the track fields empty. live: how cameras and
    streams are read (realtime, reconnects; `monodist.io.live.LiveOptions`). overlap: run
    distance, tracking, drawing and the sinks of a frame in a thread of their own while the
    model runs on the next one (their Python work holds the GIL; the model and the decoder do
    not); False runs them in the loop's thread after each frame, for comparison. streams: the
    frames of a file or video source in the detector at once, each run in a thread of its own
    (the detector must allow concurrent calls, as an onnxruntime session does; with one
    intra-op thread per run, two frames at once keep two cores busier than one frame's two
    threads: `monodist.cpu.model_streams`); results stay in frame order. Raises
    MonodistError only when the calibration fails on the run's first frame (before any output);
    every other input problem is recorded per source in the returned summary (see the module
    docstring).
    """
    if streams < 1:
        raise MonodistError(f"streams must be at least 1, got {streams}")
    draw = any(sink.needs_annotated for sink in sinks)
    annotator = (annotator or BoxAnnotator()) if draw else None
    stages = _Stages(
        detector, calibration, distance, sinks, annotator, progress, tracking, overlap, streams
    )
    summary = RunSummary()
    used_stems: set[str] = set()
    start = time.perf_counter()
    with contextlib.ExitStack() as stack:
        for sink in sinks:
            stack.enter_context(sink)
        try:
            for spec in sources:
                name = spec.name if isinstance(spec, FrameSource) else str(spec)
                report = SourceReport(name=printable(name))
                summary.sources.append(report)
                try:
                    if isinstance(spec, FrameSource):
                        source = spec
                    else:
                        source = open_source(
                            spec,
                            fps=fps,
                            vid_stride=vid_stride,
                            max_frames=max_frames,
                            max_pixels=max_pixels,
                            live=live,
                        )
                    report.kind = source.kind
                    report.stem = unique_stem(source.stem, used_stems)
                    _run_source(source, report, summary, stages)
                except OutputError:
                    raise  # not the input's fault: every later frame would fail the same way
                except MonodistError as e:
                    report.error = str(e)
                    _log.error("%s", e)
        except KeyboardInterrupt:
            summary.interrupted = True
        except _CalibrationFailed as e:
            raise e.args[0] from None
        finally:
            summary.seconds = time.perf_counter() - start
    summary.outputs = [p for sink in sinks for p in sink.outputs()]
    return summary


def _run_source(
    source: FrameSource, report: SourceReport, summary: RunSummary, stages: _Stages
) -> None:
    """All frames of one source; the per-source bookkeeping lands in `report`."""
    bar = None
    if stages.progress and source.kind != "image":
        from tqdm import tqdm

        total = source.expected_frames()
        bar = tqdm(total=total, desc=report.stem, unit="frame", leave=False, dynamic_ncols=True)
    for sink in stages.sinks:
        sink.begin_source(source, report.stem)
    track = None
    if stages.tracking is not None and _is_clip(source):
        from monodist.track.stage import TrackingStage

        track = TrackingStage(stages.tracking, source.output_fps)

    failed = False  # a frame's finishing raised: the frames queued after it are dropped

    def finish(prepared: _Prepared, detections: Detections) -> None:
        nonlocal failed
        if failed:  # the loop stops at its next hand-over; no sink gets frames past a failure
            return
        try:
            result = _finish(prepared, detections, source, report.stem, stages, track)
            for sink in stages.sinks:
                sink.write(result)
        except BaseException:
            failed = True
            raise
        report.frames += 1
        report.boxes += len(result.detections)
        if bar is not None:
            bar.update(1)

    # Three threads on files and videos: the reader decodes, undistorts and letterboxes the next
    # frame (monodist.io.prefetch; a live source has its own reader thread), this one runs the
    # model, and the finisher does distance, tracking and the sinks of the frame before (see
    # `run`'s `overlap`). Each hand-over is a bounded queue, so memory stays flat.
    prepared = _prepared(source, stages, first_of_run=summary.frames == 0)
    frames = Prefetch(prepared) if source.kind in PREFETCHED else contextlib.nullcontext(prepared)
    # several frames in the model at once (`run`'s `streams`) for folders and videos; a live
    # source keeps one, so that each frame's result comes as soon as it can
    streams = stages.streams if source.kind in PREFETCHED else 1
    finisher = BackgroundWriter("monodist-finish", depth=2) if stages.overlap else None
    try:
        with frames as ahead:
            for frame, detections in _detected(ahead, stages, streams):
                if finisher is None:
                    finish(frame, detections)
                else:
                    finisher.submit(partial(finish, frame, detections))
    finally:
        try:
            if finisher is not None:
                finisher.close()  # every detected frame reaches the sinks, even on Ctrl-C
        finally:
            source.close()  # a live source: stop its reader thread, release the capture
            for sink in stages.sinks:
                sink.end_source()
            if bar is not None:
                bar.close()
            report.skipped = list(source.skipped)
            report.dropped = source.dropped
            if source.cut_short:
                report.cut_short = source.cut_reason or "ended early"


def _is_clip(source: FrameSource) -> bool:
    """Whether to track the source; says so when a folder of images is taken as stills."""
    if source.is_time_sequence():
        return True
    if source.kind == "images":
        _log.info("%s: frame numbers jump irregularly, taken as stills: not tracked", source.name)
    return False


@dataclass(frozen=True)
class _Prepared:
    """A frame ready for the model: undistorted, and letterboxed if the detector can split."""

    frame: Frame  # frame.image is the image the detector sees (undistorted)
    intrinsics: Intrinsics  # of the whole frame, frame_wh
    frame_wh: tuple[int, int]
    letterboxed: tuple[np.ndarray, Letterbox] | None  # the detector's `preprocess` of it


def _prepared(source: FrameSource, stages: _Stages, *, first_of_run: bool) -> Iterator[_Prepared]:
    """The source's frames through `_prepare`: read ahead by the Prefetch thread, so the next
    frame is decoded, undistorted and letterboxed while the model runs on this one."""
    for n, frame in enumerate(source):
        yield _prepare(frame, stages, first=first_of_run and n == 0)


def _prepare(frame: Frame, stages: _Stages, *, first: bool) -> _Prepared:
    """One frame through undistortion and the detector's preprocessing.

    When no sink draws on the frame, a frame with lens distortion is undistorted straight to the
    size the detector shrinks it to (one remap of a quarter of the pixels for a 1280x720 frame,
    instead of a remap and a resize); its boxes are scaled back to frame pixels in `_detect`, so
    every output is in the pixels of the whole undistorted frame either way.
    """
    h, w = frame.image.shape[:2]
    fitted = getattr(stages.detector, "fitted_size", None)
    small = fitted((h, w)) if stages.annotator is None and fitted is not None else None
    try:
        image, intrinsics = stages.calibration.prepare_frame(
            frame.image, frame.path, small if small and small[0] < w else None
        )
    except MonodistError as e:
        if first:  # nothing has been written yet: fail the whole run
            raise _CalibrationFailed(e) from None
        raise
    if image.shape[:2] != (h, w):
        intrinsics = intrinsics.scaled_to(w, h)
    if image is not frame.image:  # sinks see the frame the detector saw
        frame = dataclasses.replace(frame, image=image)
    detector = stages.detector
    letterboxed = detector.preprocess(image) if isinstance(detector, TwoStepDetector) else None
    return _Prepared(frame, intrinsics, (w, h), letterboxed)


def _detect(prepared: _Prepared, stages: _Stages) -> Detections:
    """The model on one prepared frame: its boxes in whole-frame pixels."""
    image = prepared.frame.image
    detector = stages.detector
    if prepared.letterboxed is not None and isinstance(detector, TwoStepDetector):
        detections = detector.detect_tensor(*prepared.letterboxed)
    else:
        detections = detector(image)
    w, h = prepared.frame_wh
    if image.shape[:2] != (h, w):  # undistorted at the network's size: back to frame pixels
        sx, sy = w / image.shape[1], h / image.shape[0]
        detections = detections.with_fields(
            xyxy=detections.xyxy * np.array([sx, sy, sx, sy], np.float32)
        )
    return detections


def _detected(
    frames: Iterable[_Prepared], stages: _Stages, streams: int
) -> Iterator[tuple[_Prepared, Detections]]:
    """Each frame with its detections, in order, with `streams` frames in the model at once.

    A Ctrl-C here, or a later frame that cannot be read or calibrated, lets the frames in the
    model finish (one run's time) and hands them on before it is raised, so that every frame the
    model ran on still reaches the sinks, as with one stream. A Ctrl-C that lands in the
    consumer instead (while it hands a frame to the sinks) ends the outputs at that frame: the
    frames still in the model are dropped, so the outputs stay whole and in order, no gap.
    """
    if streams == 1:
        yield from ((frame, _detect(frame, stages)) for frame in frames)
        return
    with ThreadPoolExecutor(streams, thread_name_prefix="monodist-model") as pool:
        pending: deque[tuple[_Prepared, Future[Detections]]] = deque()
        stopped: BaseException | None = None
        try:
            for frame in frames:
                pending.append((frame, pool.submit(_detect, frame, stages)))
                if len(pending) == streams:
                    yield pending[0][0], pending[0][1].result()
                    pending.popleft()
        except (KeyboardInterrupt, Exception) as e:  # not GeneratorExit: the consumer left
            wait([future for _, future in pending])
            stopped = e
        while pending:  # a frame the model failed on raises its own error here
            yield pending[0][0], pending[0][1].result()
            pending.popleft()
    if stopped is not None:
        raise stopped


def _finish(
    prepared: _Prepared,
    detections: Detections,
    source: FrameSource,
    stem: str,
    stages: _Stages,
    track: Callable[[Detections, float], Detections] | None,
) -> FrameResult:
    """A frame's detections through distance, tracking and annotation: what the sinks get."""
    frame = prepared.frame
    detections = stages.distance(detections, prepared.intrinsics, prepared.frame_wh)
    if track is not None:
        detections = track(detections, frame.time_s)
    annotated = None
    if stages.annotator is not None:
        annotated = stages.annotator.annotate(frame.image, detections)
    return FrameResult(source, stem, frame, detections, annotated, prepared.intrinsics)
