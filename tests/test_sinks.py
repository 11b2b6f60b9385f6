"""Output sinks (CSV, annotated frames, H.264 video) and the box annotator."""

from __future__ import annotations

import csv
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from monodist.annotate import UNKNOWN_COLOR, BoxAnnotator, box_label, distance_color
from monodist.detections import Detections
from monodist.errors import MonodistError, OutputError
from monodist.io.sinks import (
    CSV_COLUMNS,
    CSV_HEADER,
    Column,
    CsvSink,
    FrameResult,
    FrameSink,
    VideoSink,
    import_av,
)
from monodist.io.sources import Frame, ImageSequenceSource, ImageSource
from monodist.io.writer import BackgroundWriter

HEADER = (
    "source,frame,time_s,class,score,x1,y1,x2,y2,distance_m,depth_m,lateral_m,method,truncated,"
    "track_id,depth_smooth_m,closing_speed_mps,ttc_s,in_path,warning,image,"
    "depth_lo_m,depth_hi_m,distance_lo_m,distance_hi_m,depth_smooth_lo_m,depth_smooth_hi_m,"
    "closing_speed_std_mps,ttc_lo_s,warning_uncertain"
)
NAMES = ("Car", "Van")


def detections(n: int = 2) -> Detections:
    dets = Detections(
        xyxy=np.array([[10.04, 20.06, 110.54, 80.0], [0.0, 5.0, 30.0, 45.0]][:n], np.float32),
        score=np.array([0.87654, 0.5][:n]),
        class_id=np.array([0, 1][:n]),
        names=NAMES,
    )
    return dets.with_fields(
        distance_m=np.array([12.345, np.nan][:n]),
        depth_m=np.array([12.0, np.nan][:n]),
        lateral_m=np.array([-2.004, np.nan][:n]),
        depth_lo_m=np.array([10.0, np.nan][:n]),
        depth_hi_m=np.array([np.inf, np.nan][:n]),
        truncated=np.array([False, True][:n]),
        method="pinhole",
    )


def result(source, index: int, dets: Detections, image: np.ndarray | None = None) -> FrameResult:
    image = np.zeros((60, 121, 3), np.uint8) if image is None else image
    frame = Frame(image, index, index / source.fps, None)
    return FrameResult(source, source.stem, frame, dets, annotated=image)


def sequence(name: str = "seq", fps: float = 10.0) -> ImageSequenceSource:
    return ImageSequenceSource([Path(f"{name}/{i}.png") for i in range(5)], name, name, fps=fps)


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------------------------
# CSV


TRACK_FIELDS = ("track_id", "depth_smooth_m", "closing_speed_mps", "ttc_s", "in_path", "warning")
TRACK_INTERVAL_FIELDS = (
    "depth_smooth_lo_m",
    "depth_smooth_hi_m",
    "closing_speed_std_mps",
    "ttc_lo_s",
    "warning_uncertain",
)


def test_csv_header_and_rows(tmp_path: Path) -> None:
    assert ",".join(CSV_HEADER) == HEADER
    path = tmp_path / "out" / "detections.csv"
    source = sequence()
    with CsvSink(path) as sink:
        sink.write(result(source, 0, detections()))
        sink.write(result(source, 3, Detections.empty(NAMES)))  # a frame without boxes
        sink.write(result(source, 4, detections(1)))
    lines = path.read_text().splitlines()
    assert lines[0] == HEADER
    assert len(lines) == 1 + 3  # one row per box
    rows = read_rows(path)
    assert rows[0] == {
        "source": "seq",
        "frame": "0",
        "time_s": "0.000",
        "class": "Car",
        "score": "0.8765",
        "x1": "10.0",
        "y1": "20.1",
        "x2": "110.5",
        "y2": "80.0",
        "distance_m": "12.35",
        "depth_m": "12.00",
        "lateral_m": "-2.00",
        "method": "pinhole",
        "truncated": "0",
        **dict.fromkeys(TRACK_FIELDS, ""),  # no tracking in this run: empty, not made up
        "image": "",  # a frame without a file (as from a video)
        # the interval: distance's ends in the ratio of depth's; an unbounded end is "inf"
        "depth_lo_m": "10.00",
        "depth_hi_m": "inf",
        "distance_lo_m": "10.29",
        "distance_hi_m": "inf",
        **dict.fromkeys(TRACK_INTERVAL_FIELDS, ""),
    }
    # NaN distances are empty fields; truncated is 0/1.
    assert (rows[1]["class"], rows[1]["distance_m"], rows[1]["depth_m"]) == ("Van", "", "")
    assert rows[1]["truncated"] == "1"
    assert (rows[2]["frame"], rows[2]["time_s"]) == ("4", "0.400")
    assert sink.rows == 3 and sink.frames == 3 and sink.outputs() == [path]


