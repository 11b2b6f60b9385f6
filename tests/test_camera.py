"""Intrinsics, every calibration format, per-frame resolution and undistortion.

Fixtures in tests/data/calib/ are real calibration files (KITTI: CC BY-NC-SA 3.0, Geiger et al.
CVPR 2012; see the README there). Bad inputs are small files written to tmp_path.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from monodist.camera import (
    HFOV_RANGE_DEG,
    MAX_DIST_COEFF,
    MAX_FOCAL_PX,
    MAX_PIXELS,
    MIN_FOCAL_PX,
    CalibrationSource,
    Intrinsics,
    IntrinsicsError,
    Undistorter,
    load_calib,
)
from monodist.errors import MonodistError

DATA = Path(__file__).parent / "data" / "calib"
OBJECT = DATA / "object_000001.txt"
TRACKING = DATA / "tracking_0001.txt"
RAW = DATA / "raw_2011_10_03_calib_cam_to_cam.txt"
ONE_LINE_4X4 = DATA / "p2_4x4_one_line_000008.txt"
UDACITY = DATA / "udacity_highway_1280x720.intrinsics.json"
NUSCENES = DATA / "nuscenes_800x450.intrinsics.json"

# P2 of KITTI object frames from the 2011_09_26 recordings (object 000001, tracking 0001, 000008).
KITTI_P2 = (721.5377, 721.5377, 609.5593, 172.854)


def _pinhole(intr: Intrinsics) -> tuple[float, float, float, float]:
    return intr.fx, intr.fy, intr.cx, intr.cy


def _write(tmp_path: Path, text: str, name: str = "calib.txt") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _p_line(key: str, fx: float, fy: float, cx: float, cy: float, colon: bool = True) -> str:
    values = [fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0]
    return f"{key}{':' if colon else ''} " + " ".join(f"{v:.6e}" for v in values)


# ---------------------------------------------------------------------------------------------
# Real formats


@pytest.mark.parametrize("path", [OBJECT, TRACKING, ONE_LINE_4X4], ids=lambda p: p.name)
def test_kitti_p2_files(path: Path) -> None:
    intr = load_calib(path)
    assert _pinhole(intr) == pytest.approx(KITTI_P2, abs=1e-9)
    assert intr.image_size is None  # KITTI object/tracking calib does not say the image size
    assert intr.dist_coeffs == ()


def test_object_and_tracking_name_the_matrix_used() -> None:
    assert load_calib(OBJECT).source == "object_000001.txt:P2"
    assert load_calib(TRACKING, "P3").source == "tracking_0001.txt:P3"


def test_raw_cam_to_cam_rectified() -> None:
    intr = load_calib(RAW)  # P2 -> P_rect_02
    assert _pinhole(intr) == pytest.approx((718.856, 718.856, 607.1928, 185.2157), abs=1e-9)
    assert intr.image_size == (1241, 376)  # from S_rect_02
    assert intr.dist_coeffs == ()  # D_02 belongs to the unrectified image
    assert intr.source.endswith(":P_rect_02")
    assert load_calib(RAW, "P_rect_02") == intr


def test_raw_cam_to_cam_unrectified_k() -> None:
    intr = load_calib(RAW, "K_00")
    assert _pinhole(intr) == pytest.approx((979.92, 974.1183, 690.0, 248.6443), abs=1e-9)
    assert intr.image_size == (1392, 512)  # S_00
    assert intr.dist_coeffs == pytest.approx(
        (-0.3745594, 0.2049385, 0.001110145, 0.001379375, -0.07084798)
    )


def test_camera_selection_picks_the_right_matrix(tmp_path: Path) -> None:
    # The real object calib has the same K in P0..P3 (only the baselines differ), so use distinct
    # values to prove which line is read.
    lines = [_p_line(f"P{i}", 700 + i, 710 + i, 600 + i, 170 + i) for i in range(4)]
    path = _write(tmp_path, "\n".join(lines) + "\n")
    for i in range(4):
        assert _pinhole(load_calib(path, f"P{i}")) == pytest.approx(
            (700 + i, 710 + i, 600 + i, 170 + i)
        )
    assert load_calib(OBJECT, "P0").source.endswith(":P0")
    assert load_calib(RAW, "P0").source.endswith(":P_rect_00")


def test_udacity_json_with_distortion() -> None:
    intr = load_calib(UDACITY)
    assert intr.fx == pytest.approx(1156.4576003415962)
    assert intr.fy == pytest.approx(1151.2672601815723)
    assert intr.cx == pytest.approx(671.319659966807)
    assert intr.cy == pytest.approx(389.21672507656734)
    assert intr.image_size == (1280, 720)
    assert len(intr.dist_coeffs) == 5
    assert intr.dist_coeffs[0] == pytest.approx(-0.246670492926104)
    assert intr.has_distortion


def test_nuscenes_json() -> None:
    intr = load_calib(NUSCENES)
    assert _pinhole(intr) == (633.0, 633.0, 400.0, 225.0)
    assert intr.image_size == (800, 450)
    assert not intr.has_distortion


def test_bare_twelve_numbers(tmp_path: Path) -> None:
    path = _write(tmp_path, _p_line("", *KITTI_P2, colon=False).strip() + "\n")
    assert _pinhole(load_calib(path)) == pytest.approx(KITTI_P2)


def test_bare_projection_is_normalised_by_scale(tmp_path: Path) -> None:
    p = np.array([[721.5377, 0, 609.5593, 44.8], [0, 721.5377, 172.854, 0.2], [0, 0, 1, 0.003]])
    path = _write(tmp_path, " ".join(map(str, (2.0 * p).ravel())))
    assert _pinhole(load_calib(path)) == pytest.approx(KITTI_P2)


def test_a_skewed_matrix_is_warned_about(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Skew is not modelled: a camera matrix whose skew moves edge points by a pixel or more is
    loaded with one warning naming the file; a negligible skew (rounding) says nothing."""
    k = np.array([[1000.0, 4.0, 640.0], [0, 1000.0, 360.0], [0, 0, 1]])  # 1.44 px at the top
    with caplog.at_level(logging.WARNING, logger="monodist.camera"):
        assert _pinhole(load_calib(_write(tmp_path, " ".join(map(str, k.ravel()))))) == (
            1000.0, 1000.0, 640.0, 360.0
        )  # fmt: skip
        [record] = caplog.records
        k[0, 1] = 0.001
        load_calib(_write(tmp_path, " ".join(map(str, k.ravel()))))
    assert "has skew 4 px" in record.getMessage() and "1.4 px" in record.getMessage()
    assert len(caplog.records) == 1


