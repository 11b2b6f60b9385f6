"""Live sources: a camera index (`0`), a stream URL (`rtsp://`, `http(s)://`, ...) or `-` (stdin).

A live source never ends by itself (stdin ends at end of file), so everything about it differs
from a video file:

- **Reading runs in a thread** that owns the capture: it decodes while the pipeline processes,
  so the network or camera is drained at its own rate. Without `realtime` the frames go through
  a small bounded queue, every one in order: when processing is slower than the stream the
  reader waits (back-pressure) and latency grows. With `realtime` the queue is one slot that
  holds the newest frame: a frame that arrives while the previous one is processed replaces the
  one waiting, which is counted in `dropped`, so latency stays bounded by one frame's
  processing time.
- **Times come from the stream** (PyAV's frame timestamps, counted from the first frame), except
  for formats that carry none, where FFmpeg invents 25 frames/s (MJPEG over HTTP, raw JPEG on
  stdin) and cameras that give none: those take the wall clock since the first frame. Either way
  times only increase (a timestamp that goes back, as after a reconnect, is re-based), because
  they feed the tracker's velocities.
- **Frame numbers** count every frame decoded from the stream, dropped and stride-skipped ones
  included, so gaps in `Frame.index` show where frames were dropped; they keep counting across
  reconnects, so no output file is overwritten.
- **A lost stream reconnects**: on a read failure (connection closed, no data for `timeout_s`,
  camera gone) the reader reopens it up to `reconnects` times, waiting `backoff_s` before the
  first try and doubling up to `max_backoff_s`, with one warning line per attempt; then the
  source raises `MonodistError("stream lost: ...")` naming the URL, and the pipeline keeps the
  frames before it. Stdin cannot be reopened: a read failure there is lost at once, and end of
  file is the normal end. An http(s) URL to a file (served with a length, or with a duration:
  an mp4 on a web server) also just ends, rather than being replayed by each reconnect.
- **Opening fails fast and in one line** (`cannot open stream: Connection refused`, `no camera
  at index 0`) within `timeout_s`, before any output exists.

URLs and stdin are read with PyAV (its FFmpeg takes a timeout, reports typed errors and real
timestamps; OpenCV's capture invents them for MJPEG), cameras with OpenCV (`cv2.VideoCapture`
opens a camera by index on every platform). Credentials in a URL (`rtsp://user:pw@host`) are
written as `user:***` in outputs and messages.
"""

from __future__ import annotations

import collections
import logging
import math
import re
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Protocol
from urllib.parse import urlsplit, urlunsplit

import numpy as np

from monodist.errors import MonodistError
from monodist.io.sources import (
    _FPS_RANGE,
    DEFAULT_FPS,
    MAX_PIXELS,
    Frame,
    FrameSource,
    check_pixels,
    to_bgr8,
)

_log = logging.getLogger(__name__)

STREAM_SCHEMES = ("rtsp", "rtsps", "rtmp", "rtmps", "http", "https")
STDIN = "-"
# FFmpeg formats without timestamps of their own: it numbers their frames at a guessed 25 fps.
_UNTIMED_FORMATS = {"mpjpeg", "mjpeg", "image2", "image2pipe"}  # and every "*_pipe"


@dataclass(frozen=True)
class LiveOptions:
    """How live sources are read.

    realtime: keep only the newest frame (drop the ones that arrive while one is processed)
    instead of processing every frame in order. reconnects: attempts after a lost stream
    before giving up (0: give up at once). backoff_s, max_backoff_s: the wait before the first
    attempt, doubled after each, up to this. timeout_s: how long opening, and each read, may
    wait for data. queue_size: frames decoded ahead without realtime.
    """

    realtime: bool = False
    reconnects: int = 5
    backoff_s: float = 0.5
    max_backoff_s: float = 8.0
    timeout_s: float = 5.0
    queue_size: int = 8

    def __post_init__(self) -> None:
        if self.reconnects < 0:
            raise MonodistError(f"--reconnect must be 0 or more, got {self.reconnects}")
        if not (self.timeout_s > 0 and self.backoff_s >= 0 and self.queue_size >= 1):
            raise ValueError(f"invalid live options: {self}")


