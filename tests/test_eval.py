"""`monodist eval`: JSON shape, ground-truth-box mode on a fixture, AP and matching on a synthetic
frame with known detections (the fake model), the tracking layout, and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner, Result

from monodist import kitti
from monodist.camera import load_calib
from monodist.cli import app
from monodist.depth.metrics import METRIC_KEYS
from monodist.detections import Detections
from monodist.distance import KITTI_HEIGHTS, pinhole
from monodist.errors import MonodistError
from monodist.evaluate import (
    EvalConfig,
    detection_ap,
    evaluate,
    match_detections,
    resampled_detection_ap,
)
from test_pipeline import FAKE_NAMES, FAKE_ROWS, KITTI_CALIB, write_fake_model

runner = CliRunner()
FIXTURE = Path(__file__).parent / "data" / "kitti"
BINS = {"0-10", "10-20", "20-40", "40-80", ">20"}
FY = 721.5377  # P2[1, 1] of the fixture calib


def eval_cli(*args: object) -> object:
    return runner.invoke(app, ["eval", *map(str, args)])


def label(kind: str, box: tuple[float, ...], z: float, x: float = 0.0) -> str:
    h = KITTI_HEIGHTS[kind].mean_m if kind in KITTI_HEIGHTS else -1
    return f"{kind} 0.00 0 0.0 {' '.join(f'{v:.2f}' for v in box)} {h} 1.8 4.0 {x} 1.6 {z} 0.0\n"


# ---------------------------------------------------------------------------------------------
# ground-truth boxes


def test_gt_boxes_json_has_exactly_the_documented_shape(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    result = eval_cli("--data", FIXTURE, "--gt-boxes", "--json", out, "-q")
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    # no "detection"
    assert set(report) == {"distance", "distance_euclidean", "distance_reliability", "config"}
    assert set(report["distance"]) == {*kitti.DEFAULT_CLASSES, "vehicle"}
    for entry in report["distance"].values():
        assert set(entry) == {"all", "bins"}
        assert set(entry["bins"]) == BINS
        assert set(METRIC_KEYS) | {"n", "coverage90", "width90_rel"} <= set(entry["all"])
    assert set(report["distance_reliability"]) == set(report["distance"])
    assert report["config"]["layout"] == "object"
    assert report["config"]["gt_boxes"] is True


def test_gt_boxes_pinhole_figures_by_hand(tmp_path: Path) -> None:
    """The fixture frame's Car (h 21.58 px, z 58.49 m) through Z = fy * 1.527 / h."""
    out = tmp_path / "eval.json"
    args = ("--data", FIXTURE, "--gt-boxes", "--distance", "pinhole", "--json", out, "-q")
    assert eval_cli(*args).exit_code == 0
    car = json.loads(out.read_text())["distance"]["Car"]
    z_hat = FY * KITTI_HEIGHTS["Car"].mean_m / (203.12 - 181.54)
    assert car["all"]["n"] == 1
    assert car["all"]["abs_rel"] == pytest.approx(abs(z_hat - 58.49) / 58.49, rel=1e-5)
    assert car["bins"]["40-80"]["n"] == 1 and car["bins"]["0-10"]["n"] == 0
    vehicle = json.loads(out.read_text())["distance"]["vehicle"]
    assert vehicle["all"]["n"] == 2  # the Car and the Truck