def test_opencv_yaml_written_by_filestorage(tmp_path: Path) -> None:
    path = tmp_path / "camera.yaml"
    k = np.array([[1000.0, 0, 640.5], [0, 1001.0, 360.25], [0, 0, 1]])
    dist = np.array([[-0.2, 0.05, 0.001, -0.002, 0.0]])
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", k)
    fs.write("distortion_coefficients", dist)
    fs.release()
    assert "!!opencv-matrix" in path.read_text()
    intr = load_calib(path)
    assert _pinhole(intr) == (1000.0, 1001.0, 640.5, 360.25)
    assert intr.image_size == (1280, 720)
    assert intr.dist_coeffs == pytest.approx(tuple(dist.ravel()))


def test_opencv_json_and_xml_written_by_filestorage(tmp_path: Path) -> None:
    k = np.array([[800.0, 0, 400], [0, 790.0, 225], [0, 0, 1]])
    for name in ("camera.json", "camera.xml"):
        fs = cv2.FileStorage(str(tmp_path / name), cv2.FILE_STORAGE_WRITE)
        fs.write("K", k)
        fs.release()
        assert _pinhole(load_calib(tmp_path / name)) == (800.0, 790.0, 400.0, 225.0)


def test_ros_camera_info_yaml(tmp_path: Path) -> None:
    text = (
        "image_width: 640\nimage_height: 480\ncamera_name: front\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n"
        "  data: [600.5, 0, 320.1, 0, 601.2, 240.3, 0, 0, 1]\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.1, 0.02, 0, 0, 0]\n"
    )
    intr = load_calib(_write(tmp_path, text, "front.yaml"))
    assert _pinhole(intr) == (600.5, 601.2, 320.1, 240.3)
    assert intr.image_size == (640, 480)
    assert intr.dist_coeffs == (-0.1, 0.02, 0.0, 0.0, 0.0)


def test_json_variants(tmp_path: Path) -> None:
    flat = {"camera_matrix": [900, 0, 480, 0, 905, 270, 0, 0, 1], "image_width": 960}
    flat["image_height"] = 540
    intr = load_calib(_write(tmp_path, json.dumps(flat), "a.json"))
    assert (_pinhole(intr), intr.image_size) == ((900, 905, 480, 270), (960, 540))
    opencv = {"K": {"rows": 3, "cols": 3, "data": [900, 0, 480, 0, 905, 270, 0, 0, 1]}}
    opencv["D"] = [0.1, 0.0, 0.0, 0.0]
    intr = load_calib(_write(tmp_path, json.dumps(opencv), "b.json"))
    assert (_pinhole(intr), intr.dist_coeffs) == ((900, 905, 480, 270), (0.1, 0.0, 0.0, 0.0))