def is_live(spec: str | Path) -> bool:
    """Whether a command-line source names a live stream: `-`, a camera index, a stream URL.

    Only strings: a Path is always a file. A digit string that is an existing file or folder
    (KITTI tracking sequences are folders named 0000, 0001, ...) is that path, not a camera.
    """
    if not isinstance(spec, str):
        return False
    if spec == STDIN:
        return True
    if spec.isascii() and spec.isdigit():
        return not Path(spec).exists()
    scheme, sep, _ = spec.partition("://")
    return bool(sep) and scheme.lower() in STREAM_SCHEMES


def display_name(spec: str) -> str:
    """The source as written to outputs and messages: a URL's password replaced by ***."""
    if "://" not in spec:
        return spec
    parts = urlsplit(spec)
    userinfo, at, hostport = parts.netloc.rpartition("@")
    if not at or ":" not in userinfo:
        return spec
    user = userinfo.split(":", 1)[0]
    return urlunsplit(parts._replace(netloc=f"{user}:***@{hostport}"))


def live_stem(spec: str) -> str:
    """A file name for a live source's outputs: stdin, camera0, or the URL's last path part
    (its host when the path is empty), with anything but letters, digits, . _ - as _."""
    if spec == STDIN:
        return "stdin"
    if spec.isdigit():
        return f"camera{int(spec)}"
    parts = urlsplit(spec)
    name = PurePosixPath(parts.path).stem or parts.hostname or ""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "stream"


# ---------------------------------------------------------------------------------------------
# Timestamps


class StreamClock:
    """Frame times in seconds from the first frame, always increasing.

    `clock(stream_s)`: the stream's own timestamp, shifted so the first frame is at 0; None (no
    timestamps) takes the wall clock since the first frame. A timestamp at or before the last
    time (a stream that restarts its clock, a reconnect) is re-based to one nominal frame
    (`1 / fps`) after it, and the stream's times go on from there. `rebase()`: after a
    reconnect, the next timestamp continues from the wall clock.
    """

    def __init__(self, fps: float, now: Callable[[], float] = time.monotonic) -> None:
        self.nominal = 1.0 / fps
        self.now = now
        self.start: float | None = None  # wall-clock time of the first frame
        self.offset: float | None = None  # added to stream timestamps
        self.last = -math.inf

    def rebase(self) -> None:
        self.offset = None

    def __call__(self, stream_s: float | None) -> float:
        wall = self.now()
        if self.start is None:
            self.start = wall
        elapsed = wall - self.start
        if stream_s is None or not math.isfinite(stream_s):
            t = elapsed
        else:
            if self.offset is None:
                self.offset = max(elapsed, self.last + self.nominal) - stream_s
            t = stream_s + self.offset
        if t <= self.last:
            t = self.last + self.nominal
            if stream_s is not None and math.isfinite(stream_s):
                self.offset = t - stream_s
        self.last = t
        return t


# ---------------------------------------------------------------------------------------------
# Readers: one open capture each; `read()` gives the next decoded frame.


class _StreamLost(Exception):
    """Internal: opening or reading failed; args[0] is the reason, one line."""

    @property
    def reason(self) -> str:
        return str(self.args[0])


@dataclass(frozen=True, eq=False)
class _Raw:
    """A frame as decoded, not yet converted to BGR (in realtime mode most are dropped, so the
    conversion is left to the consumer). convert is None for a packet that did not decode."""

    convert: Callable[[], np.ndarray] | None
    stream_s: float | None
    width: int
    height: int


class _Reader(Protocol):
    fps: float | None  # the stream's own rate, None when it has none
    width: int  # frame size from the stream's header, 0 if unknown
    height: int
    finite: bool  # end of stream is the normal end (stdin, a file on a web server)

    def read(self) -> _Raw | None:
        """The next frame, None at the end; _StreamLost when the stream fails."""
        ...

    def close(self) -> None: ...


def import_av() -> Any:
    """PyAV, or a MonodistError saying how to install it."""
    try:
        import av
    except ImportError:
        raise MonodistError(
            "reading a stream (a URL or - for stdin) needs PyAV, which is not installed: "
            "pip install av"
        ) from None
    return av


def _plausible(fps: float) -> float | None:
    low, high = _FPS_RANGE
    return float(fps) if math.isfinite(fps) and low <= fps <= high else None