def test_max_depth_and_classes(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    args = ("--data", FIXTURE, "--gt-boxes", "--classes", "car,truck", "--max-depth", "60")
    assert eval_cli(*args, "--json", out, "-q").exit_code == 0
    report = json.loads(out.read_text())
    assert set(report["distance"]) == {"Car", "Truck", "vehicle"}
    assert report["distance"]["Truck"]["all"]["n"] == 0  # z 69.44 > 60
    assert report["distance"]["Car"]["all"]["n"] == 1


def test_readable_and_markdown_tables_are_printed() -> None:
    result = eval_cli("--data", FIXTURE, "--gt-boxes")
    assert result.exit_code == 0
    assert "Distance (fused) against the label's depth z" in result.stdout
    assert "| paper (published, its own test set) | - | 0.134 | 1.528 | 4.25 |" in result.stdout
    assert "| pinhole | 1 |" in result.stdout  # the paper's rule beside it, same boxes


def test_plots_are_written(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    result = eval_cli("--data", FIXTURE, "--gt-boxes", "--plots", tmp_path / "plots", "-q")
    assert result.exit_code == 0, result.output
    for name in ("distance_error.png", "abs_rel_per_bin.png"):
        image = cv2.imread(str(tmp_path / "plots" / name))
        assert image is not None and image.shape[0] > 100


def test_frame_without_objects_is_fine(tmp_path: Path) -> None:
    data = copy_fixture(tmp_path)
    (data / "label_2" / "000002.txt").write_text("")
    shutil.copy(KITTI_CALIB, data / "calib" / "000002.txt")
    result = evaluate(EvalConfig(data, gt_boxes=True))
    assert result.frames == 2
    assert result.distance("pinhole")["Car"]["all"]["n"] == 1


def test_tracking_layout_without_images(tmp_path: Path) -> None:
    data = tmp_path / "tracking"
    (data / "label_02").mkdir(parents=True)
    (data / "calib").mkdir()
    shutil.copy(KITTI_CALIB, data / "calib" / "0003.txt")
    lines = [
        f"0 1 {label('Car', (100, 150, 200, 220), 12.0)}",
        f"0 2 {label('Pedestrian', (500, 140, 530, 230), 9.0)}",
        f"2 1 {label('Car', (105, 152, 210, 225), 11.5)}",
    ]
    (data / "label_02" / "0003.txt").write_text("".join(lines))
    frames = kitti.labelled_frames(data)
    assert [f.key for f in frames] == ["0003/000000", "0003/000001", "0003/000002"]
    assert frames[0].track_ids == (1, 2) and frames[1].objects == []
    result = evaluate(EvalConfig(data, gt_boxes=True))
    assert result.layout == "tracking"
    assert result.distance("pinhole")["Car"]["all"]["n"] == 2
    assert result.distance("pinhole")["Pedestrian"]["all"]["n"] == 1


# ---------------------------------------------------------------------------------------------
# with a model: the fake model always finds the same boxes, so AP and matches are known


def synthetic_frame(tmp_path: Path) -> Path:
    """A 640x192 frame (network input 640x192, no letterbox padding) labelled so that the fake
    model's Car and Van boxes are exact hits, a Pedestrian is missed, and its low-score Truck
    box lies in a DontCare region."""
    data = tmp_path / "synthetic"
    for sub in ("image_2", "label_2", "calib"):
        (data / sub).mkdir(parents=True)
    cv2.imwrite(str(data / "image_2" / "000000.png"), np.full((192, 640, 3), 90, np.uint8))
    shutil.copy(KITTI_CALIB, data / "calib" / "000000.txt")
    (data / "label_2" / "000000.txt").write_text(
        label("Car", (240, 48, 400, 144), 20.0)
        + label("Van", (96, 96.0, 160, 134.4), 30.0)
        + label("Pedestrian", (10, 10, 30, 60), 10.0)
        + "DontCare -1 -1 -10 470.00 80.00 560.00 110.00 -1 -1 -1 -1000 -1000 -1000 -10\n"
    )
    return data


def test_ap_and_distance_on_known_detections(tmp_path: Path) -> None:
    model = write_fake_model(tmp_path / "fake.onnx")
    data = synthetic_frame(tmp_path)
    out = tmp_path / "eval.json"
    result = eval_cli("--data", data, "--model", model, "--distance", "pinhole", "--json", out)
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    det = report["detection"]
    assert det["Car"] == {"ap50": 1.0, "ap70": 1.0, "n_gt": 1}
    assert det["Van"]["ap50"] == 1.0
    assert det["Pedestrian"] == {"ap50": 0.0, "ap70": 0.0, "n_gt": 1}
    assert det["Truck"]["ap50"] is None and det["Truck"]["n_gt"] == 0  # nothing labelled
    assert det["vehicle"]["ap50"] == 1.0  # the Truck false positive is inside DontCare
    dist = report["distance"]
    assert dist["Car"]["all"]["n"] == 1 and dist["Van"]["all"]["n"] == 1
    assert dist["Pedestrian"]["all"]["n"] == 0  # missed: not in the distance figures
    z_hat = FY * KITTI_HEIGHTS["Car"].mean_m / 96.0
    assert dist["Car"]["all"]["abs_rel"] == pytest.approx(abs(z_hat - 20) / 20, rel=1e-4)
    assert "vehicle 2/2" in result.stdout and "Pedestrian 0/1" in result.stdout


def test_eval_with_a_real_export(random_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    result = eval_cli("--data", FIXTURE, "--model", random_model, "--json", out, "-q")
    assert result.exit_code == 0, result.output
    det = json.loads(out.read_text())["detection"]
    assert det["Car"]["n_gt"] == 1 and det["vehicle"]["n_gt"] == 2
    assert all(e["ap50"] is None or 0 <= e["ap50"] <= 1 for e in det.values())


def test_match_detections_is_one_to_one_by_score() -> None:
    truth = np.array([[0, 0, 10, 10], [20, 0, 30, 10]], float)
    dets = Detections(
        xyxy=np.array([[0, 0, 10, 10], [0, 0, 10, 11], [21, 0, 31, 10], [50, 0, 60, 10]]),
        score=np.array([0.5, 0.9, 0.7, 0.99]),
        class_id=np.zeros(4, np.int64),
        names=("Car",),
    )
    # The 0.9 box takes the first truth; the 0.5 duplicate is left over; the far box matches none.
    assert match_detections(dets, truth).tolist() == [1, 2]
    assert match_detections(dets, truth, iou=0.95).tolist() == [0, -1]


def test_vehicle_group_is_class_agnostic_and_van_is_not_a_car_miss() -> None:
    objects = [
        kitti.parse_label_line(label("Truck", (0, 0, 10, 10), 20), "x", 1),
        kitti.parse_label_line(label("Van", (20, 0, 30, 10), 20), "x", 2),
    ]
    # The model calls the truck a car and finds nothing at the van.
    found = Detections(np.array([[0, 0, 10, 10]]), np.array([0.8]), np.array([0]), FAKE_NAMES)
    ap = detection_ap([found], [objects], ("Car", "Van", "Truck", "vehicle"))
    assert ap["vehicle"]["ap50"] == pytest.approx(0.5)  # one of two vehicles found
    assert ap["Car"]["n_gt"] == 0 and ap["Car"]["ap50"] is None  # a Van is not a missed Car
    assert ap["Truck"]["ap50"] == 0.0  # the truck itself was not found as a truck


def test_vehicle_group_holds_only_the_classes_evaluated() -> None:
    # --classes Car: the vehicle group's AP counts cars, as its distances do; a truck is then
    # neither a miss nor, when found, a false positive
    objects = [
        kitti.parse_label_line(label("Car", (0, 0, 10, 10), 20), "x", 1),
        kitti.parse_label_line(label("Truck", (20, 0, 30, 10), 20), "x", 2),
    ]
    car = Detections(np.array([[0, 0, 10, 10]]), np.array([0.8]), np.array([0]), FAKE_NAMES)
    assert detection_ap([car], [objects], ("vehicle",))["vehicle"]["ap50"] == 0.5
    only_cars = detection_ap([car], [objects], ("vehicle",), classes=("Car", "Pedestrian"))
    assert only_cars["vehicle"] == {"ap50": 1.0, "ap70": 1.0, "n_gt": 1}
    both = Detections(np.array([[20, 0, 30, 10], [0, 0, 10, 10]]), np.array([0.9, 0.8]),
                      np.array([0, 0]), FAKE_NAMES)  # fmt: skip
    assert detection_ap([both], [objects], ("vehicle",), classes=("Car",))["vehicle"]["ap50"] == 1


def test_resampled_vehicle_ap_follows_the_groups_rules() -> None:
    objects = [
        kitti.parse_label_line(label("Truck", (0, 0, 10, 10), 20), "x", 1),
        kitti.parse_label_line(label("Van", (20, 0, 30, 10), 20), "x", 2),
    ]
    found = Detections(np.array([[0, 0, 10, 10]]), np.array([0.8]), np.array([0]), FAKE_NAMES)
    empty = Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64), FAKE_NAMES)
    frames = [found, empty]  # frame 0: truck found, van missed; frame 1: the van missed again
    labels = [objects, objects[1:]]
    got = resampled_detection_ap(frames, labels, "vehicle", np.array([[0, 1], [0, 0], [1, 1]]))
    # both frames: 1 of 3 found; frame 0 twice: 2 of 4; frame 1 twice: none of 2
    np.testing.assert_allclose(got["ap50"], [1 / 3, 0.5, 0.0])
    assert got["ap50"][0] == pytest.approx(
        detection_ap(frames, labels, ("vehicle",))["vehicle"]["ap50"]
    )


def test_coco_model_names_map_to_kitti_classes() -> None:
    objects = [kitti.parse_label_line(label("Car", (0, 0, 10, 10), 20), "x", 1)]
    found = Detections(
        np.array([[0, 0, 10, 10]]), np.array([0.8]), np.array([2]), ("person", "bicycle", "car")
    )
    ap = detection_ap([found], [objects], ("Car", "Van", "vehicle"))
    assert ap["Car"]["ap50"] == 1.0 and ap["vehicle"]["ap50"] == 1.0
    assert ap["Van"]["ap50"] is None  # no van class in COCO


def test_pinhole_in_eval_equals_the_detect_method(tmp_path: Path) -> None:
    result = evaluate(EvalConfig(FIXTURE, gt_boxes=True, classes=("Car",)))
    obj = next(o for o in kitti.read_labels(FIXTURE / "label_2" / "000001.txt") if o.type == "Car")
    dets = Detections(np.array([obj.bbox]), np.ones(1), np.zeros(1, np.int64), ("Car",))
    z = pinhole(dets, load_calib(KITTI_CALIB), (1242, 375)).depth_m[0]
    assert result.samples.pred_depth["pinhole"] == [pytest.approx(z)]


# ---------------------------------------------------------------------------------------------
# bad input: one line naming the file, exit status 2


def copy_fixture(tmp_path: Path) -> Path:
    data = tmp_path / "kitti"
    shutil.copytree(FIXTURE, data)
    return data


def assert_one_line_error(result: object, *fragments: str) -> None:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0]