def test_ros2_and_flat_width_height_give_the_image_size(tmp_path: Path) -> None:
    # ROS 2 CameraInfo names the size width/height (ROS 1: image_width/height); without it a
    # calibration of another resolution would not be rescaled to the frames
    ros2 = "height: 480\nwidth: 640\nk: [600.5, 0, 320.1, 0, 601.2, 240.3, 0, 0, 1]\n"
    intr = load_calib(_write(tmp_path, ros2, "ros2.yaml"))
    assert intr.image_size == (640, 480)
    flat = {"fx": 900, "fy": 905, "cx": 480, "cy": 270, "width": 960, "height": 540}
    intr = load_calib(_write(tmp_path, json.dumps(flat), "flat.json"))
    assert (_pinhole(intr), intr.image_size) == ((900, 905, 480, 270), (960, 540))
    assert _pinhole(intr.scaled_to(1920, 1080)) == (1800, 1810, 960.5, 540.5)  # pixel centres


def test_format_is_detected_by_content_not_extension(tmp_path: Path) -> None:
    shutil.copy(UDACITY, tmp_path / "calib.txt")
    shutil.copy(OBJECT, tmp_path / "calib.json")
    assert load_calib(tmp_path / "calib.txt") == replace(load_calib(UDACITY), source="calib.txt:K")
    assert _pinhole(load_calib(tmp_path / "calib.json")) == pytest.approx(KITTI_P2)


# ---------------------------------------------------------------------------------------------
# Bad inputs: one MonodistError naming the file, one line