class _AvReader:
    """A URL or stdin, demuxed and decoded with PyAV (the first video stream)."""

    def __init__(self, av: Any, spec: str, timeout_s: float) -> None:
        self.av = av
        self.timeout_s = timeout_s
        try:
            if spec == STDIN:
                self.container = av.open(_stdin(), mode="r")
            else:
                self.container = av.open(spec, mode="r", timeout=(timeout_s, timeout_s))
        except (av.FFmpegError, OSError) as e:
            raise _StreamLost(self._describe(e)) from None
        if not self.container.streams.video:
            self.container.close()
            raise _StreamLost("it holds no video")
        self.stream = self.container.streams.video[0]
        name = self.container.format.name
        timed = name not in _UNTIMED_FORMATS and not name.endswith("_pipe")
        self.timed = timed
        rate = self.stream.average_rate or self.stream.guessed_rate
        self.fps = _plausible(float(rate)) if timed and rate else None
        self.width = int(self.stream.codec_context.width or 0)
        self.height = int(self.stream.codec_context.height or 0)
        # A file (stdin, or served with a length or a duration) ends; a live stream is lost.
        size, duration = self.container.size, self.container.duration
        self.finite = spec == STDIN or size is not None or duration is not None
        self._packets = self.container.demux(self.stream)
        self._pending: collections.deque[_Raw] = collections.deque()
        self._eof = False

    def _describe(self, error: BaseException) -> str:
        if isinstance(error, self.av.error.ExitError):  # FFmpeg's interrupt: our timeout
            return f"no data for {self.timeout_s:g} s"
        return getattr(error, "strerror", None) or str(error)

    def read(self) -> _Raw | None:
        while not self._pending:
            if self._eof:
                return None
            try:
                packet = next(self._packets)
            except StopIteration:
                self._eof = True
                continue
            except (self.av.FFmpegError, OSError) as e:
                raise _StreamLost(self._describe(e)) from None
            try:
                frames = packet.decode()
            except self.av.FFmpegError:  # damaged data costs this packet only
                self._pending.append(_Raw(None, None, 0, 0))
                continue
            self._pending.extend(self._raw(f) for f in frames)
        return self._pending.popleft()

    def _raw(self, frame: Any) -> _Raw:
        stream_s = frame.time if self.timed else None
        return _Raw(lambda: frame.to_ndarray(format="bgr24"), stream_s, frame.width, frame.height)

    def close(self) -> None:
        try:
            self.container.close()
        except Exception:  # closing a broken connection may fail again: nothing left to save
            _log.debug("closing the stream failed", exc_info=True)


def _stdin() -> Any:
    """Standard input as a binary file for PyAV; refused when it is a terminal (nothing piped
    in: reading would wait for typed bytes) or empty (FFmpeg would call it invalid data)."""
    if sys.stdin is None or sys.stdin.isatty():
        raise _StreamLost("standard input is a terminal: pipe a video into it (... | detect -)")
    stream = sys.stdin.buffer
    # peek waits for the first bytes of a pipe, or its end, and consumes nothing
    if hasattr(stream, "peek") and not stream.peek(1):
        raise _StreamLost("standard input is empty: nothing was piped in")
    return stream


class _CameraReader:
    """A camera by index, through OpenCV (V4L2, AVFoundation, Media Foundation, ...)."""

    finite = False

    def __init__(self, index: int) -> None:
        import cv2

        self.cv2 = cv2
        self.cap = cv2.VideoCapture(index)
        if not self.cap.isOpened():
            self.cap.release()
            raise _StreamLost("no such camera, or it is in use")
        self.fps = _plausible(self.cap.get(cv2.CAP_PROP_FPS))
        self.width = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT))

    def read(self) -> _Raw:
        ok, image = self.cap.read()
        if not ok or image is None:
            raise _StreamLost("the camera gave no frame")
        # The driver's capture time where it gives one (V4L2 does); 0 means none.
        msec = self.cap.get(self.cv2.CAP_PROP_POS_MSEC)
        stream_s = msec / 1000.0 if msec > 0 else None
        h, w = image.shape[:2]
        return _Raw(lambda: image, stream_s, w, h)

    def close(self) -> None:
        self.cap.release()


def _open_reader(spec: str, timeout_s: float) -> _Reader:
    """The reader for a live spec; _StreamLost with the reason if it does not open."""
    if spec.isdigit():
        return _CameraReader(int(spec))
    return _AvReader(import_av(), spec, timeout_s)


