"""The event index of a run: one CSV row per episode of a forward-collision warning or of an
in-path vehicle too near, with a thumbnail of its worst moment and a timeline per video.

Why: a detections.csv holds a row per box per frame, hours of them; the few seconds that matter
(the car ahead braking, a tailgater) are what a person reviewing a drive wants first.

An **episode** belongs to one track. It opens at the first frame in which the track's box has a
warning (`caution` or `danger`, monodist.track.warning) or is in the ego path and nearer than
`min_distance_m` (its smoothed depth; this also catches a near car pulling away, which does not
warn). It closes when neither has held for more than `gap_s` (0.5 s) of the source's time, or
when its source ends: a warning that flickers off for a frame or two of a 10-30 Hz video stays
one episode, while two approaches a second apart are two (only frames seen without a hold
count: two held frames far apart stay one episode). Its end is the last frame in which it held.
Its `level` is the highest warning of the episode (`none` for a near vehicle that never warned).
Its **worst frame** is the one with the highest level, then the lowest TTC, then the nearest
depth.

Layout (`EventSink(DIR / "events.csv")`):
  DIR/events.csv                                  one row per episode, as episodes end
  DIR/events/<stem>_<track>_<start frame:06d>.jpg the worst frame, its box drawn, 640 px wide
  DIR/events/<stem>_timeline.png                  per source with a warning: nearest in-path
                                                  depth and lowest TTC over time, warnings
                                                  shaded (needs matplotlib, `monodist[plots]`)

Memory stays bounded: an open episode keeps only its worst frame so far, already downscaled to
the thumbnail's width (about 0.7 MB for a 16:9 frame), and a source's timeline keeps 25 bytes a
frame (about 3 MB for an hour at 30 frames/s). Rows are written and flushed as episodes close,
so a live or interrupted run keeps every finished episode.
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import math
import os
from array import array
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from monodist.annotate import WARNING_COLORS, BoxAnnotator
from monodist.detections import Detections
from monodist.errors import MonodistError, writing
from monodist.io.sinks import FrameResult, Sink
from monodist.names import printable
from monodist.track.tracker import TIME_TOLERANCE_S
from monodist.track.warning import LEVELS, WarningConfig

if TYPE_CHECKING:
    from monodist.io.sources import FrameSource

_log = logging.getLogger(__name__)

EVENTS_CSV = "events.csv"
EVENTS_DIR = "events"
GAP_S = 0.5  # an episode closes after this long without a warning or a near in-path box
THUMB_WIDTH = 640  # thumbnails are downscaled to this width (never upscaled)
EVENT_COLUMNS: tuple[str, ...] = (
    "source", "track_id", "class", "level", "start_s", "end_s", "duration_s", "start_frame",
    "end_frame", "worst_frame", "worst_s", "min_ttc_s", "nearest_m", "thumbnail",
)  # fmt: skip


def resolve_events(flag: bool | None, tracking: bool) -> bool:
    """Whether a run writes events: `--events` / `--no-events`, or by default when it tracks.

    Episodes are made of tracks, so `--events` with `--no-track` is an error rather than a
    quietly missing file."""
    if flag and not tracking:
        raise MonodistError("--events needs tracking: drop --no-track (or --events)")
    return tracking if flag is None else flag


def _fmt(value: float, decimals: int) -> str:
    """A number with fixed decimals; NaN and inf (nothing measured) as an empty field."""
    return f"{value:.{decimals}f}" if math.isfinite(value) else ""


def _worst_key(level: int, ttc_s: float, depth_m: float) -> tuple[int, float, float]:
    """Orders frames of an episode: a higher level, then a lower TTC, then a nearer depth."""
    ttc = ttc_s if math.isfinite(ttc_s) else math.inf
    depth = depth_m if math.isfinite(depth_m) else math.inf
    return level, -ttc, -depth


@dataclass
class Episode:
    """One open or finished episode of a track (see the module docstring)."""

    track_id: int
    start_s: float
    start_frame: int
    end_s: float = math.nan
    end_frame: int = -1
    level: int = 0
    min_ttc_s: float = math.inf
    nearest_m: float = math.inf
    classes: Counter[str] = field(default_factory=Counter)
    worst: tuple[int, float, float] | None = None
    worst_s: float = math.nan
    worst_frame: int = -1
    thumb: np.ndarray | None = None  # the worst frame so far, downscaled
    thumb_box: Detections | None = None  # its box, in the thumbnail's pixels
    lapsed: bool = False  # a frame has come since end_s in which it did not hold

    def extend(
        self, time_s: float, frame: int, level: int, ttc_s: float, depth_m: float, name: str
    ) -> tuple[int, float, float]:
        """Add one frame in which the episode holds; returns that frame's worst-key."""
        self.end_s, self.end_frame, self.lapsed = time_s, frame, False
        self.level = max(self.level, level)
        if math.isfinite(ttc_s):
            self.min_ttc_s = min(self.min_ttc_s, ttc_s)
        if math.isfinite(depth_m):
            self.nearest_m = min(self.nearest_m, depth_m)
        self.classes[name] += 1
        return _worst_key(level, ttc_s, depth_m)

    def row(self, source: str, thumbnail: str) -> list[str]:
        """The episode as a row of EVENT_COLUMNS (the class: the one seen most often)."""
        return [
            source,
            str(self.track_id),
            self.classes.most_common(1)[0][0] if self.classes else "",
            LEVELS[self.level],
            _fmt(self.start_s, 3),
            _fmt(self.end_s, 3),
            _fmt(self.end_s - self.start_s, 3),
            str(self.start_frame),
            str(self.end_frame),
            str(self.worst_frame),
            _fmt(self.worst_s, 3),
            _fmt(self.min_ttc_s, 2),
            _fmt(self.nearest_m, 2),
            thumbnail,
        ]