K9 = "700, 0, 640, 0, 700, 360, 0, 0, 1"  # a plausible 3x3 camera matrix, row-major
BAD_FILES = {
    "empty": ("   \n\n", "empty"),
    "missing_camera": (_p_line("P0", 700, 700, 600, 170) + "\nR0_rect: 1 0 0 0 1 0 0 0 1\n", "P0"),
    "wrong_count_kitti": ("P2: 721.5 0 609.5 0 0 721.5 172.8 0 0 0 1\n", "11 values, expected 12"),
    "wrong_count_bare": ("721.5 0 609.5 0 0 721.5 172.8 0 0 0 1\n", "found 11"),
    "non_numeric": ("P2: 721.5 0 609.5 0 0 abc 172.8 0 0 0 1 0\n", "non-numeric value 'abc'"),
    "nan": ("P2: 721.5 0 609.5 0 0 nan 172.8 0 0 0 1 0\n", "non-finite"),
    "inf_bare": ("721.5 0 609.5 0 0 inf 172.8 0 0 0 1 0\n", "non-finite"),
    "zero_focal": ("P2: 0 0 609.5 0 0 721.5 172.8 0 0 0 1 0\n", "focal lengths must be positive"),
    "negative_focal_json": (
        '{"K": [[-700, 0, 640], [0, 700, 360], [0, 0, 1]]}',
        "focal lengths must be positive",
    ),
    "unknown_format": ("hello, this is not a calibration\n", "unknown calibration format"),
    "json_without_k": ('{"focal": 700}', "no camera matrix"),
    "json_wrong_count": ('{"K": [700, 0, 640, 0, 700, 360, 0, 0]}', "8 values, expected 9"),
    "json_invalid": ('{"K": [700, 0, 640,', "invalid JSON"),
    "json_non_numeric": ('{"K": [700, 0, 640, 0, "x", 360, 0, 0, 1]}', "non-numeric"),
    "json_nan": ('{"K": [700, 0, 640, 0, NaN, 360, 0, 0, 1]}', "non-finite"),
    "rotated_projection": ("P2: 700 0 600 0 0 700 170 0 0.5 0 0.8 0\n", "not a pinhole"),
    "bad_dist_count": ('{"K": [700, 0, 640, 0, 700, 360, 0, 0, 1], "D": [0.1, 0.2, 0.3]}', "4, 5"),
    "fisheye_model": (
        '{"K": [700, 0, 640, 0, 700, 360, 0, 0, 1], "distortion_model": "equidistant"}',
        "not supported",
    ),
    "rows_cols_mismatch": (
        '{"K": {"rows": 3, "cols": 4, "data": [1, 0, 0, 0, 1, 0, 0, 0, 1]}}',
        "3x4",
    ),
    "bad_image_size": ('{"K": [700, 0, 640, 0, 700, 360, 0, 0, 1], "image_size": [0, 5]}', "size"),
    # Hostile input: absurd but finite numbers, numbers too long for a float or not written as
    # numbers are, duplicated keys (which value holds?), deep nesting.
    "absurd_focal": ("P2: 1e9 0 609.5 0 0 1e9 172.8 0 0 0 1 0\n", "fx=1e+09 px is implausible"),
    "sub_pixel_focal": ('{"fx": 0.5, "fy": 0.5, "cx": 2, "cy": 2}', "fx=0.5 px is implausible"),
    "absurd_principal_point": ("700 0 5e6 0 700 360 0 0 1\n", "principal point"),
    "absurd_distortion": (f'{{"K": [{K9}], "D": [1e9, 0, 0, 0]}}', "+-1e+06"),
    "tiny_scale_overflows": ("700 0 600 0 0 700 170 0 0 0 1e-320 0\n", "must be finite"),
    "json_huge_integer": (f'{{"K": [{"9" * 400}, {K9[2:]}]}}', "non-finite"),
    "json_5000_digits": (f'{{"K": [{"9" * 5000}, {K9[2:]}]}}', "invalid JSON"),
    "json_nested_deep": ('{"K": ' + "[" * 100_000 + "]" * 100_000 + "}", "invalid JSON"),
    "json_duplicate_key": (f'{{"K": [{K9}],\n "K": [{K9}]}}', "'K' appears twice"),
    "json_aliases_differ": (
        f'{{"K": [{K9}], "camera_matrix": [1, 0, 0, 0, 1, 0, 0, 0, 1]}}',
        "both camera_matrix and K are given, with different values",
    ),
    "yaml_duplicate_key": (
        "%YAML:1.0\n---\nfx: 700\nfy: 700\ncx: 6\ncy: 3\nfx: 7\n",
        "'fx' appears twice",
    ),
    "kitti_duplicate_key": (
        _p_line("P2", 700, 700, 6, 3) + "\n" + _p_line("P2", 7, 7, 6, 3),
        "P2 appears 2",
    ),
    "underscore_number": ("P2: 7_21.5 0 609.5 0 0 721.5 172.8 0 0 0 1 0\n", "value '7_21.5'"),
    "arabic_digits": ("P2: \u0667\u0662\u0661 0 609.5 0 0 721.5 172.8 0 0 0 1 0\n", "non-numeric"),
    "absurd_rows_cols": (
        f'{{"K": {{"rows": 1e308, "cols": 1e308, "data": [{K9}]}}}}',
        "rows/cols must be integers",
    ),
    "huge_image_size": (f'{{"K": [{K9}], "image_size": [1e300, 5]}}', "from 1 to 1,000,000"),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_file_raises_naming_the_file(tmp_path: Path, name: str) -> None:
    text, fragment = BAD_FILES[name]
    path = _write(tmp_path, text, f"{name}.txt")
    with pytest.raises(MonodistError) as info:
        load_calib(path, "P2")
    message = str(info.value)
    assert info.value.path == str(path)
    assert message.startswith(str(path))
    assert fragment in message
    assert "\n" not in message


def test_long_or_multiline_content_is_shortened_in_the_message(tmp_path: Path) -> None:
    keys = {f"key{i}\nwith a newline" + "x" * 500: i for i in range(50)}
    with pytest.raises(MonodistError, match="no camera matrix") as info:
        load_calib(_write(tmp_path, json.dumps(keys), "keys.json"))
    assert "\n" not in str(info.value) and len(str(info.value)) < 600
    assert "and 42 more" in str(info.value)
    huge = "P2: " + "7" * 3000 + " 0 609.5 0 0 721.5 172.8 0 0 0 1 0\n"
    with pytest.raises(MonodistError, match=r"non-finite value \(7{30}") as info:
        load_calib(_write(tmp_path, huge))
    assert len(str(info.value)) < 300


def test_a_huge_token_is_refused_in_linear_time(tmp_path: Path) -> None:
    """A number pattern that backtracks takes minutes on 200,000 digits and a letter."""
    path = _write(tmp_path, "P2: " + "9" * 200_000 + "x 0 609.5 0 0 721.5 172.8 0 0 0 1 0\n")
    start = time.perf_counter()
    with pytest.raises(MonodistError, match="non-numeric value '99999"):
        load_calib(path)
    assert time.perf_counter() - start < 5


def test_binary_file_is_not_a_calibration(tmp_path: Path) -> None:
    path = tmp_path / "frame.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe")
    with pytest.raises(MonodistError, match="not text") as info:
        load_calib(path)
    assert info.value.path == str(path)


def test_missing_matrix_lists_what_exists(tmp_path: Path) -> None:
    with pytest.raises(MonodistError, match=r"no P2 or P_rect_02 .*has: P0, R0_rect"):
        load_calib(_write(tmp_path, BAD_FILES["missing_camera"][0]))


