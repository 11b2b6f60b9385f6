"""The detect loop end to end, on the KITTI fixture frame, with a fake ONNX model whose boxes are
known: image, folder and video sources, bad sources among good ones, bad calibration, Ctrl-C."""

from __future__ import annotations

import csv
import shutil
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from monodist.camera import CalibrationSource
from monodist.detector import OnnxDetector
from monodist.distance import KITTI_HEIGHTS, get_method
from monodist.errors import MonodistError
from monodist.io.sinks import CSV_HEADER, CsvSink, FrameSink
from monodist.metadata import ModelMetadata
from monodist.pipeline import run, unique_stem
from monodist.preprocess import letterbox

DATA = Path(__file__).parent / "data" / "kitti"
KITTI_PNG = DATA / "image_2" / "000001.png"
KITTI_CALIB = DATA / "calib" / "000001.txt"
KITTI_FY = 721.5377  # P2[1, 1] of calib/000001.txt

FAKE_NAMES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
# The fake model's rows: (cx, cy, w, h) as fractions of the network input's width / height,
# objectness, then one-hot class scores. The third row's objectness is below --conf 0.25.
FAKE_ROWS = np.array(
    [
        [0.50, 0.50, 0.25, 0.50, 0.9, 1, 0, 0, 0, 0],
        [0.20, 0.60, 0.10, 0.20, 0.8, 0, 1, 0, 0, 0],
        [0.80, 0.50, 0.10, 0.10, 0.1, 0, 0, 1, 0, 0],
    ],
    np.float32,
)


def write_fake_model(path: Path, rows: np.ndarray = FAKE_ROWS) -> Path:
    """A tiny ONNX with the monodist contract: `images` (B, 3, H, W) -> `output` (B, N, 10).

    The output ignores the pixels: `rows` (FAKE_ROWS) scaled by the input size, so every frame
    gets the same boxes (in input proportions) and the CSV contents are known in advance.
    """
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    n, width = rows.shape
    consts = {
        "idx_whwh": np.array([3, 2, 3, 2], np.int64),  # (W, H, W, H) from the input shape
        "ones": np.ones(width - 4, np.float32),
        "rows": rows,
        "axis0": np.array([0], np.int64),
        "idx_b": np.array([0], np.int64),
        "n_width": np.array([n, width], np.int64),
    }
    nodes = [
        helper.make_node("Shape", ["images"], ["shape"]),
        helper.make_node("Gather", ["shape", "idx_whwh"], ["whwh_i"]),
        helper.make_node("Cast", ["whwh_i"], ["whwh"], to=TensorProto.FLOAT),
        helper.make_node("Concat", ["whwh", "ones"], ["scale"], axis=0),  # (width,)
        helper.make_node("Mul", ["rows", "scale"], ["scaled"]),  # (n, width)
        helper.make_node("Unsqueeze", ["scaled", "axis0"], ["scaled3"]),  # (1, n, width)
        helper.make_node("Gather", ["shape", "idx_b"], ["batch"]),
        helper.make_node("Concat", ["batch", "n_width"], ["target"], axis=0),
        helper.make_node("Expand", ["scaled3", "target"], ["output"]),  # (B, n, width)
    ]
    graph = helper.make_graph(
        nodes,
        "fake_monodist",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, ["B", 3, "H", "W"])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, ["B", n, width])],
        [numpy_helper.from_array(v, k) for k, v in consts.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    helper.set_model_props(model, ModelMetadata(names=FAKE_NAMES, arch="fake").to_props())
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def fake_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fake_model(tmp_path_factory.mktemp("model") / "fake.onnx")


@pytest.fixture(scope="module")
def detector(fake_model: Path) -> OnnxDetector:
    return OnnxDetector(fake_model, threads=1)


@pytest.fixture()
def kitti_calib() -> CalibrationSource:
    return CalibrationSource.from_options(KITTI_CALIB)


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def sinks(out: Path) -> list:
    return [CsvSink(out / "detections.csv"), FrameSink(out / "frames")]


def small_frame() -> np.ndarray:
    return cv2.resize(cv2.imread(str(KITTI_PNG)), (310, 94), interpolation=cv2.INTER_AREA)


def write_video(path: Path, n: int, fps: float = 10.0) -> Path:
    fourcc = cv2.VideoWriter_fourcc(*("MJPG" if path.suffix == ".avi" else "mp4v"))
    frame = small_frame()
    writer = cv2.VideoWriter(str(path), fourcc, fps, (frame.shape[1], frame.shape[0]))
    for i in range(n):
        writer.write(np.roll(frame, 4 * i, axis=1))
    writer.release()
    return path


def test_single_kitti_frame(
    tmp_path: Path, detector: OnnxDetector, kitti_calib: CalibrationSource
) -> None:
    out = tmp_path / "run"
    summary = run([KITTI_PNG], detector, kitti_calib, get_method("pinhole"), sinks(out))
    assert (summary.frames, summary.boxes, summary.exit_code) == (1, 2, 0)
    assert not summary.failed and not summary.cut_short and not summary.interrupted
    csv_path = out / "detections.csv"
    assert csv_path.read_text().splitlines()[0] == ",".join(CSV_HEADER)
    rows = read_rows(csv_path)
    assert [r["class"] for r in rows] == ["Car", "Van"]  # the 0.1-objectness row is dropped
    car = rows[0]
    assert (car["source"], car["frame"], car["time_s"]) == (str(KITTI_PNG), "0", "0.000")
    assert (car["score"], car["method"], car["truncated"]) == ("0.9000", "pinhole", "0")
    # The boxes are the fake rows mapped back through the letterbox (736x224 input).
    _, box = letterbox(cv2.imread(str(KITTI_PNG)), 640, 32)
    assert box.input_hw == (224, 736)
    cx, cy, w, h = (FAKE_ROWS[:2, :4] * [736, 224, 736, 224]).T
    expected = box.to_frame(np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1))
    got = [[float(r[k]) for k in ("x1", "y1", "x2", "y2")] for r in rows]
    np.testing.assert_allclose(got, expected, atol=0.051)
    y1, y2 = got[0][1], got[0][3]
    # Distance wiring: the pinhole depth from this calib's fy and the Car height prior.
    expected_depth = KITTI_FY * KITTI_HEIGHTS["Car"].mean_m / (y2 - y1)
    assert float(car["depth_m"]) == pytest.approx(expected_depth, abs=0.02)
    assert float(car["distance_m"]) >= float(car["depth_m"])
    assert (out / "frames" / "000001" / "000000.jpg").is_file()
    assert "1 frame, 2 boxes" in summary.line()