# ---------------------------------------------------------------------------------------------
# Between the reader thread and the pipeline


@dataclass(frozen=True, eq=False)
class _Item:
    raw: _Raw
    index: int
    time_s: float


@dataclass(frozen=True)
class _End:
    """The reader stopped: error None at the normal end, else what the consumer raises."""

    error: BaseException | None = None


class FrameBuffer:
    """Frames from the reader thread to the consumer.

    Not realtime: a FIFO of `size`; `put` waits while it is full (back-pressure: every frame is
    processed, in order). Realtime: one slot; `put` replaces a frame not yet taken, counting it
    in `dropped`. `finish` queues the end after the frames already in; it never waits and is
    never dropped.
    """

    def __init__(self, realtime: bool, size: int = 8) -> None:
        self.realtime = realtime
        self.size = 1 if realtime else size
        self.dropped = 0
        self._items: collections.deque[_Item] = collections.deque()
        self._end: _End | None = None
        self._cond = threading.Condition()

    def put(self, item: _Item, stop: threading.Event) -> None:
        with self._cond:
            if self.realtime and self._items:
                self._items.clear()
                self.dropped += 1
            while len(self._items) >= self.size and not stop.is_set():
                self._cond.wait(0.1)  # wakes on get; checks stop now and then
            if stop.is_set():
                return
            self._items.append(item)
            self._cond.notify_all()

    def finish(self, error: BaseException | None = None) -> None:
        with self._cond:
            self._end = _End(error)
            self._cond.notify_all()

    def get(self) -> _Item | _End:
        """The next frame, or the end once the frames before it are taken."""
        with self._cond:
            while not self._items and self._end is None:
                self._cond.wait(0.5)  # a timeout keeps Ctrl-C prompt everywhere
            if self._items:
                item = self._items.popleft()
                self._cond.notify_all()
                return item
            return self._end  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------------
# The source