def test_missing_file_and_bad_camera_name(tmp_path: Path) -> None:
    with pytest.raises(MonodistError, match="not found") as info:
        load_calib(tmp_path / "nope.txt")
    assert info.value.path == str(tmp_path / "nope.txt")
    with pytest.raises(MonodistError, match="unknown camera 'left'"):
        load_calib(OBJECT, "left")
    with pytest.raises(MonodistError, match=r"no K_02 .*has: P0"):
        load_calib(OBJECT, "K_02")


def test_intrinsics_validation() -> None:
    for bad in ({"fx": 0.0}, {"fy": -1.0}, {"cx": math.nan}, {"fx": math.inf}):
        with pytest.raises(ValueError):
            Intrinsics(**{"fx": 700.0, "fy": 700.0, "cx": 640.0, "cy": 360.0, **bad})
    with pytest.raises(ValueError, match="coefficients"):
        Intrinsics(700, 700, 640, 360, dist_coeffs=(0.1, 0.2))


@pytest.mark.parametrize(
    ("fields", "fragment"),
    [
        ({"fx": 0.999}, "fx=0.999 px is implausible: expected 1 to 1,000,000 px"),
        ({"fy": 1.5e6}, "fy=1.5e+06 px is implausible"),
        ({"cx": -2e6}, "principal point (-2e+06, 360) is implausible"),
        ({"cy": math.inf}, "must be finite"),
        ({"dist_coeffs": (0.1, math.nan, 0, 0)}, "distortion coefficients must be finite"),
        ({"dist_coeffs": (0.1, 2e6, 0, 0)}, "implausible (beyond +-1e+06)"),
        ({"image_size": (0, 720)}, "image size must be two integers from 1 to 1,000,000"),
        ({"image_size": (1280, 2_000_000)}, "image size"),
        ({"image_size": (1280.5, 720)}, "image size"),
        ({"fx": "abc"}, "intrinsics must be numbers"),
    ],
)
def test_intrinsics_refuses_implausible_values(fields: dict, fragment: str) -> None:
    """A MonodistError (what users see) that is also a ValueError, prefixed by the source."""
    values = {"fx": 700.0, "fy": 700.0, "cx": 640.0, "cy": 360.0, "source": "cam.json:K"}
    with pytest.raises(IntrinsicsError) as info:
        Intrinsics(**{**values, **fields})
    assert isinstance(info.value, MonodistError) and isinstance(info.value, ValueError)
    assert str(info.value).startswith("cam.json:K: ")
    assert fragment in str(info.value)


def test_intrinsics_bounds_are_inclusive() -> None:
    edge = Intrinsics(MIN_FOCAL_PX, MAX_FOCAL_PX, -MAX_PIXELS, MAX_PIXELS, (1, MAX_PIXELS))
    assert (edge.fx, edge.fy, edge.image_size) == (1.0, 1e6, (1, 1_000_000))
    assert Intrinsics(700, 700, 640, 360, dist_coeffs=(MAX_DIST_COEFF, 0, 0, 0)).has_distortion


def test_rescaling_to_a_tiny_frame_is_a_clear_error() -> None:
    intr = Intrinsics(600.0, 600.0, 639.5, 359.5, image_size=(1280, 720), source="a.json:K")
    with pytest.raises(IntrinsicsError, match=r"^a\.json:K: rescaled from 1280x720 to 2x1, "):
        intr.scaled_to(2, 1)
    with pytest.raises(MonodistError, match="rescaled"):
        CalibrationSource.fixed(intr).for_frame(None, 2, 1)


# ---------------------------------------------------------------------------------------------
# Maths


def test_k_matrix() -> None:
    k = Intrinsics(700, 710, 640, 360).K
    assert k.shape == (3, 3)
    np.testing.assert_array_equal(k, [[700, 0, 640], [0, 710, 360], [0, 0, 1]])


def test_scaled_to() -> None:
    intr = Intrinsics(1000.0, 1002.0, 639.5, 359.5, image_size=(1280, 720), dist_coeffs=(0.1,) * 5)
    half = intr.scaled_to(640, 360)
    assert (half.fx, half.fy) == (500.0, 501.0)
    # Pixel centres at integer coordinates: u' = (u + 0.5) * s - 0.5; the centre stays central.
    assert (half.cx, half.cy) == (319.5, 179.5)
    assert half.image_size == (640, 360)
    assert half.dist_coeffs == intr.dist_coeffs  # distortion acts on normalised coordinates
    stretched = intr.scaled_to(1280, 360)  # sx and sy separately
    assert (stretched.fx, stretched.fy, stretched.cx, stretched.cy) == (1000, 501, 639.5, 179.5)
    assert intr.scaled_to(1280, 720) is intr
    unknown = Intrinsics(700, 700, 600, 170)
    assert unknown.scaled_to(100, 100) is unknown