def test_folder_sequence(
    tmp_path: Path, detector: OnnxDetector, kitti_calib: CalibrationSource
) -> None:
    folder = tmp_path / "seq"
    folder.mkdir()
    for i in range(4):
        cv2.imwrite(str(folder / f"{i:06d}.png"), small_frame())
    out = tmp_path / "run"
    summary = run(
        [folder], detector, kitti_calib, get_method("pinhole"), sinks(out), fps=4.0, vid_stride=2
    )
    assert (summary.frames, summary.boxes) == (2, 4)
    rows = read_rows(out / "detections.csv")
    assert [(r["frame"], r["time_s"]) for r in rows] == [("0", "0.000")] * 2 + [("2", "0.500")] * 2
    frames = sorted(p.name for p in (out / "frames" / "seq").iterdir())
    assert frames == ["000000.jpg", "000002.jpg"]


def test_video(tmp_path: Path, detector: OnnxDetector, kitti_calib: CalibrationSource) -> None:
    video = write_video(tmp_path / "drive.mp4", 9, fps=10.0)
    out = tmp_path / "run"
    summary = run([video], detector, kitti_calib, get_method("pinhole"), sinks(out), vid_stride=4)
    assert (summary.frames, summary.boxes, summary.exit_code) == (3, 6, 0)
    rows = read_rows(out / "detections.csv")
    for row in rows:
        assert float(row["time_s"]) == pytest.approx(int(row["frame"]) / 10.0)
    assert sorted({r["frame"] for r in rows}) == ["0", "4", "8"]
    assert sorted(p.name for p in (out / "frames" / "drive").iterdir()) == [
        "000000.jpg",
        "000004.jpg",
        "000008.jpg",
    ]


def test_truncated_video_is_kept_and_reported(
    tmp_path: Path, detector: OnnxDetector, kitti_calib: CalibrationSource
) -> None:
    data = write_video(tmp_path / "full.avi", 20).read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    summary = run([cut], detector, kitti_calib, get_method("pinhole"), sinks(tmp_path / "run"))
    assert 0 < summary.frames < 20
    assert summary.exit_code == 0
    assert [s.name for s in summary.cut_short] == [str(cut)]
    assert f"1 cut short: {cut} (decoded {summary.frames} of 20 frames)" in summary.line()
    assert len(read_rows(tmp_path / "run" / "detections.csv")) == 2 * summary.frames


