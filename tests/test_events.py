"""The event index (monodist.io.events): episodes from a simulated approach through the real
tracker and warning stage, the gap that closes an episode, thumbnails and timelines, a run
without matplotlib, write failures, and `detect` / `batch` writing events.csv."""

from __future__ import annotations

import csv
import json
import logging
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from monodist.cli import app
from monodist.detections import Detections
from monodist.errors import MonodistError, OutputError
from monodist.io.events import EVENT_COLUMNS, EventSink, read_events, resolve_events, write_index
from monodist.io.sinks import FrameResult
from monodist.io.sources import Frame, FrameSource
from monodist.track.stage import TrackingOptions, TrackingStage
from test_pipeline import KITTI_CALIB, write_fake_model, write_video

NAMES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
FPS = 10.0
runner = CliRunner()


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fake_model(tmp_path_factory.mktemp("model") / "fake.onnx")


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:  # also checks the file is UTF-8
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------------------------
# a simulated approach through the tracker


def ahead_depth(t: float) -> float:
    """The car ahead: 30 m away, closing at 6 m/s for 3.5 s (to 9 m), then pulling away."""
    return 30.0 - 6.0 * t if t <= 3.5 else 9.0 + 6.0 * (t - 3.5)


def box(cx: float, depth: float, fy: float = 700.0, height_m: float = 1.5) -> list[float]:
    h = fy * height_m / depth
    return [cx - h / 2, 400 - h / 2, cx + h / 2, 400 + h / 2]


def simulated_frames(seconds: float = 6.0) -> list[tuple[Frame, Detections]]:
    """The car ahead in the ego lane and a car in the next lane (lateral 4 m, steady at 12 m),
    ranged and then tracked and warned by the real tracking stage, on 1280x720 frames."""
    stage = TrackingStage(TrackingOptions(), FPS)
    image = np.full((720, 1280, 3), 90, np.uint8)
    frames = []
    for k in range(round(seconds * FPS)):
        t = k / FPS
        z = [ahead_depth(t), 12.0]
        dets = Detections(
            xyxy=[box(640, z[0]), box(1100, z[1])],
            score=[0.9, 0.9],
            class_id=[0, 0],
            names=NAMES,
            depth_m=z,
            depth_std_m=[0.05 * d for d in z],
            lateral_m=[0.0, 4.0],
            distance_m=z,
        )
        frames.append((Frame(image, k, t, None), stage(dets, t)))
    return frames


def feed(sink: EventSink, frames: list[tuple[Frame, Detections]], name: str, stem: str) -> None:
    source = FrameSource(name, stem, FPS)
    sink.begin_source(source, stem)
    for frame, dets in frames:
        sink.write(FrameResult(source, stem, frame, dets))
    sink.end_source()


