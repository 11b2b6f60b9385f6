"""Output sinks of a detect run: the CSV of boxes, annotated frames, and browser-playable videos.

Each sink is a context manager fed one `FrameResult` at a time by the pipeline:
`begin_source(source, stem)`, `write(result)` per finished frame, `end_source()`. Sinks create
their files lazily, on the first frame they receive, so a run that fails before its first frame
(a bad calibration, a missing model) leaves nothing behind.

Output layout under the run folder DIR:
  DIR/detections.csv                   one row per box, every source (CsvSink)
  DIR/frames/<stem>/<frame:06d>.jpg    annotated frames (FrameSink)
  DIR/<stem>.mp4                       annotated video, H.264 (VideoSink, needs PyAV)
`stem` is the source's file or folder name, made unique per run by the pipeline (`clip`,
`clip_2`, ...) so two sources with the same name never overwrite each other.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from functools import partial
from math import inf, isfinite
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from monodist.detections import Detections
from monodist.errors import MonodistError, OutputError, writing
from monodist.io.writer import BackgroundWriter
from monodist.names import printable
from monodist.track.warning import LEVELS

if TYPE_CHECKING:
    from monodist.camera import Intrinsics
    from monodist.io.sources import Frame, FrameSource


@dataclass(frozen=True, eq=False)
class FrameResult:
    """What the pipeline hands to sinks for one frame.

    stem: the source's unique output name in this run. annotated: the frame with boxes drawn
    (None when no sink asked for it). frame.image is the frame the detector saw (undistorted);
    when no sink draws, a distorted frame is undistorted at the network's size, so frame.image
    may be smaller than the frame the boxes are in (`image_scale`). intrinsics: the camera of
    the frame the boxes are in (sinks writing 3D formats need its principal point).
    """

    source: FrameSource
    stem: str
    frame: Frame
    detections: Detections
    annotated: np.ndarray | None = None
    intrinsics: Intrinsics | None = None

    @property
    def image_scale(self) -> float:
        """frame.image pixels per frame pixel (boxes * image_scale index frame.image): 1, or
        below 1 when the frame was undistorted straight to the network's size."""
        size = None if self.intrinsics is None else self.intrinsics.image_size
        return 1.0 if size is None else self.frame.image.shape[1] / size[0]


class Sink:
    """Base sink: does nothing; subclasses override what they need."""

    needs_annotated = False  # the pipeline draws boxes only if some sink wants them

    def begin_source(self, source: FrameSource, stem: str) -> None:
        """A new source starts (its frames follow)."""

    def write(self, result: FrameResult) -> None:
        """One finished frame."""

    def end_source(self) -> None:
        """The current source ended (also after an error in it)."""

    def close(self) -> None:
        """Flush and close everything (idempotent)."""

    def outputs(self) -> list[Path]:
        """Paths written so far (for the run summary)."""
        return []

    def __enter__(self) -> Sink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# CSV


def _fixed(decimals: int) -> Callable[[np.ndarray], list[str]]:
    """Formatter of a column of numbers: fixed decimals, NaN / inf as an empty field."""
    pattern = f"{{:.{decimals}f}}".format
    return lambda values: [pattern(v) if isfinite(v) else "" for v in values.tolist()]


def _ints(values: np.ndarray) -> list[str]:
    return [str(int(v)) for v in values.tolist()]


def _bounds(values: np.ndarray) -> list[str]:
    """Interval ends: 2 decimals, "inf" for an unbounded one, empty where unknown (NaN)."""
    return ["inf" if v == inf else f"{v:.2f}" if isfinite(v) else "" for v in values.tolist()]


@dataclass(frozen=True)
class Column:
    """One CSV column: header name and how to get its fields for all boxes of a FrameResult.

    Whole columns at once (one array read and one formatting loop per column, not a call per
    box and column): a third of the box-by-box time, 0.5 ms for a frame of 20 boxes.
    """

    name: str
    values: Callable[[FrameResult], list[str]]


def _same(value: Callable[[FrameResult], str]) -> Callable[[FrameResult], list[str]]:
    """A field that is the same for every box of the frame."""
    return lambda r: [value(r)] * len(r.detections)


def _box(k: int) -> Callable[[FrameResult], list[str]]:
    fmt = _fixed(1)
    return lambda r: fmt(r.detections.xyxy[:, k])


def _field(name: str, fmt: Callable[[np.ndarray], list[str]]) -> Callable[[FrameResult], list[str]]:
    return lambda r: fmt(getattr(r.detections, name))