def test_one_bad_source_among_good_ones(
    tmp_path: Path, detector: OnnxDetector, kitti_calib: CalibrationSource
) -> None:
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png at all")
    specs = [KITTI_PNG, tmp_path / "missing.png", bad, KITTI_PNG]
    out = tmp_path / "run"
    summary = run(specs, detector, kitti_calib, get_method("pinhole"), sinks(out))
    assert summary.frames == 2 and summary.exit_code == 1
    assert [s.name for s in summary.failed] == [str(tmp_path / "missing.png"), str(bad)]
    assert "broken.png" in summary.failed[1].error
    assert "2 failed" in summary.line()
    # Two sources with the same stem do not overwrite each other's frames.
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["000001", "000001_2"]


def test_every_source_bad_exits_2(tmp_path: Path, detector, kitti_calib) -> None:
    summary = run([tmp_path / "nope.png"], detector, kitti_calib, get_method("pinhole"), [])
    assert summary.frames == 0 and summary.exit_code == 2


def test_bad_calibration_writes_nothing(tmp_path: Path, detector: OnnxDetector) -> None:
    calib_dir = tmp_path / "calib"  # a calib folder without 000001.txt
    calib_dir.mkdir()
    calibration = CalibrationSource.from_options(calib_dir)
    out = tmp_path / "run"
    with pytest.raises(MonodistError, match="000001"):
        run([KITTI_PNG], detector, calibration, get_method("pinhole"), sinks(out))
    assert not out.exists()


def test_calibration_missing_for_a_later_frame_fails_that_source(
    tmp_path: Path, detector: OnnxDetector
) -> None:
    calib_dir = tmp_path / "calib"
    calib_dir.mkdir()
    shutil.copy(KITTI_CALIB, calib_dir / "000000.txt")
    folder = tmp_path / "seq"
    folder.mkdir()
    for i in range(2):
        shutil.copy(KITTI_PNG, folder / f"{i:06d}.png")
    calibration = CalibrationSource.from_options(calib_dir)
    summary = run([folder], detector, calibration, get_method("pinhole"), sinks(tmp_path / "r"))
    assert summary.frames == 1 and summary.exit_code == 1
    assert "000001.txt" in summary.failed[0].error
    # with two frames in the model at once, the frames before the failing one are kept too
    shutil.copy(KITTI_CALIB, calib_dir / "000001.txt")
    shutil.copy(KITTI_PNG, folder / "000002.png")
    out = tmp_path / "two"
    calibration = CalibrationSource.from_options(calib_dir)
    summary = run([folder], detector, calibration, get_method("pinhole"), sinks(out), streams=2)
    assert summary.frames == 2 and "000002.txt" in summary.failed[0].error
    assert sorted({r["frame"] for r in read_rows(out / "detections.csv")}) == ["0", "1"]


def test_ctrl_c_keeps_finished_frames(
    tmp_path: Path, detector: OnnxDetector, kitti_calib: CalibrationSource
) -> None:
    calls = 0

    def interrupted_on_third(frame: np.ndarray):
        nonlocal calls
        calls += 1
        if calls == 3:
            raise KeyboardInterrupt
        return detector(frame)

    video = write_video(tmp_path / "long.mp4", 10)
    out = tmp_path / "run"
    summary = run([video], interrupted_on_third, kitti_calib, get_method("pinhole"), sinks(out))
    assert summary.interrupted and summary.exit_code == 130
    assert summary.frames == 2
    rows = read_rows(out / "detections.csv")
    assert sorted({r["frame"] for r in rows}) == ["0", "1"]
    assert summary.line().startswith("interrupted: 2 frames")
    # the video was read ahead by a thread (monodist.io.prefetch): it stopped with the run
    assert not any(t.name == "monodist-prefetch" for t in threading.enumerate())