class LiveSource(FrameSource):
    """A camera, stream URL or stdin, read by a thread (see the module docstring).

    Opened here, so a missing camera or an unreachable host fails before the run writes
    anything. After iteration: `dropped` (frames replaced in realtime mode), `reconnects`
    (successful reconnects), and the FrameSource counts. `close()` stops the reader thread and
    releases the capture; iteration does it when it ends, the pipeline when the source is done
    (also on Ctrl-C).
    """

    kind = "live"

    def __init__(
        self,
        spec: str,
        *,
        fallback_fps: float = DEFAULT_FPS,
        vid_stride: int = 1,
        max_frames: int | None = None,
        max_pixels: int | None = MAX_PIXELS,
        live: LiveOptions | None = None,
    ) -> None:
        self.spec = spec
        self.options = live or LiveOptions()
        name = display_name(spec)
        self._reader: _Reader | None = self._open(name)
        try:  # the header's frame size, before a frame is decoded
            check_pixels(self._reader.width, self._reader.height, max_pixels, name)
        except MonodistError:
            self._reader.close()
            raise
        fps = self._reader.fps or fallback_fps
        super().__init__(name, live_stem(spec), fps, vid_stride, max_frames, max_pixels)
        self.reconnects = 0
        self._running: tuple[threading.Thread, threading.Event, FrameBuffer] | None = None

    def _open(self, name: str) -> _Reader:
        try:
            return _open_reader(self.spec, self.options.timeout_s)
        except _StreamLost as e:
            what = "camera" if self.spec.isdigit() else "stream"
            raise MonodistError(f"cannot open {what}: {e.reason}", path=name) from None

    def expected_frames(self) -> int | None:
        return self.max_frames

    def __iter__(self) -> Iterator[Frame]:
        self._stop_reading()  # a second iteration reads on from a fresh connection
        self.frames_read, self.dropped, self.skipped = 0, 0, []
        reader = self._reader or self._open(self.name)
        self._reader = None  # the thread owns it now
        stop = threading.Event()
        buffer = FrameBuffer(self.options.realtime, self.options.queue_size)
        thread = threading.Thread(
            target=self._read_loop, args=(reader, buffer, stop), name="monodist-live", daemon=True
        )
        self._running = (thread, stop, buffer)
        thread.start()
        try:
            while self.max_frames is None or self.frames_read < self.max_frames:
                item = buffer.get()
                self.dropped = buffer.dropped
                if isinstance(item, _End):
                    if item.error is not None:
                        raise item.error
                    return
                image = self._convert(item)
                if image is not None:
                    self.frames_read += 1
                    yield Frame(image, item.index, item.time_s, None)
        finally:
            self.close()

    def _convert(self, item: _Item) -> np.ndarray | None:
        try:
            return to_bgr8(item.raw.convert())  # type: ignore[misc]
        except Exception as e:  # a frame the converter refuses costs only itself
            self._skip(f"{self.name} frame {item.index}", f"cannot be converted ({e})")
            return None

    def close(self) -> None:
        """Stop the reader thread and release the capture (idempotent, never raises).

        The thread is a daemon and is given its read timeout to finish the current read, so a
        Ctrl-C on a silent stream may take that long."""
        self._stop_reading()
        if self._reader is not None:
            reader, self._reader = self._reader, None
            reader.close()

    def _stop_reading(self) -> None:
        running, self._running = self._running, None
        if running is not None:
            thread, stop, buffer = running
            stop.set()
            # Wait out the current read (it ends within the read timeout): a daemon thread still
            # inside PyAV when the interpreter exits would race the container's teardown.
            thread.join(timeout=self.options.timeout_s + 1.0)
            self.dropped = buffer.dropped

    # -- the reader thread ----------------------------------------------------------------

    def _read_loop(self, reader: _Reader, buffer: FrameBuffer, stop: threading.Event) -> None:
        """Decode frames into `buffer` until stopped, the end, or a stream lost for good."""
        clock = StreamClock(self.fps)
        decoded = 0  # every frame the stream gave, kept or not: Frame.index
        try:
            while not stop.is_set():
                try:
                    raw = reader.read()
                except _StreamLost as e:
                    raw, lost = None, e.reason
                else:
                    if raw is None and reader.finite:
                        break  # end of file: the normal end of stdin or of a served file
                    lost = "the stream ended"
                if raw is None:
                    reader.close()
                    new = self._reconnect(lost, stop)
                    if new is None:
                        return
                    reader = new
                    clock.rebase()
                    continue
                index, decoded = decoded, decoded + 1
                time_s = clock(raw.stream_s)
                if index % self.vid_stride == 0 and self._decodable(raw, index):
                    buffer.put(_Item(raw, index, time_s), stop)
        except BaseException as e:  # MonodistError: stream lost; anything else is a bug
            buffer.finish(e)
        else:
            buffer.finish(None)
        finally:
            reader.close()

    def _decodable(self, raw: _Raw, index: int) -> bool:
        """False (and the frame recorded as skipped) for a damaged or too large frame."""
        frame = f"{self.name} frame {index}"
        if raw.convert is None:
            self._skip(frame, "cannot be decoded")
            return False
        try:
            check_pixels(raw.width, raw.height, self.max_pixels, frame)
        except MonodistError as error:
            self._skip(frame, error.message)
            return False
        return True

    def _reconnect(self, reason: str, stop: threading.Event) -> _Reader | None:
        """Reopen the stream with back-off; None if stopped meanwhile; MonodistError when every
        attempt failed (stdin: at once, a pipe cannot be reopened)."""
        attempts = 0 if self.spec == STDIN else self.options.reconnects
        delay, first, began = self.options.backoff_s, reason, time.monotonic()
        for attempt in range(1, attempts + 1):
            _log.warning(
                "%s: stream lost (%s); reconnecting in %.1f s (attempt %d of %d)",
                self.name,
                reason,
                delay,
                attempt,
                attempts,
            )
            if stop.wait(delay):
                return None
            try:
                reader = _open_reader(self.spec, self.options.timeout_s)
            except _StreamLost as e:
                reason = e.reason
                delay = min(2 * delay, self.options.max_backoff_s)
                continue
            self.reconnects += 1
            _log.info("%s: reconnected (attempt %d)", self.name, attempt)
            return reader
        if attempts == 0:
            raise MonodistError(f"stream lost: {first}", path=self.name)
        seconds = time.monotonic() - began
        raise MonodistError(
            f"stream lost: {first}; {attempts} reconnect attempts in {seconds:.1f} s failed "
            f"(last: {reason})",
            path=self.name,
        )