# The leading columns of detections.csv, the same since the first release; later features append
# theirs after them, so a reader of the old columns keeps working.
DETECT_COLUMNS: tuple[Column, ...] = (
    Column("source", _same(lambda r: printable(r.source.name))),
    Column("frame", _same(lambda r: str(r.frame.index))),
    Column("time_s", _same(lambda r: f"{r.frame.time_s:.3f}" if isfinite(r.frame.time_s) else "")),
    Column("class", lambda r: [r.detections.names[c] for c in r.detections.class_id.tolist()]),
    Column("score", _field("score", _fixed(4))),
    Column("x1", _box(0)),
    Column("y1", _box(1)),
    Column("x2", _box(2)),
    Column("y2", _box(3)),
    Column("distance_m", _field("distance_m", _fixed(2))),
    Column("depth_m", _field("depth_m", _fixed(2))),
    Column("lateral_m", _field("lateral_m", _fixed(2))),
    Column("method", _same(lambda r: r.detections.method)),
    Column("truncated", _field("truncated", _ints)),
)


def _data(name: str, fmt: Callable[[np.ndarray], list[str]]) -> Callable[[FrameResult], list[str]]:
    """A per-box array of Detections.data, empty where the run did not fill it."""

    def values(r: FrameResult) -> list[str]:
        arr = r.detections.data.get(name)
        return [""] * len(r.detections) if arr is None else fmt(arr)

    return values


def _track_ids(values: np.ndarray) -> list[str]:
    return [str(int(v)) if v >= 0 else "" for v in values.tolist()]


def _warnings(values: np.ndarray) -> list[str]:
    return [LEVELS[int(v)] for v in values.tolist()]


# Tracking and collision warning (videos and image sequences with tracking on; empty otherwise).
TRACK_COLUMNS: tuple[Column, ...] = (
    Column("track_id", _data("track_id", _track_ids)),
    Column("depth_smooth_m", _data("depth_smooth_m", _fixed(2))),
    Column("closing_speed_mps", _data("closing_speed_mps", _fixed(2))),
    Column("ttc_s", _data("ttc_s", _fixed(2))),
    Column("in_path", _data("in_path", _ints)),
    Column("warning", _data("warning", _warnings)),
)

# The image file of the frame (images and image folders; empty for video frames): in a folder of
# stills the frame number alone does not say which file a row belongs to.
IMAGE_COLUMNS: tuple[Column, ...] = (
    Column("image", _same(lambda r: "" if r.frame.path is None else printable(r.frame.path.name))),
)

# 90 % intervals (monodist.depth.interval; the tracker's for the smoothed depth, the closing
# speed and TTC), appended after the columns above so readers of the older files keep working.
# warning_uncertain is 1 where the warning comes only from the conservative side of an interval.
INTERVAL_COLUMNS: tuple[Column, ...] = (
    Column("depth_lo_m", _field("depth_lo_m", _bounds)),
    Column("depth_hi_m", _field("depth_hi_m", _bounds)),
    Column("distance_lo_m", _field("distance_lo_m", _bounds)),
    Column("distance_hi_m", _field("distance_hi_m", _bounds)),
    Column("depth_smooth_lo_m", _data("depth_smooth_lo_m", _bounds)),
    Column("depth_smooth_hi_m", _data("depth_smooth_hi_m", _bounds)),
    Column("closing_speed_std_mps", _data("closing_speed_std_mps", _fixed(2))),
    Column("ttc_lo_s", _data("ttc_lo_s", _fixed(2))),
    Column("warning_uncertain", _data("warning_uncertain", _ints)),
)

CSV_COLUMNS: tuple[Column, ...] = DETECT_COLUMNS + TRACK_COLUMNS + IMAGE_COLUMNS + INTERVAL_COLUMNS
CSV_HEADER: tuple[str, ...] = tuple(c.name for c in CSV_COLUMNS)