def test_unusual_images_are_processed(tmp_path: Path, detector: OnnxDetector) -> None:
    bgr = small_frame()
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    images = {
        "grey.png": grey,
        "rgba.png": cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA),
        "deep.png": bgr.astype(np.uint16) * 257,
        "dot.png": np.full((2, 2, 3), 99, np.uint8),  # a 1x1 frame has no focal length >= 1 px
    }
    for name, image in images.items():
        cv2.imwrite(str(tmp_path / name), image)
    specs = [tmp_path / name for name in images]
    # intrinsics that scale with each frame (KITTI's would put a 1x1 frame's centre 600 px off)
    calib = CalibrationSource.from_options(hfov=60.0)
    summary = run(specs, detector, calib, get_method("pinhole"), sinks(tmp_path / "run"))
    assert summary.exit_code == 0 and summary.frames == 4
    rows = read_rows(tmp_path / "run" / "detections.csv")
    assert {Path(r["source"]).name for r in rows} == set(images)
    dot = [r for r in rows if r["source"].endswith("dot.png")]
    assert all(0 <= float(r["x1"]) <= float(r["x2"]) <= 2 for r in dot)


def test_unique_stem() -> None:
    used: set[str] = set()
    assert [unique_stem(s, used) for s in ["a", "a", "b", "a", "a_2"]] == [
        "a",
        "a_2",
        "b",
        "a_3",
        "a_2_2",
    ]


def test_distorted_frames_undistort_at_network_size_unless_a_sink_draws(
    tmp_path: Path, detector: OnnxDetector
) -> None:
    """Without drawing sinks, a frame with lens distortion is undistorted straight to the size
    the detector shrinks it to; the boxes still come out in the whole frame's pixels, the same
    as when the whole frame is undistorted for drawing."""
    calib = CalibrationSource.from_options(
        Path(__file__).parent / "data" / "calib" / "udacity_highway_1280x720.intrinsics.json"
    )
    image = tmp_path / "dashcam.png"
    cv2.imwrite(str(image), cv2.resize(cv2.imread(str(KITTI_PNG)), (1280, 720)))
    seen: list[tuple[int, ...]] = []

    class Recording:
        fitted_size = detector.fitted_size

        def __call__(self, frame: np.ndarray):
            seen.append(frame.shape)
            return detector(frame)

    fast, drawn = tmp_path / "fast", tmp_path / "drawn"
    run([image], Recording(), calib, get_method("pinhole"), [CsvSink(fast / "d.csv")])
    drawing = [*sinks(drawn), CsvSink(drawn / "d.csv")]
    run([image], Recording(), calib, get_method("pinhole"), drawing)
    assert seen == [(378, 672, 3), (720, 1280, 3)]  # 1280x720 shrinks to 672x378
    a, b = read_rows(fast / "d.csv"), read_rows(drawn / "d.csv")
    assert len(a) == len(b) == 2
    for ra, rb in zip(a, b, strict=True):
        for k in ("x1", "y1", "x2", "y2"):
            assert float(ra[k]) == pytest.approx(float(rb[k]), abs=0.2)
        assert float(ra["distance_m"]) == pytest.approx(float(rb["distance_m"]), rel=1e-3)


class ThreadRecording(OnnxDetector):
    """The fake detector, noting which thread letterboxes and which runs the model."""

    def __init__(self, model: Path, *, interrupt_at: int = 0) -> None:
        super().__init__(model, threads=1)
        self.threads: dict[str, set[str]] = {"preprocess": set(), "model": set()}
        self.interrupt_at, self.runs = interrupt_at, 0

    def preprocess(self, frame_bgr: np.ndarray):
        self.threads["preprocess"].add(threading.current_thread().name)
        return super().preprocess(frame_bgr)

    def detect_tensor(self, tensor: np.ndarray, box):
        self.threads["model"].add(threading.current_thread().name)
        self.runs += 1
        if self.runs == self.interrupt_at:
            raise KeyboardInterrupt
        return super().detect_tensor(tensor, box)


class ThreadSink(CsvSink):
    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.threads: set[str] = set()

    def write(self, result) -> None:
        self.threads.add(threading.current_thread().name)
        super().write(result)