def test_csv_rows_are_flushed_per_frame(tmp_path: Path) -> None:
    path = tmp_path / "detections.csv"
    source = sequence()
    with CsvSink(path) as sink:
        assert not path.exists()  # created lazily: a run that fails early writes nothing
        sink.write(result(source, 0, detections()))
        assert len(path.read_text().splitlines()) == 3  # readable while the run goes on
        sink.write(result(source, 1, detections()))
        assert len(path.read_text().splitlines()) == 5


def test_csv_extra_columns_append(tmp_path: Path) -> None:
    path = tmp_path / "detections.csv"
    # a column gives the fields of all boxes of the frame at once
    track = Column("track_id", lambda r: [str(v) for v in r.detections.data["track_id"].tolist()])
    with CsvSink(path, columns=(*CSV_COLUMNS, track)) as sink:
        sink.write(result(sequence(), 0, detections().with_data(track_id=np.array([7, 9]))))
    lines = path.read_text().splitlines()
    assert lines[0] == HEADER + ",track_id"
    assert [line.rsplit(",", 1)[1] for line in lines[1:]] == ["7", "9"]


def test_csv_replaces_an_old_file(tmp_path: Path) -> None:
    path = tmp_path / "detections.csv"
    path.write_text("old,stuff\n1,2\n")
    with CsvSink(path) as sink:
        sink.write(result(sequence(), 0, detections(1)))
    assert path.read_text().splitlines()[0] == HEADER
    assert len(path.read_text().splitlines()) == 2


# ---------------------------------------------------------------------------------------------
# Frames


def test_frame_sink_names_files_by_frame_number(tmp_path: Path) -> None:
    sink = FrameSink(tmp_path / "frames")
    first, second = sequence("a"), sequence("b")
    with sink:
        sink.begin_source(first, "a")
        sink.write(result(first, 0, detections()))
        sink.write(result(first, 12, detections()))
        sink.end_source()
        sink.begin_source(second, "a_2")  # the pipeline's unique stem for a second "a"
        sink.write(result(second, 3, detections()))
        sink.end_source()
    files = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.jpg"))
    assert files == ["frames/a/000000.jpg", "frames/a/000012.jpg", "frames/a_2/000003.jpg"]
    assert sink.outputs() == [tmp_path / "frames"]


def test_frame_sink_write_error_in_the_background_stops_the_run(tmp_path: Path) -> None:
    """Frames are written by a thread: a frame that cannot be written raises OutputError at
    the next frame (or at the end of the source), and the frames before it are on disk."""
    source = sequence("a")
    (tmp_path / "frames" / "a" / "000001.jpg").mkdir(parents=True)  # a folder in the way
    sink = FrameSink(tmp_path / "frames")
    with pytest.raises(OutputError, match=r"000001\.jpg: cannot write annotated frame"), sink:
        sink.begin_source(source, "a")
        sink.write(result(source, 0, detections()))
        sink.write(result(source, 1, detections()))
        sink.end_source()
    assert (tmp_path / "frames" / "a" / "000000.jpg").is_file()