class CsvSink(Sink):
    """DIR/detections.csv: one row per box of every frame of every source.

    The file (and DIR) are created at the first finished frame, with the header, and replaced if
    they exist. Rows are flushed after every frame, so an interrupted run keeps every finished
    frame. NaN is an empty field; boxes have 1 decimal, distances 2, scores 4; truncated is 0/1.
    """

    def __init__(
        self, path: Path, columns: Sequence[Column] = CSV_COLUMNS, *, flush_every: int = 1
    ) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        self.flush_every = max(1, flush_every)
        self.rows = 0  # boxes written
        self.frames = 0  # frames written (a frame without boxes writes no row)
        self._file: TextIO | None = None
        self._pending = 0

    def _open(self) -> None:
        with writing(self.path):
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w", newline="", encoding="utf-8")
        csv.writer(self._file).writerow([c.name for c in self.columns])

    def write(self, result: FrameResult) -> None:
        if self._file is None:
            self._open()
        # All rows of a frame in one write, so neither a Ctrl-C nor a full disk splits a frame.
        rows = zip(*(c.values(result) for c in self.columns), strict=True)
        text = io.StringIO()
        csv.writer(text).writerows(rows)
        with writing(self.path):  # disk full: the frames flushed before are whole
            self._file.write(text.getvalue())  # type: ignore[union-attr]
            self._pending += 1
            if self._pending >= self.flush_every:
                self._file.flush()  # type: ignore[union-attr]
                self._pending = 0
        self.rows += len(result.detections)
        self.frames += 1

    def close(self) -> None:
        if self._file is not None:
            file, self._file = self._file, None
            with writing(self.path):  # the last rows may not flush
                file.close()

    def outputs(self) -> list[Path]:
        return [self.path] if self.frames else []


# ----------------------------------------------------------------------------------------------
# Annotated frames


class FrameSink(Sink):
    """DIR/frames/<stem>/<frame:06d>.jpg: each annotated frame as a JPEG (`frame` = Frame.index).

    Frames are encoded and written by a background thread (`monodist.io.writer`), so the
    encoding overlaps the next frame's work; a write error stops the run at the next frame, and
    the end of each source waits until its frames are on disk.
    """

    needs_annotated = True

    def __init__(self, root: Path, quality: int = 90) -> None:
        self.root = Path(root)
        self.quality = int(quality)
        self.written = 0
        self._dir: Path | None = None  # the current source's folder, made at its first frame
        self._stem = ""
        self._dirs: list[Path] = []
        self._writer = BackgroundWriter("monodist-frames")

    def begin_source(self, source: FrameSource, stem: str) -> None:
        self._stem = stem
        self._dir = None

    def write(self, result: FrameResult) -> None:
        if result.annotated is None:
            raise ValueError("FrameSink needs annotated frames")
        if self._dir is None:
            folder = self.root / self._stem
            with writing(folder):
                folder.mkdir(parents=True, exist_ok=True)
            self._dir = folder
            self._dirs.append(folder)
        path = self._dir / f"{result.frame.index:06d}.jpg"
        # the annotated frame is a fresh copy per frame: the thread may keep it
        self._writer.submit(partial(_write_jpeg, path, result.annotated, self.quality))
        self.written += 1

    def end_source(self) -> None:
        self._writer.drain()

    def close(self) -> None:
        self._writer.close()

    def outputs(self) -> list[Path]:
        return [self.root] if self._dirs else []


def _write_jpeg(path: Path, image: np.ndarray, quality: int) -> None:
    import cv2

    # Encoded here and written by Python: cv2.imwrite cannot take every path the OS can.
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise MonodistError("cannot encode annotated frame", path=path)
    try:
        path.write_bytes(data.tobytes())
    except OSError as e:
        reason = e.strerror or e
        raise OutputError(f"cannot write annotated frame: {reason}", path=path) from None


# ----------------------------------------------------------------------------------------------
# Video


def import_av() -> Any:
    """PyAV, or a MonodistError saying how to install it (no silent fallback to another codec).

    OpenCV's wheel can only write MPEG-4 part 2 ('mp4v') into .mp4, which browsers and phones do
    not play; PyAV's wheel bundles libx264.
    """
    try:
        import av
    except ImportError:
        raise MonodistError(
            "--save-video writes H.264 with PyAV, which is not installed: pip install av"
        ) from None
    if "libx264" not in av.codecs_available:
        raise MonodistError(
            "--save-video needs the libx264 encoder, which this PyAV build lacks "
            "(install the PyPI wheel: pip install --force-reinstall av)"
        )
    return av


def _even_size(width: int, height: int) -> tuple[int, int]:
    """yuv420p needs even sides: round odd ones up (the frame is padded by one pixel)."""
    return width + width % 2, height + height % 2


