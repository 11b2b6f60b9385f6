"""Tracking: both Kalman filters on synthetic constant-velocity motion, association (crossing
tracks, occlusion gaps, birth and death), TTC sign and edge cases, warnings, bad timestamps, the
pipeline and CSV, the MOT metrics by hand, and the noisy-label harness on a KITTI fixture."""

from __future__ import annotations

import csv
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from monodist import kitti
from monodist.camera import load_calib
from monodist.detections import Detections
from monodist.distance import get_method
from monodist.evaluate import EvalConfig, evaluate
from monodist.track.kalman import BoxKalman, DepthKalman, xyah_to_xyxy, xyxy_to_xyah
from monodist.track.metrics import MotAccumulator
from monodist.track.simulate import Noise, noisy_detections
from monodist.track.tracker import Tracker, TrackerConfig
from monodist.track.warning import LEVELS, WarningConfig, assess

NAMES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
TRACKING = Path(__file__).parent / "data" / "kitti_tracking"


def dets(
    boxes: list[list[float]],
    depth: list[float] | None = None,
    score: float = 0.9,
    cls: int = 0,
    lateral: list[float] | None = None,
) -> Detections:
    n = len(boxes)
    return Detections(
        xyxy=np.array(boxes, np.float32).reshape(-1, 4),
        score=np.full(n, score),
        class_id=np.full(n, cls, np.int64),
        names=NAMES,
        depth_m=None if depth is None else np.array(depth),
        depth_std_m=None if depth is None else 0.05 * np.array(depth),
        lateral_m=None if lateral is None else np.array(lateral),
    )


def box_at(x: float, y: float = 200.0, size: float = 40.0) -> list[float]:
    return [x - size / 2, y - size / 2, x + size / 2, y + size / 2]


# ---------------------------------------------------------------------------------------------
# Kalman filters on synthetic constant-velocity motion


def test_depth_filter_recovers_constant_closing_speed() -> None:
    rng = np.random.default_rng(0)
    f = DepthKalman(accel_std=0.5, init_speed_std=30.0)
    for k in range(60):  # 6 s at 10 Hz, approaching at 5 m/s from 40 m, noise 0.5 m
        t = k / 10
        f.predict(0.1 if k else 0.0)
        f.update(40.0 - 5.0 * t + rng.normal(0, 0.5), 0.5, t)
    assert abs(f.v + 5.0) < 3 * f.speed_std < 1.5  # within 3 sigma, and sigma < 0.5 m/s
    assert f.z == pytest.approx(40.0 - 5.0 * 5.9, abs=0.5)


def test_depth_filter_without_noise_is_exact() -> None:
    f = DepthKalman()
    for k in range(30):
        f.predict(0.1 if k else 0.0)
        f.update(30.0 + 2.0 * k / 10, 1e-3, k / 10)
    assert f.v == pytest.approx(2.0, abs=1e-3) and f.z == pytest.approx(35.8, abs=1e-3)


def test_depth_filter_ignores_missing_measurements_and_never_goes_behind_the_camera() -> None:
    f = DepthKalman()
    f.update(math.nan, 1.0, 0.0)
    f.update(10.0, math.inf, 0.0)
    assert f.updates == 0 and math.isnan(f.z)
    f.update(3.0, 0.1, 0.0)
    f.v = -10.0  # closing fast, then no more boxes
    f.predict(1.0)
    assert f.z == 0.5 and f.v == 0.0


def test_box_filter_follows_constant_velocity() -> None:
    kf = BoxKalman(velocity_noise=1 / 40)
    truth = np.array([box_at(100.0)])
    mean, cov = kf.initiate(truth)
    for k in range(1, 20):
        mean, cov = kf.predict(mean, cov)
        mean, cov = kf.update(mean, cov, np.array([box_at(100.0 + 8.0 * k)]))
    mean, cov = kf.predict(mean, cov)  # one step ahead, unseen
    np.testing.assert_allclose(xyah_to_xyxy(mean[:, :4])[0], box_at(100.0 + 8.0 * 20), atol=1.0)
    assert mean[0, 4] == pytest.approx(8.0, abs=0.3)