def test_background_writer_keeps_order_and_hands_errors_over() -> None:
    done: list[int] = []
    writer = BackgroundWriter(depth=2)
    for i in range(20):
        writer.submit(lambda i=i: done.append(i))
    writer.drain()
    assert done == list(range(20))

    def fail() -> None:
        raise OutputError("disk full")

    writer.submit(fail)
    writer.submit(lambda: done.append(20))  # jobs after the failing one still run
    with pytest.raises(OutputError, match="disk full"):
        writer.drain()
    writer.drain()  # the error is raised once
    writer.close()
    writer.close()  # idempotent
    assert done[-1] == 20


def test_ctrl_c_while_the_writer_closes_waits_for_its_jobs(monkeypatch: pytest.MonkeyPatch) -> None:
    # a daemon thread still encoding when the interpreter exits aborts the process
    done: list[int] = []
    writer = BackgroundWriter(depth=2)
    for i in range(4):  # the queue fills: close() must wait for room for its end marker
        writer.submit(lambda i=i: (time.sleep(0.05), done.append(i)))
    thread = writer._thread
    join = threading.Thread.join
    calls: list[float | None] = []

    def interrupted_once(self: threading.Thread, timeout: float | None = None) -> None:
        calls.append(timeout)
        if len(calls) == 1:
            raise KeyboardInterrupt
        join(self, timeout)

    monkeypatch.setattr(threading.Thread, "join", interrupted_once)
    with pytest.raises(KeyboardInterrupt):
        writer.close()
    monkeypatch.undo()
    assert thread is not None and not thread.is_alive()
    assert done == [0, 1, 2, 3] and len(calls) > 1


def test_the_writer_thread_survives_a_lost_wakeup() -> None:
    # What a Ctrl-C inside put()'s Condition.notify() leaves behind: a stale, locked waiter at the
    # head of the list, which the next notify() releases instead of the sleeping thread's own.
    done = threading.Event()
    writer = BackgroundWriter()
    writer.submit(lambda: None)
    writer.drain()  # the thread now waits for work
    stale = threading.Lock()
    stale.acquire()
    with writer._queue.mutex:
        writer._queue.not_empty._waiters.appendleft(stale)  # type: ignore[attr-defined]
    writer.submit(done.set)
    assert done.wait(2.0), "the job never ran: the writer thread slept through it"
    writer.close()


# ---------------------------------------------------------------------------------------------
# Video


def test_video_sink_writes_h264_that_browsers_play(tmp_path: Path) -> None:
    av = pytest.importorskip("av")
    source = sequence("clip", fps=10.0)
    rng = np.random.default_rng(0)
    with VideoSink(tmp_path) as sink:
        sink.begin_source(source, "clip")
        for i in range(6):
            image = rng.integers(0, 256, (61, 121, 3), dtype=np.uint8)  # odd sides
            if i == 5:
                image = image[:50, :100]  # another size: resized to the first
            sink.write(result(source, i, Detections.empty(NAMES), image))
        sink.end_source()
    path = tmp_path / "clip.mp4"
    assert sink.outputs() == [path]
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        assert stream.codec_context.pix_fmt == "yuv420p"
        assert (stream.codec_context.width, stream.codec_context.height) == (122, 62)
        assert float(stream.average_rate) == pytest.approx(10.0)
        assert sum(1 for _ in container.decode(stream)) == 6
    # +faststart: the index (moov) comes before the media data (mdat).
    data = path.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")


def test_video_sink_encodes_in_the_background_and_hands_errors_over(tmp_path: Path) -> None:
    pytest.importorskip("av")
    source = sequence("clip", fps=10.0)
    loop = threading.current_thread()
    threads: set[threading.Thread] = set()
    sink = VideoSink(tmp_path)
    encode = sink._encode
    sink._encode = lambda image: (threads.add(threading.current_thread()), encode(image))  # type: ignore[method-assign]
    with sink:
        sink.begin_source(source, "clip")
        for i in range(3):
            sink.write(result(source, i, detections()))
        sink.end_source()  # waits for the file
        assert (tmp_path / "clip.mp4").stat().st_size > 0
    assert threads and loop not in threads

    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the video folder should be")
    sink = VideoSink(blocked)
    with pytest.raises(OutputError, match="cannot write video"), sink:
        sink.begin_source(source, "clip")
        sink.write(result(source, 0, detections()))  # queued: the error comes one frame later
        sink.write(result(source, 1, detections()))
        sink.end_source()