def test_wrong_field_count(tmp_path: Path) -> None:
    data = copy_fixture(tmp_path)
    (data / "label_2" / "000001.txt").write_text("Car 0.00 0 1.85 387.63 181.54\n")
    assert_one_line_error(eval_cli("--data", data, "--gt-boxes"), "000001.txt", "line 1", "fields")


@pytest.mark.parametrize(
    ("line", "fragment"),
    [
        (label("car", (10, 10, 50, 40), 20.0), "type 'car' is not a KITTI type"),
        (label("Car", (50, 10, 10, 40), 20.0), "x2 < x1"),
    ],
)
def test_impossible_labels_are_refused(tmp_path: Path, line: str, fragment: str) -> None:
    """A lower-case type would be dropped from every count, a reversed box would score as a
    miss: both are errors naming the file and line, not figures."""
    data = copy_fixture(tmp_path)
    path = data / "label_2" / "000001.txt"
    path.write_text(path.read_text() + line)
    n = len(path.read_text().splitlines())
    assert_one_line_error(
        eval_cli("--data", data, "--gt-boxes"), "000001.txt", f"line {n}", fragment
    )


def test_a_label_of_another_image_size_is_refused(tmp_path: Path) -> None:
    model = write_fake_model(tmp_path / "fake.onnx")
    data = synthetic_frame(tmp_path)  # a 640x192 image
    path = data / "label_2" / "000000.txt"
    path.write_text(path.read_text() + label("Car", (900, 100, 1000, 150), 20.0))
    result = eval_cli("--data", data, "--model", model, "-q")  # -q: no progress bar
    assert_one_line_error(result, "000000.txt", "outside its 640x192 image")