def test_a_simulated_approach_is_one_danger_event(tmp_path: Path) -> None:
    frames = simulated_frames()
    with EventSink(tmp_path / "events.csv") as sink:
        feed(sink, frames, "drive.mp4", "drive")
    [row] = read_rows(tmp_path / "events.csv")  # the car in the next lane never counts
    assert tuple(row) == EVENT_COLUMNS and sink.events == 1
    assert row["source"] == "drive.mp4" and row["track_id"] == "1" and row["class"] == "Car"
    assert row["level"] == "danger"
    warned = [(f.index, d) for f, d in frames if d.data["warning"][0] > 0]
    assert int(row["start_frame"]) == warned[0][0]  # opens with the first caution
    assert int(row["end_frame"]) == warned[-1][0]  # ends with the last
    ttc = [float(d.data["ttc_s"][0]) for _, d in warned]
    assert float(row["min_ttc_s"]) == pytest.approx(min(ttc), abs=0.01)
    assert 1.0 < min(ttc) < 2.0  # the simulation reaches danger
    worst = int(np.nanargmin(ttc))
    assert int(row["worst_frame"]) == warned[worst][0]
    assert float(row["nearest_m"]) == pytest.approx(9.0, abs=1.0)
    assert float(row["duration_s"]) == pytest.approx(
        float(row["end_s"]) - float(row["start_s"]), abs=1e-3
    )

    thumb = tmp_path / row["thumbnail"]
    assert thumb == tmp_path / "events" / f"drive_1_{warned[0][0]:06d}.jpg"
    image = cv2.imdecode(np.frombuffer(thumb.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (360, 640, 3)  # downscaled from 1280x720
    red = (image[..., 2] > 180) & (image[..., 1] < 60) & (image[..., 0] < 60)
    assert red[:20].mean() > 0.5  # the danger banner across the top
    assert red[20:].any()  # the box

    png = tmp_path / "events" / "drive_timeline.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sink.outputs() == [tmp_path / "events.csv", tmp_path / "events"]


def test_open_episodes_keep_one_small_frame(tmp_path: Path) -> None:
    frames = simulated_frames(3.5)
    sink = EventSink(tmp_path / "events.csv", thumb_width=320)
    source = FrameSource("drive.mp4", "drive", FPS)
    sink.begin_source(source, "drive")
    for frame, dets in frames:
        sink.write(FrameResult(source, "drive", frame, dets))
    [episode] = sink._open.values()  # still approaching: open, not yet written
    assert episode.thumb is not None and episode.thumb.shape == (180, 320, 3)
    assert not (tmp_path / "events.csv").exists()
    sink.close()
    assert not sink._open and len(read_rows(tmp_path / "events.csv")) == 1


# ---------------------------------------------------------------------------------------------
# episodes: opening, the gap, near vehicles, levels


def tracked(
    track: list[int], warning: list[int], in_path: list[bool], depth: list[float]
) -> Detections:
    n = len(track)
    return Detections(
        xyxy=[[100 + 200 * i, 100, 160 + 200 * i, 160] for i in range(n)],
        score=np.full(n, 0.8),
        class_id=np.zeros(n, np.int64),
        names=NAMES,
        distance_m=depth,
    ).with_data(
        track_id=np.array(track),
        warning=np.array(warning),
        in_path=np.array(in_path),
        depth_smooth_m=np.array(depth, np.float64),
        ttc_s=np.full(n, np.nan),
        closing_speed_mps=np.zeros(n),
    )


def run_frames(tmp_path: Path, per_frame: dict[int, Detections], n: int) -> list[dict]:
    image = np.zeros((200, 800, 3), np.uint8)
    empty = tracked([], [], [], [])
    source = FrameSource("clip.mp4", "clip", FPS)
    with EventSink(tmp_path / "events.csv") as sink:
        sink.begin_source(source, "clip")
        for k in range(n):
            frame = Frame(image, k, k / FPS, None)
            sink.write(FrameResult(source, "clip", frame, per_frame.get(k, empty)))
        sink.end_source()
    return read_rows(tmp_path / "events.csv")


def test_a_short_gap_is_bridged_a_longer_one_closes(tmp_path: Path) -> None:
    on = tracked([1], [1], [True], [20.0])
    danger = tracked([1], [2], [True], [18.0]).with_data(ttc_s=np.array([1.5]))
    frames = dict.fromkeys(range(5), on)  # 0.0-0.4 s
    frames |= {8: on, 9: danger}  # 0.3 s off, then on again: the same episode
    frames |= {25: on}  # 1.5 s off: a new episode
    rows = run_frames(tmp_path, frames, 30)
    assert [(r["start_frame"], r["end_frame"], r["level"]) for r in rows] == [
        ("0", "9", "danger"),
        ("25", "25", "caution"),
    ]
    assert rows[0]["worst_frame"] == "9" and rows[0]["end_s"] == "0.900"
    names = sorted(p.name for p in (tmp_path / "events").iterdir())
    assert names == ["clip_1_000000.jpg", "clip_1_000025.jpg", "clip_timeline.png"]


@pytest.mark.parametrize("first", [1, 5, 6, 11])
def test_a_gap_just_over_the_limit_splits_wherever_it_falls(tmp_path: Path, first: int) -> None:
    # held at `first`, five frames without (0.6 s at 10 Hz), held again: two episodes, however
    # k / 10 rounds (before, 0.5 + 0.6 merged while 0.6 + 0.6 split)
    on = tracked([1], [1], [True], [20.0])
    rows = run_frames(tmp_path, {first: on, first + 6: on, first + 11: on}, first + 12)
    starts = [(int(r["start_frame"]), int(r["end_frame"])) for r in rows]
    assert starts == [(first, first), (first + 6, first + 11)]  # 0.5 s off: bridged


def test_held_frames_far_apart_stay_one_episode(tmp_path: Path) -> None:
    # frames 0.9 s apart (--vid-stride, a stalled stream), the track warned in both: nothing
    # was seen without the warning, so it is one episode
    image = np.zeros((200, 800, 3), np.uint8)
    on = tracked([1], [1], [True], [20.0])
    source = FrameSource("clip.mp4", "clip", FPS)
    with EventSink(tmp_path / "events.csv") as sink:
        sink.begin_source(source, "clip")
        for k, t in enumerate([0.0, 0.9, 1.8]):
            sink.write(FrameResult(source, "clip", Frame(image, k, t, None), on))
        sink.end_source()
    rows = read_rows(tmp_path / "events.csv")
    assert [(r["start_frame"], r["end_frame"]) for r in rows] == [("0", "2")]


def test_near_in_path_vehicles_are_events_without_a_warning(tmp_path: Path) -> None:
    frame = tracked(
        track=[2, 3, -1, 4],
        warning=[0, 0, 0, 0],
        in_path=[True, False, True, True],
        depth=[3.0, 3.0, 3.0, 30.0],  # near in path; near beside it; untracked; far
    )
    rows = run_frames(tmp_path, dict.fromkeys(range(4), frame), 6)
    assert [(r["track_id"], r["level"], r["nearest_m"]) for r in rows] == [("2", "none", "3.00")]
    assert not (tmp_path / "events" / "clip_timeline.png").exists()  # no warning, no timeline


def test_untracked_sources_write_nothing(tmp_path: Path) -> None:
    source = FrameSource("a.png", "a", FPS)
    dets = Detections(xyxy=[[0, 0, 10, 10]], score=[0.9], class_id=[0], names=NAMES)
    with EventSink(tmp_path / "events.csv") as sink:
        sink.begin_source(source, "a")
        sink.write(
            FrameResult(source, "a", Frame(np.zeros((20, 20, 3), np.uint8), 0, 0, None), dets)
        )
        sink.end_source()
    assert not list(tmp_path.iterdir()) and sink.outputs() == [] and not sink.tracked


def test_a_tracked_source_without_events_gets_a_header_only_csv(tmp_path: Path) -> None:
    rows = run_frames(tmp_path, {0: tracked([1], [0], [True], [40.0])}, 3)
    assert rows == [] and (tmp_path / "events.csv").read_text().startswith("source,track_id")
    assert not (tmp_path / "events").exists()


def test_file_names_that_are_not_utf8(tmp_path: Path) -> None:
    name, stem = "caf\udce9.mp4", "caf\udce9"  # the bytes caf + 0xE9: Latin-1, not UTF-8
    with EventSink(tmp_path / "events.csv") as sink:
        feed(sink, simulated_frames(4.5), name, stem)
    [row] = read_rows(tmp_path / "events.csv")
    assert row["source"] == "caf\\xe9.mp4" and row["thumbnail"].startswith("events/caf\\xe9_1_")
    assert any(p.name.startswith(stem) for p in (tmp_path / "events").iterdir())


# ---------------------------------------------------------------------------------------------
# matplotlib missing, outputs that cannot be written


def test_without_matplotlib_timelines_are_skipped_with_one_warning(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # import raises ImportError
    frames = simulated_frames(4.5)
    with caplog.at_level(logging.WARNING), EventSink(tmp_path / "events.csv") as sink:
        feed(sink, frames, "a.mp4", "a")
        feed(sink, frames, "b.mp4", "b")
    assert caplog.text.count("matplotlib") == 1 and "monodist[plots]" in caplog.text
    assert len(read_rows(tmp_path / "events.csv")) == 2
    assert sorted(p.suffix for p in (tmp_path / "events").iterdir()) == [".jpg", ".jpg"]


def test_an_events_folder_that_cannot_be_made_is_an_output_error(tmp_path: Path) -> None:
    (tmp_path / "events").write_text("a file in the way")
    sink = EventSink(tmp_path / "events.csv")
    with pytest.raises(OutputError, match="cannot write"), sink:
        feed(sink, simulated_frames(4.5), "a.mp4", "a")


def test_events_need_tracking() -> None:
    assert resolve_events(None, True) and not resolve_events(None, False)
    assert not resolve_events(False, True)
    with pytest.raises(MonodistError, match="--no-track"):
        resolve_events(True, False)


# ---------------------------------------------------------------------------------------------
# the batch index


def test_thumbnail_of_a_frame_undistorted_at_network_size(tmp_path: Path) -> None:
    """A frame handed over smaller than the frame its boxes are in (undistorted straight to the
    network's size) gives the same thumbnail: the box is scaled onto the smaller image."""
    from monodist.camera import Intrinsics

    camera = Intrinsics(1000.0, 1000.0, 639.5, 359.5, image_size=(1280, 720))
    frames = simulated_frames()
    thumbs = []
    for name, size in (("whole", (1280, 720)), ("small", (640, 360))):
        source = FrameSource("drive.mp4", "drive", FPS)
        with EventSink(tmp_path / name / "events.csv") as sink:
            sink.begin_source(source, "drive")
            for frame, dets in frames:
                image = cv2.resize(frame.image, size, interpolation=cv2.INTER_AREA)
                shown = Frame(image, frame.index, frame.time_s, None)
                sink.write(FrameResult(source, "drive", shown, dets, intrinsics=camera))
            sink.end_source()
        [row] = read_rows(tmp_path / name / "events.csv")
        thumbs.append(cv2.imread(str(tmp_path / name / row["thumbnail"])).astype(int))
    assert thumbs[0].shape == thumbs[1].shape == (360, 640, 3)
    assert np.abs(thumbs[0] - thumbs[1]).mean() < 1.0


def test_index_prefixes_thumbnails_and_skips_unreadable_files(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    part = tmp_path / "cam" / "a.mp4"
    with EventSink(part / "events.csv") as sink:
        feed(sink, simulated_frames(4.5), "cam/a.mp4", "a.mp4")
    (tmp_path / "bad.csv").write_text("not,an,events,file\n")
    with caplog.at_level(logging.WARNING):
        n = write_index(
            tmp_path / "events.csv",
            [("cam/a.mp4", part / "events.csv"), ("x", tmp_path / "bad.csv")],
        )
    [row] = read_events(tmp_path / "events.csv")
    assert n == 1 and (tmp_path / row["thumbnail"]).is_file()
    assert row["thumbnail"].startswith("cam/a.mp4/events/a.mp4_1_")
    assert "bad.csv: not an events.csv" in caplog.text


# ---------------------------------------------------------------------------------------------
# detect and batch
#
# The fake model finds the same two boxes in every frame: a Car about 30 m ahead and 19 m to
# the left, a Van far off. A lane 25 m wide and --min-distance 50 put the Car in path and near,
# so each clip has one event (track 1), without any warning.

NEAR = ["--lane-half-width", "25", "--min-distance", "50"]


def detect(*args: object) -> object:
    return runner.invoke(app, ["detect", *map(str, args)])


def test_detect_writes_events_for_videos(tmp_path: Path, model: Path) -> None:
    video = write_video(tmp_path / "clip.mp4", 6)
    common = [video, "--calib", KITTI_CALIB, "--model", model, "--no-frames"]
    out = tmp_path / "on"
    result = detect(*common, "--out", out, *NEAR)
    assert result.exit_code == 0, result.output
    assert "; 1 event; model" in result.stdout
    [row] = read_rows(out / "events.csv")
    assert row["source"] == str(video) and row["track_id"] == "1"
    assert (row["start_frame"], row["end_frame"]) == ("1", "5")  # the track is born at frame 1
    assert (out / row["thumbnail"]).is_file()

    plain = detect(*common, "--out", tmp_path / "plain", "-q")
    assert plain.exit_code == 0 and read_rows(tmp_path / "plain" / "events.csv") == []
    off = detect(*common, "--out", tmp_path / "off", *NEAR, "--no-events", "-q")
    untracked = detect(*common, "--out", tmp_path / "untracked", "--no-track", "-q")
    assert off.exit_code == untracked.exit_code == 0
    assert not (tmp_path / "off" / "events.csv").exists()
    assert not (tmp_path / "untracked" / "events.csv").exists()
    refused = detect(*common, "--out", tmp_path / "refused", "--no-track", "--events")
    assert refused.exit_code == 2 and "--events needs tracking" in refused.stderr


def test_batch_publishes_events_per_input_and_an_index(tmp_path: Path, model: Path) -> None:
    root = tmp_path / "archive"
    (root / "cam").mkdir(parents=True)
    shutil.copy(KITTI_CALIB, root / "cam" / "calib.txt")
    write_video(root / "cam" / "a.mp4", 6)
    write_video(root / "cam" / "b.avi", 4)
    out = tmp_path / "out"
    args = ["batch", str(root), "--out", str(out), "--model", str(model), "--workers", "1", "-q"]
    result = runner.invoke(app, [*args, *NEAR])
    assert result.exit_code == 0, result.output
    for rel in ("cam/a.mp4", "cam/b.avi"):
        [row] = read_rows(out / rel / "events.csv")
        assert row["source"] == rel and row["thumbnail"].startswith("events/")
        assert (out / rel / row["thumbnail"]).is_file()
    index = read_rows(out / "events.csv")
    assert [r["source"] for r in index] == ["cam/a.mp4", "cam/b.avi"]  # discovery order
    assert all((out / r["thumbnail"]).is_file() for r in index)
    assert not list(out.rglob("*.partial"))
    entry = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert entry["events"] == 1
    assert entry["outputs"][1:] == [f"{entry['path']}/events.csv", f"{entry['path']}/events"]

    # Redone without events (the default lane): the earlier run's events go with it.
    for clip in (root / "cam").glob("*.*"):
        clip.touch()
    again = runner.invoke(app, [*args, "--resume"])
    assert again.exit_code == 0, again.output
    assert not (out / "cam" / "a.mp4" / "events").exists()
    assert not (out / "cam" / "a.mp4" / "events.csv").exists()
    assert read_rows(out / "events.csv") == []