def test_box_conversions_round_trip() -> None:
    xyxy = np.array([[10.0, 20.0, 50.0, 100.0]])
    np.testing.assert_allclose(xyah_to_xyxy(xyxy_to_xyah(xyxy)), xyxy)


# ---------------------------------------------------------------------------------------------
# association


def run(tracker: Tracker, frames: list[Detections]) -> list[Detections]:
    return [tracker.step(d, k / 10) for k, d in enumerate(frames)]


def test_birth_after_hits_and_stable_ids() -> None:
    out = run(Tracker(), [dets([box_at(100 + 5 * k)]) for k in range(5)])
    ids = [int(o.data["track_id"][0]) for o in out]
    assert ids == [-1, 1, 1, 1, 1]  # tentative in its first frame, then id 1 for good


def test_a_box_seen_once_never_gets_an_id() -> None:
    frames = [dets([box_at(100)]), dets([]), dets([]), dets([box_at(600)])]
    out = run(Tracker(), frames)
    assert all((o.data["track_id"] < 0).all() for o in out)


def test_crossing_tracks_keep_their_ids() -> None:
    frames = []
    for k in range(30):  # two cars crossing each other at frame 15, 20 px per frame each way
        frames.append(dets([box_at(100 + 20 * k, 200), box_at(700 - 20 * k, 215)]))
    out = run(Tracker(), frames)
    before = out[5].data["track_id"].tolist()
    after = out[29].data["track_id"].tolist()
    assert before == after and len(set(before)) == 2 and min(before) > 0


def test_occlusion_gap_keeps_the_id() -> None:
    frames = [dets([box_at(100 + 10 * k)]) for k in range(10)]
    frames += [dets([]) for _ in range(8)]  # hidden for 0.8 s
    frames += [dets([box_at(100 + 10 * k)]) for k in range(18, 24)]
    out = run(Tracker(), frames)
    assert out[9].data["track_id"][0] == out[18].data["track_id"][0] == 1


def test_low_score_boxes_keep_a_track_alive_but_do_not_start_one() -> None:
    frames = [dets([box_at(100 + 5 * k)]) for k in range(5)]
    frames += [dets([box_at(100 + 5 * k)], score=0.2) for k in range(5, 10)]  # half hidden
    frames += [dets([box_at(600)], score=0.2) for _ in range(5)]  # a weak box elsewhere
    out = run(Tracker(), frames)
    assert [int(o.data["track_id"][0]) for o in out[5:10]] == [1] * 5
    assert all(o.data["track_id"][0] < 0 for o in out[10:])


def test_track_dies_after_max_misses() -> None:
    tracker = Tracker(TrackerConfig(max_misses=3))
    frames = [dets([box_at(100)]) for _ in range(3)] + [dets([]) for _ in range(4)]
    frames += [dets([box_at(100)]) for _ in range(3)]
    out = run(tracker, frames)
    assert out[2].data["track_id"][0] == 1 and out[9].data["track_id"][0] == 2


def test_classes_do_not_share_tracks() -> None:
    frames = [dets([box_at(100)], cls=0) for _ in range(3)] + [dets([box_at(100)], cls=3)]
    out = run(Tracker(), frames)
    assert out[2].data["track_id"][0] == 1 and out[3].data["track_id"][0] < 0


# ---------------------------------------------------------------------------------------------
# time to collision


def approach(speed: float, frames: int = 30, z0: float = 30.0) -> list[Detections]:
    """A car straight ahead at z0 m, closing at `speed` m/s (box height from fy 700, H 1.5)."""
    out = []
    for k in range(frames):
        z = z0 - speed * k / 10
        h = 700 * 1.5 / z
        out.append(dets([box_at(620, 300, h)], depth=[z], lateral=[0.0]))
    return out


def test_ttc_of_an_approaching_car() -> None:
    out = run(Tracker(), approach(5.0))[-1]
    z = 30.0 - 5.0 * 2.9
    assert out.data["closing_speed_mps"][0] == pytest.approx(5.0, abs=0.3)
    assert out.data["ttc_s"][0] == pytest.approx(z / 5.0, rel=0.1)