def test_video_sink_skips_single_images(tmp_path: Path) -> None:
    pytest.importorskip("av")
    source = ImageSource(Path("x.png"), "x.png", fps=10.0)
    with VideoSink(tmp_path) as sink:
        sink.begin_source(source, "x")
        sink.write(result(source, 0, detections()))
        sink.end_source()
    assert not list(tmp_path.iterdir())


def test_video_sink_without_pyav_fails_loudly(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "av", None)  # makes `import av` raise ImportError
    with pytest.raises(MonodistError, match="pip install av"):
        import_av()
    with pytest.raises(MonodistError, match="PyAV"):
        VideoSink(Path("unused"))


# ---------------------------------------------------------------------------------------------
# Annotation


def test_distance_colours() -> None:
    assert distance_color(2.0) == (0, 0, 255)  # near: red (BGR)
    assert distance_color(80.0) == (0, 255, 0)  # far: green
    b, g, r = distance_color(15.8)  # the log-middle of 5..50 m: yellow
    assert b == 0 and g > 200 and r > 200
    assert distance_color(float("nan")) == UNKNOWN_COLOR


def test_labels() -> None:
    assert box_label("car", 0.8712, 12.34) == "car 0.87 12.3 m"
    assert box_label("car", 0.8712, float("nan")) == "car 0.87"
    assert box_label("car", 0.5, 3.0, track_id=4) == "#4 car 0.50 3.0 m"


def test_annotate_draws_on_a_copy() -> None:
    frame = np.full((120, 200, 3), 40, np.uint8)
    dets = detections()
    out = BoxAnnotator().annotate(frame, dets)
    assert out is not frame and out.shape == frame.shape and out.dtype == np.uint8
    assert (frame == 40).all()  # input untouched
    assert (out != 40).any()
    # The near box's left edge is drawn in its distance colour; the unknown one in grey.
    near = tuple(int(v) for v in out[60, 10])
    assert near == distance_color(12.345)
    assert tuple(int(v) for v in out[30, 0]) == UNKNOWN_COLOR


def test_annotate_tiny_and_empty_frames() -> None:
    annotator = BoxAnnotator()
    tiny = np.zeros((1, 1, 3), np.uint8)
    box = Detections(np.array([[0, 0, 1, 1]]), np.array([0.9]), np.array([0]), NAMES)
    assert annotator.annotate(tiny, box).shape == (1, 1, 3)
    frame = np.zeros((50, 50, 3), np.uint8)
    np.testing.assert_array_equal(annotator.annotate(frame, Detections.empty(NAMES)), frame)


def test_csv_track_columns(tmp_path: Path) -> None:
    path = tmp_path / "detections.csv"
    dets = detections().with_data(
        track_id=np.array([3, -1]),
        depth_smooth_m=np.array([11.876, np.nan]),
        closing_speed_mps=np.array([2.5, np.nan]),
        ttc_s=np.array([4.75, np.nan]),
        in_path=np.array([True, False]),
        warning=np.array([1, 0]),
    )
    with CsvSink(path) as sink:
        sink.write(result(sequence(), 0, dets))
    rows = read_rows(path)
    assert [rows[0][k] for k in TRACK_FIELDS] == ["3", "11.88", "2.50", "4.75", "1", "caution"]
    assert [rows[1][k] for k in TRACK_FIELDS] == ["", "", "", "", "0", "none"]


def test_csv_image_column_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "detections.csv"
    source = sequence()
    frame = Frame(np.zeros((60, 121, 3), np.uint8), 8, 0.8, Path("seq/000008.png"))
    with CsvSink(path) as sink:
        sink.write(FrameResult(source, source.stem, frame, detections(1)))
    assert read_rows(path)[0]["image"] == "000008.png"