def test_scaled_to_matches_a_resized_projection() -> None:
    # A 3D point projected with the scaled intrinsics lands where cv2.resize moves its pixel.
    intr = load_calib(UDACITY)
    small = intr.scaled_to(960, 540)
    x, y, z = 1.5, -0.4, 12.0
    u, v = intr.fx * x / z + intr.cx, intr.fy * y / z + intr.cy
    u2, v2 = small.fx * x / z + small.cx, small.fy * y / z + small.cy
    assert u2 == pytest.approx((u + 0.5) * 0.75 - 0.5)
    assert v2 == pytest.approx((v + 0.5) * 0.75 - 0.5)


def test_from_hfov() -> None:
    intr = Intrinsics.from_hfov(90.0, 1280, 720)
    assert intr.fx == pytest.approx(640.0)  # tan(45 deg) = 1
    assert intr.fy == intr.fx
    assert (intr.cx, intr.cy) == (639.5, 359.5)
    assert intr.image_size == (1280, 720)
    # The image edges (-0.5 and W - 0.5) sit at +-hfov/2.
    wide = Intrinsics.from_hfov(60.0, 800, 450)
    half_angle = math.degrees(math.atan((800 - 0.5 - wide.cx) / wide.fx))
    assert half_angle == pytest.approx(30.0)
    for bad in (0.0, 180.0, -5.0, math.nan):
        with pytest.raises(ValueError):
            Intrinsics.from_hfov(bad, 800, 450)


def test_hfov_is_held_to_a_pinhole_range() -> None:
    """179.9 degrees once gave fx = 0.5 px and infinite distances: now it is refused, naming
    the range, from the API and the CLI alike."""
    lo, hi = HFOV_RANGE_DEG
    assert (lo, hi) == (1.0, 170.0)
    assert Intrinsics.from_hfov(lo, 1280, 720).fx == pytest.approx(
        640 / math.tan(math.radians(0.5))
    )
    assert Intrinsics.from_hfov(hi, 1280, 720).fx == pytest.approx(640 / math.tan(math.radians(85)))
    for bad in (179.9, 170.01, 0.99, 0.0, -1.0, math.inf, math.nan):
        with pytest.raises(IntrinsicsError, match="between 1 and 170 degrees"):
            Intrinsics.from_hfov(bad, 1280, 720)
        with pytest.raises(MonodistError, match=r"^--hfov must be between 1 and 170 degrees"):
            CalibrationSource.from_options(hfov=bad)
    with pytest.raises(MonodistError, match="fisheye"):
        CalibrationSource.from_options(hfov=179.9)


def test_hfov_at_the_edges_gives_finite_distances() -> None:
    """The pinhole rule Z = fy * H / h stays finite and warning-free at both ends of the range."""
    import warnings

    for hfov in HFOV_RANGE_DEG:
        intr = CalibrationSource.from_options(hfov=hfov).for_frame(None, 1280, 720)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            depth = np.float64(intr.fy) * 1.5 / np.array([1.0, 40.0, 720.0])
        assert np.isfinite(depth).all() and (depth > 0).all()


# ---------------------------------------------------------------------------------------------
# CalibrationSource


def test_source_file_is_parsed_once_and_rescaled(tmp_path: Path) -> None:
    path = tmp_path / "udacity.json"
    shutil.copy(UDACITY, path)
    source = CalibrationSource.from_options(path)
    path.unlink()  # parsed already: later frames must not read the file again
    assert source.for_frame(None, 1280, 720) == replace(
        load_calib(UDACITY), source="udacity.json:K"
    )
    small = source.for_frame(Path("frame.png"), 640, 360)
    assert small.fx == pytest.approx(1156.4576003415962 / 2)
    assert small.image_size == (640, 360)


def test_source_without_image_size_takes_the_frame_size() -> None:
    intr = CalibrationSource.from_options(OBJECT).for_frame(Path("000001.png"), 1242, 375)
    assert _pinhole(intr) == pytest.approx(KITTI_P2)
    assert intr.image_size == (1242, 375)