def test_an_unwritable_report_fails_before_the_frames_run(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for flag, target in (("--json", blocker / "e.json"), ("--plots", blocker / "plots")):
        result = eval_cli("--data", FIXTURE, "--gt-boxes", flag, target)
        assert_one_line_error(result, "is a file, not a folder")
        assert "Distance" not in result.stdout  # refused before the evaluation


def test_label_without_calib(tmp_path: Path) -> None:
    data = copy_fixture(tmp_path)
    (data / "calib" / "000001.txt").unlink()
    assert_one_line_error(eval_cli("--data", data, "--gt-boxes"), "000001.txt", "no calib file")


def test_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "label_2").mkdir()
    assert_one_line_error(eval_cli("--data", tmp_path, "--gt-boxes"), "label_2", "no .txt label")


def test_neither_layout(tmp_path: Path) -> None:
    (tmp_path / "images").mkdir()
    assert_one_line_error(eval_cli("--data", tmp_path, "--gt-boxes"), "neither KITTI object")


def test_missing_images_with_a_model(tmp_path: Path) -> None:
    data = copy_fixture(tmp_path)
    (data / "image_2" / "000001.png").unlink()
    model = write_fake_model(tmp_path / "fake.onnx")
    assert_one_line_error(eval_cli("--data", data, "--model", model), "have no image")