class Timeline:
    """Per frame of one source: time, nearest in-path depth, lowest in-path TTC, highest warning.

    Plain typed arrays (25 bytes a frame), not lists of Python floats (about 100)."""

    def __init__(self) -> None:
        self.time_s = array("d")
        self.nearest_m = array("d")
        self.ttc_s = array("d")
        self.level = array("b")

    def add(self, time_s: float, depth_m: np.ndarray, ttc_s: np.ndarray, level: int) -> None:
        """One frame; depth_m and ttc_s are those of its in-path boxes (NaN where unknown)."""
        depth = depth_m[np.isfinite(depth_m)]
        ttc = ttc_s[np.isfinite(ttc_s)]
        self.time_s.append(time_s)
        self.nearest_m.append(float(depth.min()) if depth.size else math.nan)
        self.ttc_s.append(float(ttc.min()) if ttc.size else math.nan)
        self.level.append(level)

    @property
    def warned(self) -> bool:
        return any(self.level)


def _pyplot_free_figure() -> Any:
    """matplotlib's Figure class, or None when matplotlib is not installed.

    A Figure made directly draws with the Agg canvas; pyplot (global state, a GUI backend that
    may try to open a display) is never imported."""
    try:
        from matplotlib.figure import Figure
    except ImportError:
        return None
    return Figure