class VideoSink(Sink):
    """DIR/<stem>.mp4 per video or image sequence: H.264, yuv420p, plays in browsers and phones.

    Written with PyAV (libx264, `+faststart` so playback starts before the file is loaded).
    Single-image sources get no video. The size is fixed by a source's first frame: odd sides
    are padded to even, and later frames of another size (a folder of mixed images) are resized
    to it. The rate is the source's fps / vid_stride. An interrupted run still closes the file
    properly (the encoder is flushed on close).

    Frames are encoded by a background thread (`monodist.io.writer`; PyAV lets go of the GIL
    while libx264 works): H.264 at 720p costs 25-50 ms of CPU a frame on 2 cores, which in the
    loop's thread added to every frame. The container and stream belong to that thread; a write
    error stops the run at the next frame, and the end of each source waits for its file.
    """

    needs_annotated = True

    def __init__(self, root: Path, *, crf: int = 23, preset: str = "veryfast") -> None:
        self.av = import_av()  # fail before the run starts
        self.root = Path(root)
        self.crf = int(crf)
        self.preset = preset
        self._source: FrameSource | None = None
        self._stem = ""
        self._container: Any = None
        self._stream: Any = None
        self._size: tuple[int, int] = (0, 0)  # frame size before padding (w, h)
        self._paths: list[Path] = []
        self._writer = BackgroundWriter("monodist-video")
        self._queued = False  # frames of the current source were handed to the writer

    def begin_source(self, source: FrameSource, stem: str) -> None:
        self.end_source()
        self._source = source if source.kind != "image" else None
        self._stem = stem

    def _open(self, width: int, height: int) -> None:
        assert self._source is not None
        av = self.av
        path = self.root / f"{self._stem}.mp4"
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            container = av.open(str(path), mode="w", options={"movflags": "+faststart"})
        except (OSError, av.FFmpegError) as e:
            raise OutputError(f"cannot write video: {e}", path=path) from None
        rate = Fraction(self._source.output_fps).limit_denominator(1001)
        stream = container.add_stream(
            "libx264", rate=rate, options={"crf": str(self.crf), "preset": self.preset}
        )
        stream.width, stream.height = _even_size(width, height)
        stream.pix_fmt = "yuv420p"
        self._container, self._stream = container, stream
        self._size = (width, height)
        self._paths.append(path)

    def write(self, result: FrameResult) -> None:
        if self._source is None:
            return
        if result.annotated is None:
            raise ValueError("VideoSink needs annotated frames")
        # the annotated frame is a fresh copy per frame: the thread may keep it
        self._writer.submit(partial(self._encode, result.annotated))
        self._queued = True

    def _encode(self, image: np.ndarray) -> None:
        """(writer thread) One frame into the current source's file, opened at its first."""
        import cv2

        h, w = image.shape[:2]
        if self._container is None:
            self._open(w, h)
        if (w, h) != self._size:
            image = cv2.resize(image, self._size, interpolation=cv2.INTER_AREA)
        ew, eh = self._stream.width, self._stream.height
        if (ew, eh) != self._size:
            image = cv2.copyMakeBorder(
                image, 0, eh - self._size[1], 0, ew - self._size[0], cv2.BORDER_CONSTANT
            )
        frame = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="bgr24")
        try:
            for packet in self._stream.encode(frame):
                self._container.mux(packet)
        except (OSError, self.av.FFmpegError) as e:
            raise OutputError(f"cannot write video: {e}", path=self._paths[-1]) from None

    def end_source(self) -> None:
        if self._queued:
            self._queued = False
            self._writer.submit(self._finish)
            self._writer.drain()
        self._source = None

    def _finish(self) -> None:
        """(writer thread) Flush the encoder and close the current file."""
        if self._container is not None:
            container, self._container = self._container, None
            try:
                for packet in self._stream.encode():  # flush delayed frames
                    container.mux(packet)
                container.close()
            except (OSError, self.av.FFmpegError) as e:
                raise OutputError(f"cannot write video: {e}", path=self._paths[-1]) from None
            finally:
                self._stream = None

    def close(self) -> None:
        try:
            self.end_source()
        finally:
            self._writer.close()

    def outputs(self) -> list[Path]:
        return list(self._paths)


def optional_sinks(
    *, video: Path | None = None, labels: Path | None = None, tracks: Path | None = None
) -> list[Sink]:
    """The sinks `detect` and `batch` add on request: an annotated video in the folder `video`,
    KITTI label files in `labels`, MOT track files in `tracks` (None: not written).

    One place for both commands, so an input gives the same outputs either way; the label and
    track writers are imported only when asked for.
    """
    sinks: list[Sink] = []
    if video is not None:
        sinks.append(VideoSink(video))
    if labels is not None:
        from monodist.io.kitti_results import KittiLabelSink

        sinks.append(KittiLabelSink(labels))
    if tracks is not None:
        from monodist.io.mot import MotSink

        sinks.append(MotSink(tracks))
    return sinks