def test_source_dir_matches_image_stem(tmp_path: Path) -> None:
    calib_dir = tmp_path / "calib"
    calib_dir.mkdir()
    shutil.copy(OBJECT, calib_dir / "000001.txt")
    _write(calib_dir, _p_line("P2", 707.0493, 707.0493, 604.0814, 180.5066) + "\n", "000076.txt")
    source = CalibrationSource.from_options(calib_dir)
    a = source.for_frame(Path("/images/000001.png"), 1242, 375)
    b = source.for_frame(Path("/elsewhere/000076.jpg"), 1224, 370)
    assert _pinhole(a) == pytest.approx(KITTI_P2)
    assert _pinhole(b) == pytest.approx((707.0493, 707.0493, 604.0814, 180.5066))
    (calib_dir / "000001.txt").unlink()  # cached: asking again must not reread
    assert source.for_frame(Path("000001.png"), 1242, 375) == a
    with pytest.raises(MonodistError, match=r"no calibration for image 000002\.png") as info:
        source.for_frame(Path("000002.png"), 1242, 375)
    assert info.value.path == str(calib_dir / "000002.txt")
    with pytest.raises(MonodistError, match="pass --calib FILE"):
        source.for_frame(None, 1242, 375)


def test_source_dir_uses_the_camera_option(tmp_path: Path) -> None:
    lines = [_p_line(f"P{i}", 700 + i, 700 + i, 600, 170) for i in range(4)]
    _write(tmp_path, "\n".join(lines), "000001.txt")
    source = CalibrationSource.from_options(tmp_path, camera="P3")
    assert source.for_frame(Path("000001.png"), 1242, 375).fx == 703


def test_source_manual_flags() -> None:
    source = CalibrationSource.from_options(fx=1000.0)
    intr = source.for_frame(None, 1280, 720)
    assert _pinhole(intr) == (1000.0, 1000.0, 639.5, 359.5)  # fy = fx, centre of this frame
    assert source.for_frame(None, 640, 480).cx == 319.5
    full = CalibrationSource.from_options(fx=1000.0, fy=990.0, cx=650.0, cy=350.0)
    assert _pinhole(full.for_frame(None, 1280, 720)) == (1000.0, 990.0, 650.0, 350.0)


def test_source_hfov() -> None:
    source = CalibrationSource.from_options(hfov=90.0)
    assert source.for_frame(None, 1280, 720).fx == pytest.approx(640.0)
    assert source.for_frame(None, 800, 450).fx == pytest.approx(400.0)


def test_source_option_errors(tmp_path: Path) -> None:
    with pytest.raises(MonodistError, match="no camera intrinsics: pass --calib FILE") as info:
        CalibrationSource.from_options()
    assert "meaningless" in str(info.value)
    cases = [
        ({"calib": OBJECT, "fx": 700.0}, "either --calib"),
        ({"hfov": 60.0, "fx": 700.0}, "either --hfov"),
        ({"fy": 700.0}, "need --fx"),
        ({"fx": -3.0}, "--fx must be a positive"),
        ({"fx": 700.0, "cx": 600.0}, "--cx and --cy together"),
        ({"hfov": 200.0}, "between 1 and 170"),
        ({"fx": 0.5}, "--fx must be a positive focal length in pixels, from 1 to 1,000,000"),
        ({"fx": 700.0, "fy": 2e6}, "--fy must be a positive focal length"),
        ({"fx": 700.0, "cx": 5e6, "cy": 1.0}, r"--cx must be within \+-1,000,000 px"),
        ({"calib": tmp_path / "none.txt"}, "not found"),
        ({"calib": tmp_path, "camera": "left"}, "unknown camera"),
    ]
    for options, fragment in cases:
        with pytest.raises(MonodistError, match=fragment):
            CalibrationSource.from_options(**options)


def test_source_warns_when_aspect_ratio_differs(caplog: pytest.LogCaptureFixture) -> None:
    source = CalibrationSource.from_options(NUSCENES)
    with caplog.at_level(logging.WARNING, logger="monodist.camera"):
        source.for_frame(None, 400, 225)  # same aspect: silent
        assert not caplog.records
        intr = source.for_frame(None, 800, 600)
        source.for_frame(None, 800, 600)
    assert len(caplog.records) == 1  # once per size
    assert "aspect ratio differs" in caplog.records[0].getMessage()
    assert (intr.fx, intr.fy) == (633.0, 844.0)


# ---------------------------------------------------------------------------------------------
# Undistortion


def test_undistorter_identity_without_coefficients() -> None:
    frame = np.random.default_rng(0).integers(0, 255, (45, 80, 3), dtype=np.uint8)
    for intr in (load_calib(NUSCENES), Intrinsics(60, 60, 40, 22, dist_coeffs=(0.0,) * 5)):
        undistort = Undistorter(intr)
        assert not undistort.active
        assert undistort(frame) is frame


def _blob_centre(image: np.ndarray) -> tuple[float, float]:
    m = cv2.moments(image.astype(np.float32))
    return m["m10"] / m["m00"], m["m01"] / m["m00"]