def _runs(level: np.ndarray, at_least: int) -> list[tuple[int, int]]:
    """(first, last) frame positions of each run of frames whose level is >= at_least."""
    on = np.concatenate([[False], level >= at_least, [False]])
    edges = np.flatnonzero(np.diff(on.astype(np.int8)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _timeline_png(figure: Any, timeline: Timeline, title: str, config: WarningConfig) -> bytes:
    """The timeline as PNG bytes: depth above, TTC below, caution / danger spans shaded."""
    t = np.frombuffer(timeline.time_s, np.float64)
    level = np.frombuffer(timeline.level, np.int8)
    fig = figure(figsize=(10, 4.8), layout="constrained")
    ax_depth, ax_ttc = fig.subplots(2, 1, sharex=True)
    ax_depth.plot(t, np.frombuffer(timeline.nearest_m, np.float64), color="black", lw=1.2)
    ax_depth.axhline(config.min_distance_m, color="grey", ls="--", lw=0.8, label="min distance")
    ax_depth.set_ylabel("nearest in-path depth (m)")
    ax_depth.set_ylim(bottom=0)
    ax_depth.legend(loc="upper right", fontsize="small")
    ax_ttc.plot(t, np.frombuffer(timeline.ttc_s, np.float64), color="black", lw=1.2)
    for limit, lvl in ((config.ttc_caution_s, 1), (config.ttc_danger_s, 2)):
        color = _rgb(WARNING_COLORS[lvl])
        ax_ttc.axhline(limit, color=color, ls="--", lw=0.8, label=f"{LEVELS[lvl]} (shaded)")
    ax_ttc.legend(loc="upper right", fontsize="small")
    ax_ttc.set_ylim(0, 2.5 * config.ttc_caution_s)  # TTCs of 20 s and more are no concern
    ax_ttc.set_ylabel("lowest in-path TTC (s)")
    ax_ttc.set_xlabel("time (s)")
    # A span covers its frames plus half a frame each side, so a single frame shows.
    half = float(np.median(np.diff(t))) / 2 if len(t) > 1 else 0.05
    for lvl, alpha in ((1, 0.25), (2, 0.35)):
        for a, b in _runs(level, lvl):
            for ax in (ax_depth, ax_ttc):
                ax.axvspan(t[a] - half, t[b] + half, color=_rgb(WARNING_COLORS[lvl]), alpha=alpha)
    fig.suptitle(title, parse_math=False)  # a '$' in a file name is not TeX
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    return buffer.getvalue()


def _rgb(bgr: tuple[int, int, int]) -> tuple[float, float, float]:
    b, g, r = bgr
    return r / 255, g / 255, b / 255


def _write_bytes(path: Path, data: bytes) -> None:
    with writing(path):
        path.write_bytes(data)


class EventSink(Sink):
    """DIR/events.csv, DIR/events/ thumbnails and timelines (see the module docstring).

    path: the CSV. folder: where thumbnails and timelines go (default: DIR/events). thumb_ref:
    the folder as the CSV's `thumbnail` column names it, relative to the CSV's folder (batch
    writes under temporary names and renames both at the end). Sources that are not tracked
    (single images, --no-track) are ignored; the CSV is written, header only if need be, once
    some source was tracked. `events` counts the rows written.
    """

    def __init__(
        self,
        path: Path,
        folder: Path | None = None,
        *,
        warning: WarningConfig | None = None,
        gap_s: float = GAP_S,
        thumb_width: int = THUMB_WIDTH,
        timelines: bool = True,
        thumb_ref: str = EVENTS_DIR,
    ) -> None:
        self.path = Path(path)
        self.folder = self.path.parent / EVENTS_DIR if folder is None else Path(folder)
        self.warning = warning or WarningConfig()
        self.gap_s = float(gap_s)
        self.thumb_width = int(thumb_width)
        self.timelines = timelines
        self.thumb_ref = thumb_ref
        self.annotator = BoxAnnotator()
        self.events = 0  # rows written
        self.tracked = False  # some source was tracked: the CSV is due
        self._file: TextIO | None = None
        self._folder_made = False
        self._source_name = ""
        self._stem = ""
        self._open: dict[int, Episode] = {}
        self._timeline: Timeline | None = None
        self._last_s = 0.0
        self._no_plots_said = False

    # -- the Sink protocol -----------------------------------------------------------------

    def begin_source(self, source: FrameSource, stem: str) -> None:
        self.end_source()
        self._source_name = printable(source.name)
        self._stem = stem
        self._last_s = 0.0

    def write(self, result: FrameResult) -> None:
        dets = result.detections
        if "warning" not in dets.data:  # not tracked
            return
        self.tracked = True
        if self._timeline is None:
            self._timeline = Timeline()
        t = result.frame.time_s
        t = t if math.isfinite(t) else self._last_s  # the tracker bridges such frames too
        self._last_s = t
        track = dets.data["track_id"].astype(np.int64)
        level = dets.data["warning"].astype(np.int64)
        in_path = dets.data["in_path"].astype(bool)
        depth = dets.data["depth_smooth_m"].astype(np.float64)
        ttc = dets.data["ttc_s"].astype(np.float64)
        with np.errstate(invalid="ignore"):
            near = in_path & (depth < self.warning.min_distance_m)
        # Close first what has lapsed for longer than the gap, so that a frame past the gap
        # opens a new episode instead of extending the old one. Only frames seen without a hold
        # count as a lapse: two held frames far apart (--vid-stride, a stalled stream) stay one
        # episode. The tolerance keeps float noise from deciding.
        gap = self.gap_s + TIME_TOLERANCE_S
        for episode in [e for e in self._open.values() if e.lapsed and t - e.end_s > gap]:
            self._finish(episode)
        for i in np.flatnonzero((track >= 0) & ((level > 0) | near)):
            self._hold(result, int(i), t)
        for episode in self._open.values():
            episode.lapsed = episode.lapsed or episode.end_s < t
        self._timeline.add(t, depth[in_path], ttc[in_path], int(level.max(initial=0)))

    def end_source(self) -> None:
        episodes = sorted(self._open.values(), key=lambda e: (e.start_s, e.track_id))
        timeline, self._timeline = self._timeline, None
        for episode in episodes:
            self._finish(episode)
        if timeline is not None and timeline.warned and self.timelines:
            self._write_timeline(timeline)

    def close(self) -> None:
        try:
            self.end_source()
            if self._file is None and self.tracked:
                self._open_csv()  # no episode: a header-only CSV says so
        finally:
            if self._file is not None:
                file, self._file = self._file, None
                with writing(self.path):
                    file.close()

    def outputs(self) -> list[Path]:
        paths = [self.path] if self.tracked else []
        return paths + ([self.folder] if self._folder_made else [])

    # -- episodes --------------------------------------------------------------------------

    def _hold(self, result: FrameResult, i: int, time_s: float) -> None:
        """Box i of this frame is warned or near: extend (or open) its track's episode."""
        dets = result.detections
        track = int(dets.data["track_id"][i])
        episode = self._open.get(track)
        if episode is None:
            episode = self._open[track] = Episode(track, time_s, result.frame.index)
        key = episode.extend(
            time_s,
            result.frame.index,
            int(dets.data["warning"][i]),
            float(dets.data["ttc_s"][i]),
            float(dets.data["depth_smooth_m"][i]),
            dets.names[dets.class_id[i]],
        )
        if episode.worst is None or key > episode.worst:
            episode.worst, episode.worst_s, episode.worst_frame = key, time_s, result.frame.index
            episode.thumb, episode.thumb_box = self._downscaled(
                result.frame.image, dets[i], result.image_scale
            )

    def _downscaled(
        self, image: np.ndarray, box: Detections, image_scale: float = 1.0
    ) -> tuple[np.ndarray, Detections]:
        """The frame at the thumbnail's width (a copy: the frame is not ours to keep) and the box
        scaled with it. image_scale: image pixels per pixel of the box (FrameResult's)."""
        import cv2

        h, w = image.shape[:2]
        scale = min(1.0, self.thumb_width / w)
        if scale == 1.0:
            return image.copy(), box.with_fields(xyxy=box.xyxy * image_scale)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        return small, box.with_fields(xyxy=box.xyxy * (scale * image_scale))

    def _finish(self, episode: Episode) -> None:
        """Write the episode's thumbnail and row, and forget its frame."""
        del self._open[episode.track_id]
        name = f"{self._stem}_{episode.track_id}_{episode.start_frame:06d}.jpg"
        thumbnail = ""
        if episode.thumb is not None and episode.thumb_box is not None:
            self._write_thumbnail(self.folder / name, episode.thumb, episode.thumb_box)
            thumbnail = printable(f"{self.thumb_ref}/{name}")
        episode.thumb = episode.thumb_box = None
        self._write_row(episode.row(self._source_name, thumbnail))

    def _write_thumbnail(self, path: Path, image: np.ndarray, box: Detections) -> None:
        import cv2

        # Encoded here and written by Python: cv2.imwrite cannot take every path the OS can.
        ok, data = cv2.imencode(
            ".jpg", self.annotator.annotate(image, box), [cv2.IMWRITE_JPEG_QUALITY, 90]
        )
        if not ok:
            raise MonodistError("cannot encode the event thumbnail", path=path)
        self._make_folder()
        _write_bytes(path, data.tobytes())

    def _write_timeline(self, timeline: Timeline) -> None:
        figure = _pyplot_free_figure()
        if figure is None:
            if not self._no_plots_said:
                _log.warning(
                    "event timelines need matplotlib, which is not installed: "
                    "pip install 'monodist[plots]' (the events and thumbnails are written)"
                )
                self._no_plots_said = True
            return
        png = _timeline_png(figure, timeline, self._source_name, self.warning)
        self._make_folder()
        _write_bytes(self.folder / f"{self._stem}_timeline.png", png)

    # -- files -----------------------------------------------------------------------------

    def _make_folder(self) -> None:
        if not self._folder_made:
            with writing(self.folder):
                self.folder.mkdir(parents=True, exist_ok=True)
            self._folder_made = True

    def _open_csv(self) -> None:
        with writing(self.path):
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w", newline="", encoding="utf-8")
            csv.writer(self._file).writerow(EVENT_COLUMNS)

    def _write_row(self, row: list[str]) -> None:
        if self._file is None:
            self._open_csv()
        text = io.StringIO()
        csv.writer(text).writerow(row)
        with writing(self.path):
            self._file.write(text.getvalue())  # type: ignore[union-attr]
            self._file.flush()  # type: ignore[union-attr]
        self.events += 1


# ----------------------------------------------------------------------------------------------
# The index of a batch run


def read_events(path: Path) -> list[dict[str, str]]:
    """The rows of an events.csv (a MonodistError if it is not one)."""
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise MonodistError(f"cannot read the events ({e})", path=path) from None
    if tuple(reader.fieldnames or ()) != EVENT_COLUMNS:
        raise MonodistError("not an events.csv (its header differs)", path=path)
    return rows


def write_index(path: Path, parts: Iterable[tuple[str, Path]]) -> int:
    """A batch run's OUT/events.csv: the rows of each input's events.csv, in the order given.

    parts: (the input's output folder relative to OUT, as `printable` text; its events.csv).
    Thumbnail paths are made relative to OUT. An input's file that cannot be read is left out
    with a warning (the index is rebuilt whole by every run, --resume included). Written under
    a temporary name and renamed. Returns the number of rows.
    """
    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(EVENT_COLUMNS)
    n = 0
    for prefix, events_csv in parts:
        try:
            rows = read_events(events_csv)
        except MonodistError as e:
            _log.warning("%s; its events are left out of the index", e)
            continue
        for row in rows:
            if prefix and row["thumbnail"]:
                row["thumbnail"] = f"{prefix}/{row['thumbnail']}"
            writer.writerow([row[c] for c in EVENT_COLUMNS])
            n += 1
    tmp = path.with_name(path.name + ".partial")
    with writing(path):
        try:
            tmp.write_text(text.getvalue(), encoding="utf-8", newline="")
            os.replace(tmp, path)
        except OSError:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
    return n
