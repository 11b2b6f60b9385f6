"""KITTI object layout: label parsing, its errors, targets vs ignore regions, folder checks."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from monodist import kitti
from monodist.errors import MonodistError

FIXTURE = Path(__file__).parent / "data" / "kitti_train"
LINE = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57"


def copy_fixture(tmp_path: Path) -> Path:
    root = tmp_path / "training"
    shutil.copytree(FIXTURE, root)
    return root


def test_read_labels_parses_every_field() -> None:
    objects = kitti.read_labels(FIXTURE / "label_2" / "000001.txt")
    assert [o.type for o in objects] == ["Truck", "Car", "Cyclist"] + ["DontCare"] * 4
    truck = objects[0]
    assert truck.truncated == 0.0 and truck.occluded == 0 and truck.alpha == -1.57
    assert truck.bbox == (599.41, 156.40, 629.75, 189.25)
    assert truck.dimensions == (2.85, 2.63, 12.34)
    assert truck.location == (0.47, 1.49, 69.44)
    assert truck.rotation_y == -1.56 and truck.score is None
    assert objects[2].occluded == 3


def test_score_field_and_line_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "000000.txt"
    path.write_text(f"{LINE} 0.875\n\n{LINE}\n")
    scored, plain = kitti.read_labels(path)
    assert scored.score == 0.875 and plain.score is None
    kitti.write_labels(tmp_path / "again.txt", [scored, plain])
    assert kitti.read_labels(tmp_path / "again.txt") == [scored, plain]


def test_empty_label_file_is_a_frame_without_objects(tmp_path: Path) -> None:
    path = tmp_path / "000000.txt"
    path.write_text("")
    assert kitti.read_labels(path) == []


@pytest.mark.parametrize("fields", [14, 17])
def test_wrong_field_count_names_file_and_line(tmp_path: Path, fields: int) -> None:
    path = tmp_path / "000123.txt"
    tokens = (LINE + " 0.5 0.5").split()[:fields] if fields > 15 else LINE.split()[:fields]
    path.write_text(f"{LINE}\n{' '.join(tokens)}\n")
    with pytest.raises(MonodistError) as info:
        kitti.read_labels(path)
    message = str(info.value)
    assert "000123.txt" in message and "line 2" in message and f"{fields} fields" in message
    assert info.value.path == str(path)


def test_non_number_names_the_field(tmp_path: Path) -> None:
    path = tmp_path / "000007.txt"
    path.write_text(LINE.replace(" 1.85 ", " abc ") + "\n")
    with pytest.raises(MonodistError, match=r"000007\.txt: line 1: field 4 \(alpha\).*'abc'"):
        kitti.read_labels(path)


def test_missing_label_file(tmp_path: Path) -> None:
    with pytest.raises(MonodistError, match="label file not found"):
        kitti.read_labels(tmp_path / "nope.txt")


def test_dontcare_and_other_types_become_ignore_regions_not_targets() -> None:
    objects = kitti.read_labels(FIXTURE / "label_2" / "000001.txt")
    boxes = kitti.boxes_from_objects(objects)
    assert boxes.class_id.tolist() == [2, 0, 4]  # Truck, Car, Cyclist in DEFAULT_CLASSES
    np.testing.assert_allclose(boxes.xyxy[1], [387.63, 181.54, 423.81, 203.12], rtol=1e-6)
    assert boxes.ignore_xyxy.shape == (4, 4)  # the four DontCare boxes
    # With only Car as target, Truck and Cyclist are background, DontCare stays ignored.
    cars = kitti.boxes_from_objects(objects, classes=("Car",))
    assert cars.class_id.tolist() == [0] and len(cars.ignore_xyxy) == 4
    misc = kitti.parse_label_line(LINE.replace("Car", "Misc"), "x", 1)
    assert len(kitti.boxes_from_objects([misc]).ignore_xyxy) == 1
    assert len(kitti.boxes_from_objects([misc]).xyxy) == 0


def test_find_object_frames_and_paths() -> None:
    assert kitti.find_object_frames(FIXTURE) == ["000001", "000008"]
    assert kitti.image_path(FIXTURE, "000008") == FIXTURE / "image_2" / "000008.png"
    assert kitti.calib_path(FIXTURE, "000001") == FIXTURE / "calib" / "000001.txt"
    assert kitti.calib_path(FIXTURE, "999999") is None
    assert kitti.read_image_size(FIXTURE / "image_2" / "000001.png") == (1242, 375)


def test_layout_errors(tmp_path: Path) -> None:
    with pytest.raises(MonodistError, match="dataset folder not found"):
        kitti.find_object_frames(tmp_path / "missing")
    root = copy_fixture(tmp_path)
    with pytest.raises(MonodistError, match=r"no image_2/ folder.*did you mean .*training"):
        kitti.find_object_frames(tmp_path)

    (root / "label_2" / "000042.txt").write_text(LINE + "\n")
    with pytest.raises(MonodistError, match=r"000042\.txt: label has no image"):
        kitti.find_object_frames(root)
    (root / "label_2" / "000042.txt").unlink()

    (root / "label_2" / "000008.txt").unlink()
    with pytest.raises(MonodistError, match=r"000008\.png: image has no label"):
        kitti.find_object_frames(root)
    assert kitti.find_object_frames(root, labels=False) == ["000001", "000008"]

    shutil.rmtree(root / "label_2")
    with pytest.raises(MonodistError, match="no label_2/ folder"):
        kitti.find_object_frames(root)


def test_box_outside_image_means_label_and_image_disagree(tmp_path: Path) -> None:
    label = tmp_path / "000001.txt"
    label.write_text(LINE.replace("423.81", "1400.00") + "\n")
    objects = kitti.read_labels(label)
    with pytest.raises(MonodistError, match=r"000001\.txt: .*outside its 1242x375 image 000001"):
        kitti.check_boxes_inside(objects, (1242, 375), label, tmp_path / "000001.png")
    kitti.check_boxes_inside(objects, (1402, 375), label, tmp_path / "000001.png")  # 2 px: ok


# ---------------------------------------------------------------------------------------------
# Hostile label files: one MonodistError naming the file, the line and the field


@pytest.mark.parametrize(
    ("old", "new", "fragment"),
    [
        (" 1.85 ", " nan ", r"field 4 \(alpha\) is nan: labels hold finite numbers"),
        (" 58.49 ", " -inf ", r"field 14 \(z\) is -inf"),
        (" 58.49 ", " 1e308 ", r"field 14 \(z\) is '1e308', beyond \+-1e\+06"),
        (" 387.63 ", " 3_87.63 ", r"field 5 \(x1\) is not a number: '3_87.63'"),
        (" 387.63 ", " \u0663\u0668\u0667 ", r"field 5 \(x1\) is not a number"),
        (" 0 1.85 ", " 1.5 1.85 ", r"field 3 \(occluded\) must be an integer, got '1.5'"),
        (" 1.85 ", " " + "9" * 5000 + " ", r"field 4 \(alpha\) is '9+\.\.\.', beyond"),
    ],
)
def test_hostile_numbers_are_refused(tmp_path: Path, old: str, new: str, fragment: str) -> None:
    path = tmp_path / "000003.txt"
    path.write_text(f"{LINE}\n{LINE.replace(old, new)}\n")
    with pytest.raises(MonodistError, match=rf"000003\.txt: line 2: {fragment}") as info:
        kitti.read_labels(path)
    assert info.value.path == str(path) and len(str(info.value)) < 300


def test_a_huge_token_is_refused_in_linear_time(tmp_path: Path) -> None:
    path = tmp_path / "000005.txt"
    path.write_text(LINE.replace(" 1.85 ", " 1." + "9" * 200_000 + "x ") + "\n")
    start = time.perf_counter()
    with pytest.raises(MonodistError, match=r"field 4 \(alpha\) is not a number"):
        kitti.read_labels(path)
    assert time.perf_counter() - start < 5


def test_byte_order_mark_does_not_rename_the_first_class(tmp_path: Path) -> None:
    path = tmp_path / "000004.txt"
    path.write_bytes(b"\xef\xbb\xbf" + (LINE + "\n").encode())
    assert [o.type for o in kitti.read_labels(path)] == ["Car"]
    path.write_bytes(b"\xff\xfe" + LINE.encode("utf-16-le"))
    with pytest.raises(MonodistError, match="not UTF-8 text"):
        kitti.read_labels(path)


def _tracking(tmp_path: Path, text: str) -> Path:
    """A KITTI tracking folder of one sequence whose label file holds `text`."""
    (tmp_path / "label_02").mkdir()
    (tmp_path / "calib").mkdir()
    shutil.copy(Path(__file__).parent / "data" / "kitti_tracking" / "calib" / "0006.txt",
                tmp_path / "calib" / "0006.txt")  # fmt: skip
    (tmp_path / "label_02" / "0006.txt").write_text(text)
    return tmp_path / "label_02" / "0006.txt"


@pytest.mark.parametrize(
    ("frame", "track", "fragment"),
    [
        ("100000", "1", r"frame '100000' is outside 0\.\.99999"),
        ("-1", "1", "frame '-1' is outside"),
        ("4", "-2", r"track_id '-2' is outside -1\.\.2147483647"),
        ("4", str(2**40), "track_id '1099511627776' is outside"),
        ("1_0", "1", "frame must be an integer, got '1_0'"),
        ("4", "x", "track_id must be an integer, got 'x'"),
        ("9" * 5000, "1", r"frame '9+\.\.\.' is outside"),
    ],
)
def test_tracking_frame_and_track_id_are_bounded(
    tmp_path: Path, frame: str, track: str, fragment: str
) -> None:
    """A frame number of 10**12 made the tracking reader build range(10**12) (out of memory)."""
    label = _tracking(tmp_path, f"0 1 {LINE}\n{frame} {track} {LINE}\n")
    with pytest.raises(MonodistError, match=rf"0006\.txt: line 2: {fragment}"):
        kitti.read_tracking_labels(label)
    with pytest.raises(MonodistError, match="line 2"):
        kitti.labelled_frames(tmp_path)


def test_tracking_frames_at_the_bounds(tmp_path: Path) -> None:
    label = _tracking(tmp_path, f"0 -1 {LINE}\n99999 {2**31 - 1} {LINE}\n")
    frames = kitti.read_tracking_labels(label)
    assert sorted(frames) == [0, kitti.MAX_TRACKING_FRAME]
    assert [t for t, _ in frames[kitti.MAX_TRACKING_FRAME]] == [kitti.MAX_TRACK_ID]


def test_empty_tracking_labels_say_so(tmp_path: Path) -> None:
    _tracking(tmp_path, "\n")
    with pytest.raises(MonodistError, match=r"label_02: its label files hold no frames"):
        kitti.labelled_frames(tmp_path)


def test_tracking_images_with_odd_digit_names_are_not_frames(tmp_path: Path) -> None:
    _tracking(tmp_path, f"0 1 {LINE}\n")
    images = tmp_path / "image_02" / "0006"
    images.mkdir(parents=True)
    for name in ("000000.png", "000001.png", "\u00b2.png", "\u0661\u0662.png"):
        (images / name).write_bytes(b"")
    keys = [f.key for f in kitti.labelled_frames(tmp_path)]
    assert keys == ["0006/000000", "0006/000001"]