@pytest.mark.parametrize("size", [(1280, 720), (640, 360)])
def test_undistorter_maps_distorted_point_back(size: tuple[int, int]) -> None:
    intr = load_calib(UDACITY).scaled_to(*size)
    k, dist = intr.K, np.array(intr.dist_coeffs)
    scale = size[0] / 1280
    undistort = Undistorter(intr)
    assert undistort.active
    # Pixels where the ideal (undistorted) image has a point, including near a corner where the
    # Udacity lens bends most.
    for u, v in [(200.0, 120.0), (1000.0, 600.0), (671.3, 389.2)]:
        u, v = u * scale, v * scale
        ray = np.array([[(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0]])
        distorted, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), k, dist)
        ud, vd = distorted.ravel()
        frame = np.zeros((size[1], size[0]), dtype=np.uint8)
        cv2.circle(frame, (round(ud * 16), round(vd * 16)), 48, 255, -1, cv2.LINE_AA, shift=4)
        out = undistort(frame)
        assert out.shape == frame.shape and out.dtype == frame.dtype
        cu, cv = _blob_centre(out)
        assert math.hypot(cu - u, cv - v) < 0.1
        if (u, v) != (671.3 * scale, 389.2 * scale):
            assert math.hypot(ud - u, vd - v) > 5  # the test means something: points do move


def test_prepare_frame_undistorts_and_drops_coefficients() -> None:
    source = CalibrationSource.from_options(UDACITY)
    frame = np.zeros((360, 640, 3), dtype=np.uint8)
    frame[100:110, 50:60] = 255
    out, intr = source.prepare_frame(frame)
    assert out.shape == frame.shape and not np.array_equal(out, frame)
    assert intr.dist_coeffs == () and intr.image_size == (640, 360)
    assert intr.fx == pytest.approx(1156.4576003415962 / 2)
    kitti = CalibrationSource.from_options(OBJECT)
    same, _ = kitti.prepare_frame(frame, Path("000001.png"))
    assert same is frame


def test_undistort_straight_to_a_smaller_size_matches_undistort_then_resize() -> None:
    """One remap to the network's size gives the frame a remap of the whole one and a resize
    give, with the pinhole camera scaled to it."""
    rng = np.random.default_rng(0)
    # smooth content, so bilinear sampling at either resolution sees the same picture
    small = rng.integers(0, 255, (45, 80, 3), dtype=np.uint8)
    frame = cv2.resize(small, (1280, 720), interpolation=cv2.INTER_CUBIC)
    source = CalibrationSource.from_options(UDACITY)
    whole, _ = source.prepare_frame(frame)
    direct, intr = source.prepare_frame(frame, size=(640, 360))
    assert direct.shape == (360, 640, 3)
    assert intr.image_size == (640, 360) and intr.dist_coeffs == ()
    assert intr.fx == pytest.approx(1156.4576003415962 / 2)
    resized = cv2.resize(whole, (640, 360), interpolation=cv2.INTER_AREA)
    inner = (slice(20, -20), slice(20, -20))  # the black border strips differ by a pixel
    diff = np.abs(direct[inner].astype(int) - resized[inner].astype(int))
    assert diff.mean() < 2.0
    # nothing to undistort: the frame comes back untouched, at its size
    kitti = CalibrationSource.from_options(OBJECT)
    same, kintr = kitti.prepare_frame(frame, Path("000001.png"), size=(640, 360))
    assert same is frame and kintr.image_size == (1280, 720)


# ---------------------------------------------------------------------------------------------
# Intrinsics against the frame they are used with


def test_intrinsics_that_cannot_be_the_frames_camera_are_refused(tmp_path: Path) -> None:
    """A principal point frames away or a 180-degree view gave distances of 1e19 m or 0 m."""
    far = CalibrationSource.from_options(fx=721.0, cx=609.0, cy=-17285.0)
    with pytest.raises(MonodistError, match="far outside the 1242x375 frame"):
        far.for_frame(None, 1242, 375)
    wide = CalibrationSource.from_options(fx=1.0)
    with pytest.raises(MonodistError, match="no pinhole camera"):
        wide.for_frame(None, 1242, 375)


def test_intrinsics_of_another_image_size_are_warned_once(caplog: pytest.LogCaptureFixture) -> None:
    source = CalibrationSource.from_options(OBJECT)  # KITTI's P2, no image size of its own
    with caplog.at_level(logging.WARNING, logger="monodist.camera"):
        source.for_frame(None, 1242, 375)  # its own frames: nothing to say
        assert not caplog.records
        for _ in range(3):
            source.for_frame(None, 1280, 720)  # a dashcam video: cy 173 of 720
    [record] = caplog.records
    assert "far from the centre of the 1280x720 frame" in record.getMessage()