def test_three_threads_write_what_one_thread_writes(tmp_path: Path, fake_model: Path) -> None:
    """The reader letterboxes the next frame, the loop's thread runs the model, the finisher
    does distance, tracking and the sinks: the CSV is byte for byte the one-thread loop's."""
    from monodist.track.stage import TrackingOptions

    video = write_video(tmp_path / "drive.mp4", 12)
    calib = CalibrationSource.from_options(KITTI_CALIB)
    texts = []
    for overlap in (True, False):
        detector = ThreadRecording(fake_model)
        sink = ThreadSink(tmp_path / f"overlap_{overlap}.csv")
        summary = run(
            [video], detector, calib, get_method("fused"), [sink], progress=False,
            tracking=TrackingOptions(), overlap=overlap,
        )  # fmt: skip
        assert (summary.frames, summary.boxes) == (12, 24)
        assert detector.threads == {"preprocess": {"monodist-prefetch"}, "model": {"MainThread"}}
        assert sink.threads == {"monodist-finish" if overlap else "MainThread"}
        texts.append(sink.path.read_text())
    assert texts[0] == texts[1]
    assert {r["track_id"] for r in read_rows(tmp_path / "overlap_True.csv")[4:]} == {"1", "2"}
    assert not any(t.name == "monodist-finish" for t in threading.enumerate())


def test_two_frames_in_the_model_write_what_one_writes(tmp_path: Path, fake_model: Path) -> None:
    """streams=2: two threads run the model on consecutive frames; the results still reach
    distance, tracking and the sinks in frame order, so the CSV is byte for byte the same."""
    from monodist.track.stage import TrackingOptions

    video = write_video(tmp_path / "drive.mp4", 12)
    calib = CalibrationSource.from_options(KITTI_CALIB)
    texts, model_threads = [], []
    for streams in (1, 2):
        detector = ThreadRecording(fake_model)
        sink = CsvSink(tmp_path / f"streams_{streams}.csv")
        summary = run(
            [video], detector, calib, get_method("fused"), [sink], progress=False,
            tracking=TrackingOptions(), streams=streams,
        )  # fmt: skip
        assert (summary.frames, summary.boxes) == (12, 24)
        texts.append(sink.path.read_text())
        model_threads.append(detector.threads["model"])
    assert texts[0] == texts[1]
    assert model_threads[0] == {"MainThread"}
    # the model's pool threads (2 at most; 1 when each run ends before the next is handed in)
    assert 1 <= len(model_threads[1]) <= 2
    assert all(name.startswith("monodist-model") for name in model_threads[1])
    assert not any(t.name.startswith("monodist-") for t in threading.enumerate())


@pytest.mark.parametrize("streams", [1, 2])
def test_ctrl_c_with_frames_in_the_finisher_keeps_them(
    tmp_path: Path, fake_model: Path, kitti_calib: CalibrationSource, streams: int
) -> None:
    """Frames the model finished before a Ctrl-C reach the sinks, though the finisher had not
    written them yet; its thread ends with the run. The fourth model run is interrupted: that
    of frame 3 (with two frames at once, rarely frame 2's, the two runs starting in either
    order), and every frame before it is kept."""
    detector = ThreadRecording(fake_model, interrupt_at=4)
    video = write_video(tmp_path / "long.mp4", 10)
    out = tmp_path / "run"
    summary = run(
        [video], detector, kitti_calib, get_method("pinhole"), sinks(out), streams=streams
    )
    written = {int(r["frame"]) for r in read_rows(out / "detections.csv")}
    assert summary.interrupted and summary.frames in ({3} if streams == 1 else {2, 3})
    assert written == set(range(summary.frames))
    assert len(list((out / "frames" / "long").iterdir())) == summary.frames
    assert not any(t.name.startswith("monodist-") for t in threading.enumerate())


def test_a_sink_failing_in_the_finisher_stops_the_run_at_that_frame(
    tmp_path: Path, fake_model: Path, kitti_calib: CalibrationSource
) -> None:
    """Disk full in the finisher's thread: the run stops with the error, and no sink gets a
    frame past the failing one, though the model had finished more frames by then."""
    from monodist.errors import OutputError
    from monodist.io.sinks import Sink

    class FullOnThird(Sink):
        n = 0

        def write(self, result) -> None:
            self.n += 1
            if self.n == 3:
                time.sleep(0.5)  # the loop queues the next frames meanwhile
                raise OutputError("disk full", path=tmp_path / "x")

    csv_sink = CsvSink(tmp_path / "d.csv")
    video = write_video(tmp_path / "long.mp4", 12)
    with pytest.raises(OutputError, match="disk full"):
        run([video], ThreadRecording(fake_model), kitti_calib, get_method("pinhole"),
            [FullOnThird(), csv_sink], progress=False)  # fmt: skip
    assert sorted({r["frame"] for r in read_rows(tmp_path / "d.csv")}) == ["0", "1"]
    assert not any(t.name.startswith("monodist-") for t in threading.enumerate())
