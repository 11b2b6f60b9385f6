"""The shipped default detector: `monodist detect` without --model finds the car ahead in a
KITTI example frame at a plausible distance (the label's z within 20 %)."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
from typer.testing import CliRunner

from monodist import kitti
from monodist.ap import box_iou
from monodist.cli import app
from monodist.detector import OnnxDetector, default_model_path, int8_loss_of

EXAMPLES = Path(__file__).parents[1] / "examples" / "kitti"


def test_default_model_is_installed() -> None:
    path = default_model_path()
    assert path is not None and path.is_file() and path.stat().st_size > 1_000_000


def test_shipped_int8_copy_records_what_it_loses_to_fp32() -> None:
    # `--precision auto` decides from this: the loss must have been measured when shipping
    int8 = default_model_path("int8")
    assert int8 is not None
    loss = int8_loss_of(int8)
    assert loss is not None and all(-0.2 < v < 0.2 for v in loss)


def test_detect_without_model_finds_the_car_ahead(tmp_path: Path) -> None:
    image = EXAMPLES / "image_2" / "000008.png"
    args = [str(image), "--calib", str(EXAMPLES / "calib" / "000008.txt"), "--no-frames"]
    result = CliRunner().invoke(app, ["detect", *args, "--out", str(tmp_path), "-q"])
    assert result.exit_code == 0, result.output
    with (tmp_path / "detections.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["class"] == "Car"]
    found = np.array([[float(r[k]) for k in ("x1", "y1", "x2", "y2")] for r in rows])
    # the car ahead in the lane: (597.6, 176.2)-(720.9, 261.1), z 14.44 m, not cut by the border
    car = next(
        o for o in kitti.read_labels(EXAMPLES / "label_2" / "000008.txt")
        if o.type == "Car" and abs(o.location[2] - 14.44) < 0.01
    )  # fmt: skip
    iou = box_iou(np.array([car.bbox]), found)[0]
    assert iou.max() >= 0.5, f"no Car box overlaps the labelled one: {rows}"
    depth = float(rows[int(iou.argmax())]["depth_m"])
    assert abs(depth - car.location[2]) <= 0.2 * car.location[2]


VAL_FRAMES = Path(__file__).parent / "data" / "kitti_val"


def test_default_model_finds_the_cars_of_a_drive_it_never_saw() -> None:
    """Frames of two validation drives (no training input came from them): every fully visible
    car and van (KITTI occlusion 0, not cut by the image border) 25 px or taller is found at
    IoU >= 0.5 (the first default model, trained on 13 frames, missed one of these three)."""
    detector = OnnxDetector(default_model_path(), threads=2)
    found, total = 0, 0
    for frame_id in ("000846", "001206"):
        image = cv2.imread(str(VAL_FRAMES / "image_2" / f"{frame_id}.png"))
        boxes = detector(image)
        cars = [
            o.bbox for o in kitti.read_labels(VAL_FRAMES / "label_2" / f"{frame_id}.txt")
            if o.type in ("Car", "Van") and o.occluded == 0 and o.truncated == 0
            and o.bbox[3] - o.bbox[1] >= 25
        ]  # fmt: skip
        iou = box_iou(np.array(cars), boxes.xyxy)
        found += int((iou.max(axis=1) >= 0.5).sum()) if iou.size else 0
        total += len(cars)
    assert total == 3 and found == total, f"{found} of {total} cars found"
