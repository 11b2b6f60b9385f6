"""Frame sources: images, image sequences (folders, globs), video files and live streams.

Every source yields `Frame`s one at a time, so memory stays flat however long the video is.
A folder or glob is an image *sequence*: a video at `fps` frames per second (10 by default,
the rate of KITTI sequences). Frames are numbered by their position in the original sequence
(the decoded frame number, counted from 0 per source, *before* `vid_stride` skips frames), so
`Frame.index` with `vid_stride=3` goes 0, 3, 6, ... and `time_s = index / fps` is the frame's
time in the original video.

Problems with the input are `MonodistError`s naming the file. Opening a source (`open_source`)
checks only what is cheap (the path exists, the extension is known, a video opens and has a
first frame). A frame costs only itself: an image of a sequence that cannot be decoded (empty,
truncated, not an image, above the pixel limit) and a video frame that does not convert are
skipped with one warning line naming the file (or the video and frame index) and the reason, and
listed in `FrameSource.skipped`; the source goes on, and frame numbers and times still come from
the frame's position, so tracking bridges the gap. A sequence none of whose images decodes
raises. A video that ends before its header's frame count keeps the frames that decoded and
reports `cut_short`.

Images are refused above `max_pixels` (100 megapixels by default) from their header, before a
byte is decoded: a 30,000 x 30,000 PNG of under 1 MB would take 2.7 GB to decode. Videos are
refused the same way from their frame size.

Live sources (a camera index, a stream URL, `-` for stdin) are `monodist.io.live.LiveSource`,
opened here too: see that module.
"""

from __future__ import annotations

import glob
import itertools
import logging
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from monodist.errors import MonodistError
from monodist.io.imageheader import image_size
from monodist.names import printable

if TYPE_CHECKING:
    import cv2

    from monodist.io.live import LiveOptions

_log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")
DEFAULT_FPS = 10.0  # KITTI sequences are recorded at 10 Hz
# A header fps outside this range is taken as broken (0, 1e-6 and 90000 have all been seen).
_FPS_RANGE = (1.0, 1000.0)
# Largest image decoded by default: a 12,000 x 8,000 still (96 MP) passes, a 30,000^2 bomb not.
MAX_PIXELS = 100_000_000


@dataclass(frozen=True, eq=False)
class Frame:
    """One decoded frame.

    image: (H, W, 3) uint8 BGR. index: the decoded frame number within its source, from 0
    (stride-skipped frames still count). time_s: index / fps. path: the image file the frame
    came from, None for video frames.
    """

    image: np.ndarray
    index: int
    time_s: float
    path: Path | None


def natural_key(path: Path) -> list[object]:
    """Sort key that orders `img2.png` before `img10.png` (digits compare as numbers)."""
    parts = re.split(r"([0-9]+)", path.name)  # ASCII digits: "²".isdigit() but int("²") fails
    return [int(p) if p.isascii() and p.isdigit() else p.lower() for p in parts]