@pytest.mark.parametrize("speed", [-5.0, 0.0])
def test_no_ttc_when_receding_or_steady(speed: float) -> None:
    for out in run(Tracker(), approach(speed)):
        assert not out.data["ttc_s"][0] >= 0  # NaN: never negative, never infinite


def test_no_ttc_from_the_first_frames_of_a_track() -> None:
    out = run(Tracker(), approach(8.0, frames=3))
    assert all(math.isnan(o.data["ttc_s"][0]) for o in out)


def test_non_monotonic_and_missing_times(caplog: pytest.LogCaptureFixture) -> None:
    tracker = Tracker(fps=10.0)
    times = [math.nan, 0.1, 0.1, 0.05, math.nan, 0.5, 0.6, 0.7]
    with caplog.at_level(logging.WARNING):
        out = [tracker.step(d, t) for d, t in zip(approach(5.0, len(times)), times, strict=True)]
    assert "do not increase" in caplog.text and caplog.text.count("do not increase") == 1
    for o in out:
        assert not o.data["ttc_s"][0] < 0


# ---------------------------------------------------------------------------------------------
# warnings


def warned(ttc: float, lateral: float, depth: float = 20.0, closing: float = 5.0) -> str:
    d = dets([box_at(600)], lateral=[lateral]).with_data(
        track_id=np.array([1]),
        ttc_s=np.array([ttc]),
        depth_smooth_m=np.array([depth]),
        closing_speed_mps=np.array([closing]),
    )
    return LEVELS[int(assess(d, WarningConfig()).data["warning"][0])]


def test_warning_levels() -> None:
    assert warned(1.5, 0.3) == "danger"
    assert warned(3.0, -1.0) == "caution"
    assert warned(6.0, 0.0) == "none"
    assert warned(1.5, 2.5) == "none"  # not in the ego path
    assert warned(math.nan, 0.0, depth=4.0, closing=0.0) == "caution"  # too close, not receding
    assert warned(math.nan, 0.0, depth=4.0, closing=-2.0) == "none"  # pulling away


def test_untracked_or_non_vehicle_boxes_never_warn() -> None:
    d = dets([box_at(600)], lateral=[0.0]).with_data(
        track_id=np.array([-1]), ttc_s=np.array([1.0]), depth_smooth_m=np.array([5.0]),
        closing_speed_mps=np.array([5.0]),
    )  # fmt: skip
    assert assess(d, WarningConfig()).data["warning"][0] == 0
    pedestrian = d.with_fields(class_id=np.array([3])).with_data(track_id=np.array([4]))
    assert assess(pedestrian, WarningConfig()).data["warning"][0] == 0


def test_bad_thresholds() -> None:
    from monodist.errors import MonodistError

    with pytest.raises(MonodistError, match="ttc-danger"):
        WarningConfig(ttc_caution_s=1.0, ttc_danger_s=2.0)


# ---------------------------------------------------------------------------------------------
# MOT metrics by hand


def test_mot_metrics_by_hand() -> None:
    acc = MotAccumulator()
    a, b = [0, 0, 10, 10], [50, 0, 60, 10]
    acc.update([1, 2], np.array([a, b]), [7, 8], np.array([a, b]))  # both right
    acc.update([1, 2], np.array([a, b]), [8, 7], np.array([a, b]))  # ids swapped: 2 switches
    acc.update([1, 2], np.array([a, b]), [8], np.array([a]))  # one missed
    acc.update([1], np.array([a]), [8, 9], np.array([a, [90, 0, 99, 9]]))  # one false positive
    s = acc.summary()
    assert (s["n_gt"], s["misses"], s["false_positives"], s["id_switches"]) == (7, 1, 1, 2)
    assert s["mota"] == pytest.approx(1 - 4 / 7)
    # IDF1: best one-to-one trajectory assignment: 1 <-> 8 (3 frames), 2 <-> 7 (1 frame)
    assert s["idf1"] == pytest.approx(2 * 4 / (7 + 7))
    # resampled by frame: the four frames; frames 3 and 4 twice (a miss and a false positive of
    # 3 boxes, twice); frame 2 four times (its two switches on its two boxes, four times)
    rows = np.array([[0, 1, 2, 3], [2, 3, 2, 3], [1, 1, 1, 1]])
    np.testing.assert_allclose(acc.resampled_mota(rows), [1 - 4 / 7, 1 - 4 / 6, 1 - 8 / 8])
    # IDF1 of the same rows: frames 3 and 4 twice hold 1 <-> 8 four times in 12 boxes; frame 2
    # four times holds 1 <-> 8 and 2 <-> 7 four times each in 16 boxes
    np.testing.assert_allclose(acc.resampled_idf1(rows), [2 * 4 / 14, 2 * 4 / 12, 2 * 8 / 16])