def test_bad_tracking_line(tmp_path: Path) -> None:
    (tmp_path / "label_02").mkdir()
    (tmp_path / "calib").mkdir()
    shutil.copy(KITTI_CALIB, tmp_path / "calib" / "0000.txt")
    (tmp_path / "label_02" / "0000.txt").write_text(label("Car", (0, 0, 9, 9), 5))  # no frame
    assert_one_line_error(eval_cli("--data", tmp_path, "--gt-boxes"), "0000.txt", "17")


def test_model_and_gt_boxes_together(tmp_path: Path) -> None:
    model = write_fake_model(tmp_path / "fake.onnx")
    assert_one_line_error(eval_cli("--data", FIXTURE, "--gt-boxes", "--model", model), "--gt-boxes")


def test_config_needs_one_mode() -> None:
    with pytest.raises(MonodistError, match="one of a model, --pred, --pred-tracks or --gt-boxes"):
        EvalConfig(FIXTURE)


def _fake_model_tracking_run(
    tmp_path: Path, second: str, *extra: str, rows: np.ndarray = FAKE_ROWS
) -> tuple[dict, Result]:
    """4 frames labelled with a Car and, where the fake model finds its Van, a `second` label;
    monodist eval of the fake model (its `rows`) on them: (the JSON report, the CLI result)."""
    data = tmp_path / "tracking"
    (data / "image_02" / "0001").mkdir(parents=True)
    (data / "label_02").mkdir()
    (data / "calib").mkdir()
    shutil.copy(KITTI_CALIB, data / "calib" / "0001.txt")
    lines = []
    for k in range(4):
        image = data / "image_02" / "0001" / f"{k:06d}.png"
        cv2.imwrite(str(image), np.full((192, 640, 3), 90, np.uint8))
        lines.append(f"{k} 0 {label('Car', (240, 48, 400, 144), 20.0)}")
        lines.append(f"{k} 1 {label(second, (96, 96.0, 160, 134.4), 30.0)}")
    (data / "label_02" / "0001.txt").write_text("".join(lines))
    model = write_fake_model(tmp_path / "fake.onnx", rows)
    out = tmp_path / "eval.json"
    result = eval_cli(
        "--data", data, "--model", model, "--classes", "car,van", "--json", out, *extra
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return json.loads(out.read_text()), result


def test_tracking_layout_with_images_and_a_model(tmp_path: Path) -> None:
    """The fake model finds the same Car and Van in each of 4 frames: one track each."""
    report, result = _fake_model_tracking_run(tmp_path, "Van")
    assert report["detection"]["Car"]["ap50"] == 1.0
    car = report["tracking"]["Car"]
    assert car["id_switches"] == 0 and car["n_gt"] == 4
    assert car["mota"] == pytest.approx(0.75)  # the first frame's box has no confirmed track yet
    assert report["distance_smoothed"]["Car"]["all"]["n"] == 3
    assert "Tracking (labelled tracks" in result.stdout
    assert "ap50_interval" not in report["detection"]["Car"] and "mota_interval" not in car
    assert "idf1_interval" not in car


def test_tracks_are_scored_on_the_boxes_detect_gives(tmp_path: Path) -> None:
    """A second box on the Car (IoU 0.52 with the first, score 0.7): AP ranks the boxes of NMS
    0.6, which keeps it (a false positive below the true one: AP50 still 1); the tracks are
    those of detect's NMS 0.45, which drops it. At --iou 0.6 it starts a false track."""
    duplicate = [0.58, 0.50, 0.25, 0.50, 0.7, 1, 0, 0, 0, 0]
    rows = np.vstack([FAKE_ROWS, np.array([duplicate], np.float32)])
    report, _ = _fake_model_tracking_run(tmp_path / "a", "Van", rows=rows)
    assert report["detection"]["Car"]["ap50"] == 1.0
    assert report["tracking"]["Car"]["mota"] == pytest.approx(0.75)  # as without the duplicate
    assert report["config"]["iou"] == 0.45
    report, _ = _fake_model_tracking_run(tmp_path / "b", "Van", "--iou", "0.6", rows=rows)
    assert report["detection"]["Car"]["ap50"] == 1.0
    # frame 0: no confirmed track (a miss); frames 1-3: the duplicate's track is a false one
    assert report["tracking"]["Car"]["mota"] == pytest.approx(1 - (1 + 3) / 4)


def test_intervals_need_more_frames_than_one_block(tmp_path: Path) -> None:
    """--intervals on a 4-frame sequence: one block of 10 frames would hold the whole sequence,
    the same frames in every resample, so there is no interval to give."""
    report, result = _fake_model_tracking_run(tmp_path, "Van", "--intervals")
    assert report["detection"]["Car"]["ap50_interval"] is None
    car = report["tracking"]["Car"]
    assert car["mota_interval"] is None and car["idf1_interval"] is None
    assert "AP50 95 %" in result.stdout and "Car MOTA -, IDF1 -" in result.stdout


def test_intervals_on_object_frames(tmp_path: Path) -> None:
    data, out = tmp_path / "object", tmp_path / "eval.json"
    for sub in ("image_2", "label_2", "calib"):  # the fixture's frame three times
        (source,) = (FIXTURE / sub).iterdir()
        for frame in ("000001", "000002", "000003"):
            (data / sub).mkdir(parents=True, exist_ok=True)
            shutil.copy(source, data / sub / f"{frame}{source.suffix}")
    model = write_fake_model(tmp_path / "fake.onnx")
    result = eval_cli("--data", data, "--model", model, "--intervals", "--json", out)
    assert result.exit_code == 0, result.output
    detection = json.loads(out.read_text())["detection"]
    for entry in detection.values():
        if entry["ap50"] is None:
            assert entry["ap50_interval"] is None
        else:  # three equal frames: every resample is the same AP
            assert entry["ap50_interval"] == pytest.approx([entry["ap50"]] * 2)
    assert any(entry["ap50"] is not None for entry in detection.values())


def test_tracking_does_not_score_a_track_on_a_dontcare_region(tmp_path: Path) -> None:
    """The Van the fake model tracks lies on a DontCare region: not a false track (KITTI's rule,
    and the AP's), so the vehicle group scores as its one labelled car."""
    report, _ = _fake_model_tracking_run(tmp_path, "DontCare")
    vehicle = report["tracking"]["vehicle"]
    assert vehicle["n_gt"] == 4
    assert vehicle["mota"] == pytest.approx(0.75)  # scored as a false track: 0.0
    assert vehicle["idf1"] == pytest.approx(2 * 3 / (4 + 3))  # the car's 3 confirmed frames