def to_bgr8(image: np.ndarray) -> np.ndarray:
    """Any decoded image as (H, W, 3) uint8 BGR.

    Grey (H, W) / (H, W, 1) is replicated; grey+alpha and BGRA lose alpha; 16-bit is shifted to
    8-bit (65535 -> 255); float images in 0..1 are scaled by 255 (others clipped to 0..255).
    """
    import cv2

    img = np.asarray(image)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)  # keep the top byte: 16-bit full range -> 8-bit
    elif img.dtype.kind == "f":
        finite = np.nan_to_num(img.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        scale = 255.0 if finite.size and finite.max() <= 1.0 else 1.0
        img = np.clip(finite * scale + 0.5, 0, 255).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    channels = img.shape[2]
    if channels == 1 or channels == 2:  # grey, grey + alpha
        return cv2.cvtColor(np.ascontiguousarray(img[:, :, 0]), cv2.COLOR_GRAY2BGR)
    if channels == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(img[:, :, :3])


def check_pixels(width: int, height: int, max_pixels: int | None, path: str | Path) -> None:
    """MonodistError if a `width` x `height` frame is above `max_pixels` (None: no limit)."""
    if max_pixels is not None and width * height > max_pixels:
        raise MonodistError(
            f"{width}x{height} pixels ({width * height / 1e6:.0f} megapixels) is above the "
            f"limit of {max_pixels / 1e6:g} megapixels (--max-megapixels)",
            path=path,
        )


def read_image(path: Path, max_pixels: int | None = MAX_PIXELS) -> np.ndarray:
    """Decode one image file to (H, W, 3) uint8 BGR; MonodistError naming the file otherwise.

    Decoded from bytes (`cv2.imdecode`) rather than `cv2.imread`, which logs its own warning on
    failure and cannot read non-ASCII paths on every platform. The header's size is checked
    against `max_pixels` before decoding. A PNG without its closing IEND chunk is reported as
    truncated before libpng sees (and complains about) it.
    """
    import cv2

    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise MonodistError(f"cannot read image: {e.strerror or e}", path=path) from None
    if data.size == 0:
        raise MonodistError("image file is empty", path=path)
    size = image_size(data)
    if size is not None:
        check_pixels(*size, max_pixels, path)
    head = data[:8].tobytes()
    if head.startswith(b"\x89PNG") and b"IEND" not in data[-64:].tobytes():
        raise MonodistError("PNG file is truncated (no IEND chunk)", path=path)
    cut_jpeg = head.startswith(b"\xff\xd8") and b"\xff\xd9" not in data[-1024:].tobytes()
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        if cut_jpeg:  # OpenCV 5 decodes no part of a cut JPEG (4.x decoded what it had)
            raise MonodistError("JPEG file is truncated (no end marker)", path=path)
        raise MonodistError("not an image, or a damaged one (cannot be decoded)", path=path)
    if cut_jpeg:
        _log.warning("%s: JPEG has no end marker; it may be truncated", path)
    return to_bgr8(image)


class FrameSource:
    """Base of all sources: names, rates and the bookkeeping the run summary reports.

    name: the path as given. stem: a short name for output files. kind: "image", "images"
    (folder or glob), "video" or "live" (camera, stream, stdin). fps: frames per second of the
    original sequence. max_pixels: the largest frame decoded (None: no limit). After iteration:
    `frames_read` (frames yielded), `skipped` (the frames that could not be decoded: file paths,
    or "<video> frame N", as `printable` text), `cut_short` (the source ended before it said it
    would) and `cut_reason`, `dropped` (live sources with realtime: frames replaced by newer
    ones before they were processed). `close()` releases what the source holds (a live source's
    reader thread and capture); the pipeline calls it when a source is done.
    """

    kind = "image"

    def __init__(
        self,
        name: str,
        stem: str,
        fps: float,
        vid_stride: int = 1,
        max_frames: int | None = None,
        max_pixels: int | None = MAX_PIXELS,
    ) -> None:
        if vid_stride < 1:
            raise MonodistError(f"--vid-stride must be 1 or more, got {vid_stride}")
        if max_frames is not None and max_frames < 1:
            raise MonodistError(f"--max-frames must be 1 or more, got {max_frames}")
        self.name = name
        self.stem = stem
        self.fps = float(fps)
        self.vid_stride = int(vid_stride)
        self.max_frames = max_frames
        self.max_pixels = max_pixels
        self.frames_read = 0
        self.skipped: list[str] = []
        self.cut_short = False
        self.cut_reason = ""
        self.dropped = 0

    @property
    def output_fps(self) -> float:
        """Rate of the yielded frames (fps / vid_stride): the rate to write a video at."""
        return self.fps / self.vid_stride

    def expected_frames(self) -> int | None:
        """How many frames iteration will yield, if known (for progress bars)."""
        return None

    def is_time_sequence(self) -> bool:
        """Whether the frames follow each other in time (a clip), so tracking means something."""
        return self.kind != "image"

    def _limit(self, n: int) -> int:
        """Frames yielded out of `n` decodable ones, after stride and --max-frames."""
        k = -(-n // self.vid_stride)  # ceil: frames 0, s, 2s, ... below n
        return k if self.max_frames is None else min(k, self.max_frames)

    def _skip(self, frame: str, reason: str) -> None:
        """Record a frame that could not be decoded, with one warning line."""
        self.skipped.append(printable(frame))
        _log.warning("%s: %s; frame skipped", self.skipped[-1], reason)

    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError

    def close(self) -> None:
        """Release what the source holds; files are opened and closed by iteration itself."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, fps={self.fps:g})"


class ImageSource(FrameSource):
    """One image file: a single frame with index 0 and time 0."""

    kind = "image"

    def __init__(
        self, path: Path, name: str, fps: float = DEFAULT_FPS, max_pixels: int | None = MAX_PIXELS
    ) -> None:
        super().__init__(name, path.stem, fps, max_pixels=max_pixels)
        self.path = path

    def expected_frames(self) -> int:
        return 1

    def __iter__(self) -> Iterator[Frame]:
        self.frames_read = 0
        image = read_image(self.path, self.max_pixels)  # the only frame: a bad one fails
        self.frames_read = 1
        yield Frame(image, 0, 0.0, self.path)


class ImageSequenceSource(FrameSource):
    """A naturally sorted list of image files (a folder or a glob), played as a video at fps."""

    kind = "images"

    def __init__(
        self,
        paths: Sequence[Path],
        name: str,
        stem: str,
        fps: float = DEFAULT_FPS,
        vid_stride: int = 1,
        max_frames: int | None = None,
        max_pixels: int | None = MAX_PIXELS,
    ) -> None:
        super().__init__(name, stem, fps, vid_stride, max_frames, max_pixels)
        self.paths = list(paths)

    def expected_frames(self) -> int:
        return self._limit(len(self.paths))

    def is_time_sequence(self) -> bool:
        """False when the files are numbered with irregular gaps (KITTI object frames 000001,
        000008, 000142: separate stills, not a clip); True for consecutive or evenly stepped
        numbers, and for names without numbers (nothing says they are not a clip)."""
        numbers = [_trailing_number(p.stem) for p in self.paths]
        if len(numbers) < 3 or any(n is None for n in numbers):
            return True
        steps = {b - a for a, b in itertools.pairwise(numbers)}  # type: ignore[operator]
        return len(steps) == 1

    def __iter__(self) -> Iterator[Frame]:
        self.frames_read = 0
        self.skipped = []
        first_error = ""
        for index in range(0, len(self.paths), self.vid_stride):
            if self.max_frames is not None and self.frames_read >= self.max_frames:
                return
            path = self.paths[index]
            try:
                image = read_image(path, self.max_pixels)
            except MonodistError as error:
                self._skip(str(path), error.message)
                first_error = first_error or f"{printable(path.name)}: {error.message}"
                continue
            self.frames_read += 1
            yield Frame(image, index, index / self.fps, path)
        if self.frames_read == 0 and self.skipped:
            raise MonodistError(
                f"none of its {len(self.skipped)} images could be decoded ({first_error})",
                path=self.name,
            )


def _trailing_number(stem: str) -> int | None:
    match = re.search(r"(\d+)$", stem)
    return int(match.group(1)) if match else None


def valid_fps(value: float, fallback: float, name: str) -> float:
    """The header's fps when plausible; otherwise `fallback`, with a warning saying so."""
    low, high = _FPS_RANGE
    if math.isfinite(value) and low <= value <= high:
        return float(value)
    _log.warning(
        "%s: the video header gives %g frames/s, which cannot be right; using --fps %g",
        name,
        value,
        fallback,
    )
    return float(fallback)


class VideoSource(FrameSource):
    """A video file decoded with OpenCV (`cv2.VideoCapture`, FFmpeg backend), frame by frame.

    The capture is opened when iteration starts and released when it ends (also on break or
    error). Skipped frames (vid_stride) are grabbed but not decoded to BGR.
    """

    kind = "video"

    def __init__(
        self,
        path: Path,
        name: str,
        fallback_fps: float = DEFAULT_FPS,
        vid_stride: int = 1,
        max_frames: int | None = None,
        max_pixels: int | None = MAX_PIXELS,
    ) -> None:
        self.path = path
        cap = _open_capture(path)
        try:
            import cv2

            header_fps = cap.get(cv2.CAP_PROP_FPS)
            count = cap.get(cv2.CAP_PROP_FRAME_COUNT)
            width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            check_pixels(width, height, max_pixels, name)  # before the first frame is decoded
            ok, _ = cap.read()
        finally:
            cap.release()
        if not ok:
            raise MonodistError("no frame could be decoded: not a video, or a damaged one", path)
        fps = valid_fps(header_fps, fallback_fps, name)
        super().__init__(name, path.stem, fps, vid_stride, max_frames, max_pixels)
        # a header whose rate cannot be right cannot be trusted for its frames' stamps either
        self.stamped = fps == header_fps
        # Header frame count; None when the container does not say (<= 0 or not finite).
        self.header_frames = int(count) if math.isfinite(count) and count > 0 else None

    def expected_frames(self) -> int | None:
        return None if self.header_frames is None else self._limit(self.header_frames)

    def __iter__(self) -> Iterator[Frame]:
        import cv2

        self.frames_read = 0
        self.skipped = []
        self.cut_short = False
        cap = _open_capture(self.path)
        decoded = 0  # frames the decoder delivered, skipped ones included
        stopped_early = False
        clock = _FrameClock(self.fps)
        try:
            while True:
                if self.max_frames is not None and self.frames_read >= self.max_frames:
                    stopped_early = True
                    break
                index = decoded
                wanted = index % self.vid_stride == 0
                # grab() demuxes and decodes; retrieve() converts to BGR, only for kept frames.
                if not cap.grab():
                    break
                decoded += 1
                if not wanted:
                    continue
                ok, image = cap.retrieve()
                if not ok or image is None:  # demuxed but not convertible: this frame only
                    self._skip(f"{self.name} frame {index}", "cannot be decoded")
                    continue
                self.frames_read += 1
                stamp_s = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 if self.stamped else math.nan
                time_s = clock(index, stamp_s)
                yield Frame(to_bgr8(image), index, time_s, None)
        finally:
            cap.release()
        if not stopped_early and self.header_frames is not None and decoded < self.header_frames:
            self.cut_short = True
            self.cut_reason = f"decoded {decoded} of {self.header_frames} frames"
            _log.warning(
                "%s: video ended early: %s; the frames that decoded were kept",
                self.name,
                self.cut_reason,
            )


class _FrameClock:
    """A video frame's time from its own timestamp (seconds after the first frame's), so that
    the tracker's time steps, closing speeds and warnings hold for variable-rate recordings (a
    phone's, a dashcam's that drops frames) as for constant-rate ones, where the two agree.

    A frame without a usable stamp (not finite, or not after the previous frame's) is timed by
    the header's rate from the frame before, so times always increase."""

    def __init__(self, fps: float) -> None:
        self.fps = fps
        self.origin: float | None = None  # the first frame's stamp
        self.last_index, self.last_time = 0, -math.inf

    def __call__(self, index: int, stamp_s: float) -> float:
        if self.origin is None and math.isfinite(stamp_s):
            self.origin = stamp_s
        # to the microsecond: a stamp's float noise (300.00000000000006 ms) is no time step
        time_s = round(stamp_s - self.origin, 6) if self.origin is not None else math.nan
        if not time_s > self.last_time:  # NaN too
            time_s = max(self.last_time, 0.0) + (index - self.last_index) / self.fps
        self.last_index, self.last_time = index, time_s
        return time_s


def _open_capture(path: Path) -> cv2.VideoCapture:
    import cv2

    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        cap.release()
        raise MonodistError("cannot open video: not a video, or a damaged one", path=path)
    return cap


def _suffix_error(path: Path) -> MonodistError:
    images = " ".join(IMAGE_SUFFIXES)
    videos = " ".join(VIDEO_SUFFIXES)
    return MonodistError(
        f"unsupported file type {path.suffix or '(no extension)'!r}: "
        f"images {images}; videos {videos}",
        path=path,
    )


def _image_files(paths: Sequence[Path]) -> list[Path]:
    files = [p for p in paths if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    return sorted(files, key=natural_key)


def _glob_stem(pattern: str) -> str:
    """Name for a glob's outputs: the last folder before the first wildcard ("glob" if none)."""
    parts = Path(pattern).parts
    fixed = parts[: next(i for i, p in enumerate(parts) if glob.has_magic(p))]
    name = fixed[-1] if fixed else ""
    return name if name not in ("", ".", "..", "/") else "glob"


def open_source(
    spec: str | Path,
    *,
    fps: float = DEFAULT_FPS,
    vid_stride: int = 1,
    max_frames: int | None = None,
    max_pixels: int | None = MAX_PIXELS,
    live: LiveOptions | None = None,
) -> FrameSource:
    """The source for one command-line argument: an image, a folder, a glob, a video, or (a
    string only) a live stream: a camera index `0` that is not an existing path, an
    `rtsp://` / `rtmp://` / `http(s)://` URL, or `-` for a video stream on stdin.

    fps: the rate of image sequences, and the fallback for videos and streams that have none.
    vid_stride: keep every N-th frame. max_frames: stop each source after this many frames.
    max_pixels: refuse larger frames (None: no limit). live: how live sources are read
    (realtime, reconnects; `monodist.io.live.LiveOptions`, its defaults when None).
    Raises MonodistError (naming the path) for a missing path, an unknown extension, a folder
    or glob without images, a video that does not open, or a stream or camera that does not.
    """
    if not (math.isfinite(fps) and fps > 0):
        raise MonodistError(f"--fps must be a positive number, got {fps:g}")
    if vid_stride < 1:
        raise MonodistError(f"--vid-stride must be 1 or more, got {vid_stride}")
    if max_frames is not None and max_frames < 1:
        raise MonodistError(f"--max-frames must be 1 or more, got {max_frames}")
    if max_pixels is not None and max_pixels < 1:
        raise MonodistError(f"--max-megapixels must be above 0, got {max_pixels / 1e6:g}")
    name = str(spec)
    options = {"vid_stride": vid_stride, "max_frames": max_frames, "max_pixels": max_pixels}
    from monodist.io.live import LiveSource, is_live  # live imports this module

    if is_live(spec):
        return LiveSource(str(spec), fallback_fps=fps, live=live, **options)
    path = Path(spec).expanduser()
    if not path.exists() and glob.has_magic(name):
        files = _image_files([Path(p) for p in glob.glob(str(path), recursive=True)])
        if not files:
            raise MonodistError("no image files match this pattern", path=name)
        return ImageSequenceSource(files, name, _glob_stem(name), fps=fps, **options)
    if not path.exists():
        raise MonodistError("no such file or folder", path=name)
    if path.is_dir():
        files = _image_files(list(path.iterdir()))
        if not files:
            raise MonodistError(
                f"folder holds no image files ({' '.join(IMAGE_SUFFIXES)})", path=name
            )
        stem = path.resolve().name or "root"
        return ImageSequenceSource(files, name, stem, fps=fps, **options)
    suffix = path.suffix.lower()
    if suffix in IMAGE_SUFFIXES:
        return ImageSource(path, name, fps=fps, max_pixels=max_pixels)
    if suffix in VIDEO_SUFFIXES:
        if path.stat().st_size == 0:
            raise MonodistError("video file is empty", path=name)
        return VideoSource(path, name, fallback_fps=fps, **options)
    raise _suffix_error(path)