def test_resampled_idf1_is_idf1_of_the_drawn_frames() -> None:
    """Against an accumulator fed the drawn frames in turn, on random tracks with id swaps,
    overlapping objects and shared tracks (groups of more than one pair)."""
    rng = np.random.default_rng(3)
    frames = []
    for _ in range(12):
        n = int(rng.integers(1, 5))
        gt = rng.uniform(0, 80, (n, 2))
        gt_xyxy = np.concatenate([gt, gt + 20], 1)
        hyp_xyxy = gt_xyxy + rng.normal(0, 4, (n, 4))
        keep = rng.random(n) < 0.8
        gt_ids = list(rng.permutation(4)[:n])
        hyp_ids = [int(rng.integers(0, 6)) for _ in range(n)]
        hyp_ids = list(dict.fromkeys(hyp_ids))  # one box per track id in a frame
        m = min(len(hyp_ids), int(keep.sum()))
        # and a car far from the others, tracked by id 9 alone: a lone (gt, track) pair
        far = np.array([[300.0, 0, 320, 20]])
        frames.append(([*gt_ids, 99], np.concatenate([gt_xyxy, far]), [*hyp_ids[:m], 9],
                       np.concatenate([hyp_xyxy[keep][:m], far])))  # fmt: skip
    acc = MotAccumulator()
    for frame in frames:
        acc.update(*frame)
    # IDF1 by its definition: one assignment over all ids, of the frames' overlap counts
    gts = sorted({g for gt_ids, _, _ in acc.frame_ids for g in gt_ids})
    hyps = sorted({h for _, track_ids, _ in acc.frame_ids for h in track_ids})
    overlap = np.zeros((len(gts), len(hyps)))
    for _, _, pairs in acc.frame_ids:
        for g, h in pairs:
            overlap[gts.index(g), hyps.index(h)] += 1
    rows, cols = linear_sum_assignment(-overlap)
    assert acc.idf1() == pytest.approx(2 * overlap[rows, cols].sum() / (acc.n_gt + acc.n_hyp))
    rows = rng.integers(0, 12, (5, 12))
    for row, got in zip(rows, acc.resampled_idf1(rows), strict=True):
        drawn = MotAccumulator()
        for f in row:
            drawn.update(*frames[f])
        assert got == pytest.approx(drawn.idf1())


def test_mot_metrics_excuse_tracks_on_dontcare_and_neighbours() -> None:
    # One labelled car, tracked right; beside it a track on a DontCare region (a far car KITTI
    # left unlabelled), one on a Van's label (a neighbour of Car), and one on nothing at all.
    car, far, van, stray = [0, 0, 10, 10], [100, 0, 104, 4], [50, 0, 60, 10], [200, 0, 210, 9]
    dontcare = np.array([[98, 0, 106, 8]])  # holds the whole far box
    acc = MotAccumulator()
    for _ in range(3):
        acc.update(
            [1], np.array([car]), [7, 8, 9, 10], np.array([car, far, van, stray]),
            ignore_boxes=np.array([van]), ignore_regions=dontcare,
        )  # fmt: skip
    s = acc.summary()
    assert (s["n_gt"], s["misses"], s["false_positives"], s["id_switches"]) == (3, 0, 3, 0)
    assert s["mota"] == pytest.approx(0.0)
    assert s["idf1"] == pytest.approx(2 * 3 / (3 + 6))  # 3 track boxes of the stray, 3 of 7
    # a box only half inside the region, or a duplicate on the labelled car, is still counted
    acc = MotAccumulator()
    half = [102, 0, 112, 4]
    acc.update([1], np.array([car]), [7, 8, 9], np.array([car, half, car]), None, dontcare)
    assert acc.summary()["false_positives"] == 2


