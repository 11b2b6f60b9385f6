"""The pinhole distance method against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from monodist.camera import Intrinsics
from monodist.detections import Detections
from monodist.distance import (
    KITTI_HEIGHTS,
    available_methods,
    get_method,
    height_prior,
    pinhole,
)
from monodist.errors import MonodistError

K = Intrinsics(fx=710.0, fy=700.0, cx=600.0, cy=180.0)
FRAME = (1242, 375)


def dets(boxes: list[list[float]], class_id: list[int], names: tuple[str, ...]) -> Detections:
    return Detections(np.array(boxes, np.float32), np.full(len(boxes), 0.9), class_id, names)


def test_pinhole_matches_hand_computation() -> None:
    # A car 100 px tall whose bottom centre is at (700, 280).
    out = pinhole(dets([[650, 180, 750, 280]], [0], ("car",)), K, FRAME)
    z = 700 * 1.527 / 100  # 10.689 m
    x = (700 - 600) * z / 710
    y = (280 - 180) * z / 700
    np.testing.assert_allclose(out.depth_m, [z], rtol=1e-6)
    np.testing.assert_allclose(out.lateral_m, [x], rtol=1e-6)
    np.testing.assert_allclose(out.distance_m, [math.sqrt(x * x + y * y + z * z)], rtol=1e-6)
    # the std is the one of the calibrated 90 % interval around it (monodist.depth.interval)
    lo, hi = float(out.depth_lo_m[0]), float(out.depth_hi_m[0])
    assert lo <= out.depth_m[0] < hi
    np.testing.assert_allclose(out.depth_std_m, [z * math.log(hi / lo) / (2 * 1.6449)], rtol=1e-4)
    assert out.method == "pinhole" and not out.truncated[0]


def test_depth_scales_with_class_height() -> None:
    boxes = [[100, 100, 150, 200]] * 3
    out = pinhole(dets(boxes, [0, 1, 2], ("Truck", "PERSON", "motorbike")), K, FRAME)
    expected = [700 * KITTI_HEIGHTS[c].mean_m / 100 for c in ("Truck", "Pedestrian", "Cyclist")]
    np.testing.assert_allclose(out.depth_m, expected, rtol=1e-6)


def test_border_boxes_are_truncated_with_wider_std() -> None:
    boxes = [[0, 100, 80, 200], [500, 300, 600, 374], [500, 100, 600, 200], [1239.5, 10, 1240, 20]]
    out = pinhole(dets(boxes, [0, 0, 0, 0], ("car",)), K, FRAME)
    assert out.truncated.tolist() == [True, True, False, True]
    # a cut box gets the wide interval it deserves: wider, relative to its depth, than a whole
    # box, and with a std to match (what the tracker weighs it by)
    width = (out.depth_hi_m - out.depth_lo_m) / out.depth_m
    rel = out.depth_std_m / out.depth_m
    assert min(width[[0, 1, 3]]) > width[2] and min(rel[[0, 1, 3]]) > rel[2]
    assert min(width[[0, 1]]) > 1.5 * width[2]  # near cut boxes: far wider


def test_existing_truncated_flag_is_kept() -> None:
    d = dets([[500, 100, 600, 200]], [0], ("car",)).with_fields(truncated=np.array([True]))
    assert pinhole(d, K, FRAME).truncated.tolist() == [True]


def test_classes_without_prior_get_nan() -> None:
    boxes = [[10, 10, 50, 50], [500, 100, 600, 200]]
    out = pinhole(dets(boxes, [0, 1], ("traffic light", "car")), K, FRAME)
    assert np.isnan([out.distance_m[0], out.depth_m[0], out.lateral_m[0], out.depth_std_m[0]]).all()
    assert np.isfinite(out.distance_m[1])
    assert out.truncated.tolist() == [False, False]


def test_zero_height_box_gets_nan() -> None:
    out = pinhole(dets([[500, 100, 600, 100]], [0], ("car",)), K, FRAME)
    assert np.isnan(out.depth_m[0])


def test_empty_detections() -> None:
    out = pinhole(Detections.empty(("car",)), K, FRAME)
    assert len(out) == 0 and out.method == "pinhole" and out.depth_m.shape == (0,)


def test_data_is_carried() -> None:
    d = dets([[500, 100, 600, 200]], [0], ("car",)).with_data(track_id=np.array([7]))
    assert pinhole(d, K, FRAME).data["track_id"].tolist() == [7]


def test_aliases_and_registry() -> None:
    assert height_prior("Bus") is KITTI_HEIGHTS["Truck"]
    assert height_prior("Person_sitting") is KITTI_HEIGHTS["Person_sitting"]
    assert height_prior("bicycle") is KITTI_HEIGHTS["Cyclist"]
    assert height_prior("stop sign") is None
    assert get_method("pinhole") is pinhole and "pinhole" in available_methods()
    with pytest.raises(MonodistError, match=r"unknown distance method 'sonar'.*pinhole"):
        get_method("sonar")
