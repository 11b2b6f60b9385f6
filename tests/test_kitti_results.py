"""KITTI result files: `detect --save-labels kitti` round-trips through the KITTI label parser,
and `eval --pred` of those files equals `eval --model` on the same frames."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from monodist import kitti
from monodist.cli import app
from monodist.detections import Detections
from monodist.io.kitti_results import read_results, to_result_objects

runner = CliRunner()
VAL = Path(__file__).parent / "data" / "kitti_val"  # 2 frames of a drive the model never saw


def cli(*args: object) -> object:
    return runner.invoke(app, [*map(str, args)])


def test_detections_round_trip_through_the_kitti_label_parser(tmp_path: Path) -> None:
    dets = Detections(
        xyxy=[[100, 150, 200, 230], [300, 120, 340, 140], [10, 10, 20, 30], [5, 5, 9, 9]],
        score=[0.9, 0.5, 0.3, 0.2],
        class_id=[0, 1, 2, 0],
        names=("car", "bus", "traffic light"),
        depth_m=[12.0, 40.0, np.nan, 30.0],
        lateral_m=[-2.0, 5.0, np.nan, 1.0],
        distance_m=[
            math.sqrt(12**2 + 2**2 + 1.6**2),
            math.sqrt(40**2 + 5**2 + 1.0**2),
            np.nan,
            math.sqrt(30**2 + 1 + 0.5**2),
        ],
    )
    objects = to_result_objects(dets, cy=10.0)  # the last box's bottom (9) is above cy
    path = tmp_path / "000000.txt"
    kitti.write_labels(path, objects)
    parsed = kitti.read_labels(path, any_type=True)  # the project's own parser takes every line
    assert [o.type for o in parsed] == ["Car", "Truck", "traffic_light", "Car"]
    assert all(len(line.split()) == 16 for line in path.read_text().splitlines())
    car = parsed[0]
    assert (car.truncated, car.occluded, car.rotation_y) == (-1, -1, -10)
    assert car.dimensions == (1.53, 1.63, 3.89) and car.location == (-2.0, 1.6, 12.0)
    assert car.alpha == pytest.approx(-math.atan2(-2.0, 12.0), abs=0.01)
    assert parsed[3].location[1] == pytest.approx(-0.5)  # above the optical axis: y < 0
    assert parsed[2].location == (-1000, -1000, -1000)  # no distance: KITTI's "not given"
    back = read_results(path)  # the unknown class is left out
    assert len(back) == 3 and back.names[back.class_id[1]] == "Truck"
    np.testing.assert_allclose(back.xyxy, dets.xyxy[[0, 1, 3]], atol=0.005)
    np.testing.assert_allclose(back.score, [0.9, 0.5, 0.2], atol=5e-5)
    np.testing.assert_allclose(back.depth_m, [12, 40, 30], atol=0.005)
    np.testing.assert_allclose(back.distance_m, dets.distance_m[[0, 1, 3]], atol=0.01)


def test_eval_pred_of_saved_labels_equals_eval_model(tmp_path: Path) -> None:
    out = tmp_path / "run"
    # AP needs every box with its score: the thresholds eval runs the model at
    thresholds = ("--conf", "0.001", "--iou", "0.6")
    saved = cli("detect", VAL / "image_2", "--calib", VAL / "calib", *thresholds,
                "--save-labels", "kitti", "--no-frames", "--out", out, "-q")  # fmt: skip
    assert saved.exit_code == 0, saved.output
    labels = out / "labels" / "image_2"
    assert sorted(p.name for p in labels.iterdir()) == ["000846.txt", "001206.txt"]
    by_model, by_pred = tmp_path / "model.json", tmp_path / "pred.json"
    # its distances on the boxes of the saved labels' NMS (eval's default is detect's 0.45)
    assert cli("eval", "--data", VAL, "--iou", "0.6", "--json", by_model, "-q").exit_code == 0
    result = cli("eval", "--data", VAL, "--pred", labels, "--json", by_pred, "-q")
    assert result.exit_code == 0, result.output
    model, pred = json.loads(by_model.read_text()), json.loads(by_pred.read_text())
    for group, entry in model["detection"].items():
        for key in ("ap50", "ap70"):
            assert pred["detection"][group][key] == pytest.approx(entry[key], abs=0.005), group
    for key in ("n", "abs_rel", "rmse", "delta1"):  # the same boxes, distances rounded to cm
        got, want = pred["distance"]["Car"]["all"][key], model["distance"]["Car"]["all"][key]
        assert got == pytest.approx(want, rel=1e-3, abs=1e-3), key
    assert pred["config"]["distance"] == "pred" and pred["config"]["pred"] == str(labels)
    # result files need no pixels: the same figures from labels and calib files alone
    bare = tmp_path / "no_images"
    shutil.copytree(VAL, bare, ignore=shutil.ignore_patterns("image_2"))
    bare_json = tmp_path / "bare.json"
    result = cli("eval", "--data", bare, "--pred", labels, "--json", bare_json, "-q")
    assert result.exit_code == 0, result.output
    assert json.loads(bare_json.read_text())["detection"] == pred["detection"]


def test_frames_without_boxes_get_an_empty_file(tmp_path: Path) -> None:
    out = tmp_path / "run"
    image = VAL / "image_2" / "000846.png"
    result = cli("detect", image, "--calib", VAL / "calib", "--conf", "1.0",
                 "--save-labels", "kitti", "--no-frames", "--out", out, "-q")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert (out / "labels" / "000846" / "000846.txt").read_text() == ""


def test_images_of_one_stem_do_not_overwrite_each_others_file(tmp_path: Path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    shutil.copy(VAL / "image_2" / "000846.png", folder / "000846.png")
    shutil.copy(VAL / "image_2" / "001206.png", folder / "000846.jpg")  # PNG bytes, .jpg name
    out = tmp_path / "run"
    result = cli("detect", folder, "--calib", VAL / "calib" / "000846.txt", "--save-labels",
                 "kitti", "--no-frames", "--out", out, "-q")  # fmt: skip
    assert result.exit_code == 0, result.output
    files = sorted((out / "labels" / "frames").iterdir())
    assert [p.name for p in files] == ["000846.txt", "000846_000001.txt"]
    assert files[0].read_text() != files[1].read_text()


@pytest.mark.parametrize(
    ("damage", "words"),
    [
        ("missing", "no result file for 1 labelled frames (first: 001206.txt)"),
        ("extra", "1 result files name no labelled frame (first: 999999.txt)"),
        ("bad line", "000846.txt: line 1 has 3 fields"),
        ("no score", "000846.txt: line 1 has no score"),
    ],
)
def test_bad_result_folders_are_one_line(tmp_path: Path, damage: str, words: str) -> None:
    pred = tmp_path / "pred"
    pred.mkdir()
    line = "Car -1 -1 0 10 10 50 50 1.5 1.6 3.9 1 1.6 20 -10"
    (pred / "000846.txt").write_text(line + " 0.9\n")
    (pred / "001206.txt").write_text("")
    if damage == "missing":
        (pred / "001206.txt").unlink()
    elif damage == "extra":
        shutil.copy(pred / "000846.txt", pred / "999999.txt")
    elif damage == "bad line":
        (pred / "000846.txt").write_text("Car 1 2\n")
    else:
        (pred / "000846.txt").write_text(line + "\n")
    result = cli("eval", "--data", VAL, "--pred", pred)
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], lines


def test_batch_saves_labels_per_input(tmp_path: Path) -> None:
    root = tmp_path / "archive" / "cam"
    shutil.copytree(VAL / "image_2", root / "stills")
    shutil.copy(VAL / "calib" / "000846.txt", root / "calib.txt")
    out = tmp_path / "out"
    result = cli("batch", tmp_path / "archive", "--out", out, "--workers", "1",
                 "--save-labels", "kitti", "-q")  # fmt: skip
    assert result.exit_code == 0, result.output
    labels = out / "cam" / "stills" / "labels" / "stills"
    assert sorted(p.name for p in labels.iterdir()) == ["000846.txt", "001206.txt"]
    assert all(len(kitti.read_labels(p)) > 0 for p in labels.iterdir())
    assert not list(out.rglob("*.partial"))