# ---------------------------------------------------------------------------------------------
# the noisy-label harness on the KITTI fixture, and eval on a tracking layout


def test_tracker_on_noisy_kitti_tracks() -> None:
    frames = kitti.labelled_frames(TRACKING)
    intrinsics = load_calib(frames[0].calib)
    wh = kitti.kitti_frame_size(intrinsics.fx, intrinsics.cx, intrinsics.cy)
    method = get_method("pinhole")
    rng = np.random.default_rng(0)
    tracker, acc = Tracker(), MotAccumulator()
    for k, frame in enumerate(frames):
        cars = [
            (t, o) for t, o in zip(frame.track_ids, frame.objects, strict=True) if o.type == "Car"
        ]
        xyxy = np.array([o.bbox for _, o in cars]).reshape(-1, 4)
        noisy, _ = noisy_detections(xyxy, np.zeros(len(cars), np.int64), NAMES, wh, Noise(), rng)
        out = tracker.step(method(noisy, intrinsics, wh), k / 10)
        mine = (out.data["track_id"] >= 0) & (out.class_id == 0)
        acc.update([t for t, _ in cars], xyxy, out.data["track_id"][mine].tolist(), out.xyxy[mine])
    s = acc.summary()
    assert s["n_gt"] > 150
    assert s["idf1"] > 0.8 and s["mota"] > 0.7


def test_eval_tracking_layout_json(tmp_path: Path) -> None:
    result = evaluate(EvalConfig(TRACKING, gt_boxes=True, classes=("Car", "Van")))
    report = result.to_json()
    assert set(report["tracking"]) == {"Car", "Van", "vehicle"}
    car = report["tracking"]["Car"]
    assert car["idf1"] > 0.9 and car["id_switches"] >= 0 and set(car) >= {"mota", "idf1"}
    assert set(report["distance_smoothed"]["Car"]) == {"all", "bins"}
    assert (
        report["closing_speed"]["Car"]["n"] > 0 and report["closing_speed"]["Car"]["rmse_mps"] > 0
    )


# ---------------------------------------------------------------------------------------------
# detect: tracking on by default for videos, the CSV columns, --no-track


def test_detect_tracks_videos_by_default(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from monodist.cli import app
    from test_pipeline import KITTI_CALIB, write_fake_model, write_video

    model = write_fake_model(tmp_path / "fake.onnx")
    video = write_video(tmp_path / "clip.mp4", 6)
    runner = CliRunner()
    for flag, tracked in (("--track", True), ("--no-track", False)):
        out = tmp_path / flag
        args = [str(video), "--calib", str(KITTI_CALIB), "--model", str(model), "--no-frames"]
        result = runner.invoke(app, ["detect", *args, "--out", str(out), flag, "-q"])
        assert result.exit_code == 0, result.output
        with (out / "detections.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
        ids = [r["track_id"] for r in rows]
        if tracked:
            assert ids[:2] == ["", ""] and set(ids[2:]) == {"1", "2"}  # ids from the 2nd frame
            assert all(r["warning"] in LEVELS for r in rows)
        else:
            assert set(ids) == {""} and {r["warning"] for r in rows} == {""}


def test_irregularly_numbered_stills_are_not_tracked(tmp_path: Path) -> None:
    from monodist.io.sources import ImageSequenceSource

    def source(names: list[str]) -> ImageSequenceSource:
        return ImageSequenceSource([tmp_path / n for n in names], "x", "x")

    assert not source(["000001.png", "000008.png", "000142.png"]).is_time_sequence()  # KITTI
    assert source(["000000.png", "000001.png", "000002.png"]).is_time_sequence()
    assert source(["f0005.jpg", "f0010.jpg", "f0015.jpg"]).is_time_sequence()  # every 5th
    assert source(["a.png", "b.png", "c.png"]).is_time_sequence()  # nothing says otherwise
