"""The shipped default detector: `monodist detect` without --model finds the car ahead in a
KITTI example frame at a plausible distance (the label's z within 20 %)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from monodist import kitti
from monodist.ap import box_iou
from monodist.cli import app
from monodist.detector import default_model_path

EXAMPLES = Path(__file__).parents[1] / "examples" / "kitti"


def test_default_model_is_installed() -> None:
    path = default_model_path()
    assert path is not None and path.is_file() and path.stat().st_size > 1_000_000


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
