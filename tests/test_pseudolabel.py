"""Pseudo-label recipe: teacher decoding, fusion, class mapping, riders, ignore regions, output.

FastestDet (BSD-3-Clause, tests/data/teachers/) runs on a real KITTI frame; the four teachers
that cannot be shipped (no licence) are checked on hand-made raw outputs that encode known boxes.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from monodist.ap import box_iou
from monodist.camera import load_calib
from monodist.detections import Detections
from monodist.kitti import find_object_frames, read_labels
from monodist.train.pseudolabel import (
    DONTCARE,
    KIND_CAR,
    KIND_CYCLIST,
    KIND_PERSON,
    KIND_TRUCK,
    KIND_TWO_WHEELER,
    FusedObjects,
    LabelConfig,
    assign_labels,
    build_pseudo_dataset,
    coco_kind,
    fuse_teachers,
    pair_riders,
)
from monodist.train.teachers import (
    COCO_NAMES,
    TEACHER_SPECS,
    TilingConfig,
    decode_fastestdet,
    decode_nanodet,
    decode_yolo_fastestv2,
    decode_yolox,
    load_teachers,
    select_multilabel,
    tile_origins,
)
from monodist.wbf import weighted_boxes_fusion

DATA = Path(__file__).parent / "data"
TEACHERS = DATA / "teachers"
KITTI = DATA / "kitti_train"  # frames 000001 and 000008 (KITTI, CC BY-NC-SA 3.0)
PERSON, BICYCLE, CAR, MOTORBIKE, BUS, TRUCK = 0, 1, 2, 3, 5, 7


def _one_box(xyxy: np.ndarray, scores: np.ndarray, conf: float = 0.3):
    boxes, score, cls = select_multilabel(xyxy, scores, conf)
    assert len(boxes) == 1, f"expected one box, got {len(boxes)}"
    return boxes[0], float(score[0]), int(cls[0])


# --- decoders on hand-made raw outputs ----------------------------------------------------------


def test_fastestdet_decoder_on_a_synthetic_cell() -> None:
    raw = np.zeros((1, 85, 22, 22), np.float32)
    raw[0, 3:5] = -20  # every other cell: tiny boxes, zero objectness
    row, col = 10, 4
    raw[0, 0, row, col] = 0.8  # obj (already a probability)
    raw[0, 1:5, row, col] = [0.0, np.arctanh(0.5), 0.0, 0.0]  # tanh -> 0, 0.5; sigmoid -> 0.5
    raw[0, 5 + CAR, row, col] = 0.9
    box, score, cls = _one_box(*decode_fastestdet(raw, 352))
    cx, cy = col / 22 * 352, (row + 0.5) / 22 * 352
    np.testing.assert_allclose(box, [cx - 88, cy - 88, cx + 88, cy + 88], atol=1e-3)
    assert cls == CAR and score == pytest.approx(0.72)


def test_yolo_fastestv2_decoder_on_synthetic_anchors() -> None:
    raw = np.zeros((22 * 22 + 11 * 11, 95), np.float32)
    # stride 16, cell (row 5, col 7), anchor 1 (37.88 x 51.48): v = 0.5 -> xy offset 0.5, wh x 1
    i = 5 * 22 + 7
    raw[i, 4:8] = 0.5
    raw[i, 13] = 0.9  # objectness of anchor 1
    raw[i, 15 + TRUCK] = 0.8
    # stride 32, cell (row 2, col 3), anchor 2 (279.92 x 258.87): v = 0.25 -> wh x 0.25
    j = 22 * 22 + 2 * 11 + 3
    raw[j, 8:12] = [0.25, 0.75, 0.25, 0.25]
    raw[j, 14] = 0.7
    raw[j, 15 + PERSON] = 1.0
    boxes, score, cls = select_multilabel(*decode_yolo_fastestv2(raw, 352), conf=0.3)
    order = np.argsort(-score)
    boxes, score, cls = boxes[order], score[order], cls[order]
    assert cls.tolist() == [TRUCK, PERSON]
    np.testing.assert_allclose(score, [0.72, 0.7], atol=1e-6)
    cx, cy, w, h = 7.5 * 16, 5.5 * 16, 37.88, 51.48
    np.testing.assert_allclose(
        boxes[0], [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], atol=1e-3
    )
    cx, cy, w, h = (0 + 3) * 32, (1 + 2) * 32, 279.92 / 4, 258.87 / 4
    np.testing.assert_allclose(
        boxes[1], [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], atol=1e-3
    )


def test_nanodet_decoder_pairs_outputs_by_shape_not_name() -> None:
    size, bins = 320, 8
    cls = [np.zeros(((size // s) ** 2, 80), np.float32) for s in (8, 16, 32)]
    reg = [np.zeros(((size // s) ** 2, 4 * bins), np.float32) for s in (8, 16, 32)]
    # stride 16, cell (row 3, col 4): centre (4*16 + 7.5, 3*16 + 7.5); sides l,t,r,b = 2,1,3,4 bins
    cell = 3 * 20 + 4
    for side, k in enumerate((2, 1, 3, 4)):
        reg[1][cell, side * bins + k] = 50.0  # softmax ~ one-hot: expectation k, times stride
    cls[1][cell, CAR] = 0.6
    # the 320 export's order: cls8, "bbox_pred0" = cls16, cls32, box8, box16, box32; shuffled too
    for outputs in ([*cls, *reg], [reg[2], cls[0], reg[0], cls[2], reg[1], cls[1]]):
        box, score, c = _one_box(*decode_nanodet([o[None] for o in outputs], size))
        cx, cy = 4 * 16 + 7.5, 3 * 16 + 7.5
        np.testing.assert_allclose(box, [cx - 32, cy - 16, cx + 48, cy + 64], atol=1e-3)
        assert c == CAR and score == pytest.approx(0.6)


def test_yolox_decoder_on_a_synthetic_row() -> None:
    raw = np.zeros((1, 52 * 52 + 26 * 26 + 13 * 13, 85), np.float32)
    raw[0, :, 2:4] = -20  # tiny boxes elsewhere
    i = 52 * 52 + 2 * 26 + 3  # stride 16, cell (row 2, col 3)
    raw[0, i, :4] = [0.5, 0.5, np.log(4.0), np.log(2.0)]
    raw[0, i, 4] = 0.9
    raw[0, i, 5 + MOTORBIKE] = 0.5
    box, score, cls = _one_box(*decode_yolox(raw, 416))
    cx, cy = 3.5 * 16, 2.5 * 16
    np.testing.assert_allclose(box, [cx - 32, cy - 16, cx + 32, cy + 16], atol=1e-3)
    assert cls == MOTORBIKE and score == pytest.approx(0.45)


def test_multilabel_selection_keeps_person_and_bicycle_of_one_cell() -> None:
    xyxy = np.array([[0, 0, 10, 20]], np.float32)
    scores = np.zeros((1, 80), np.float32)
    scores[0, PERSON], scores[0, BICYCLE], scores[0, 9] = 0.6, 0.5, 0.9  # 9: traffic light
    _, score, cls = select_multilabel(xyxy, scores, 0.3)
    assert sorted(cls.tolist()) == [PERSON, BICYCLE]  # traffic light is not a road class
    assert sorted(score.tolist()) == pytest.approx([0.5, 0.6])


def test_tiles_cover_the_frame_with_the_overlap_asked() -> None:
    for length, tile in ((1242, 352), (720, 416), (352, 352), (200, 352)):
        starts = tile_origins(length, tile, 0.25)
        assert starts[0] == 0 and starts[-1] + tile >= length
        if len(starts) > 1:
            assert starts[-1] + tile == length
            assert max(np.diff(starts)) <= tile * 0.75 + 1


# --- a real teacher on a real frame -------------------------------------------------------------


def test_fastestdet_finds_the_labelled_cars_of_kitti_000008() -> None:
    (teacher,) = load_teachers(TEACHERS)
    assert teacher.name == "fastestdet"
    frame = cv2.imread(str(KITTI / "image_2" / "000008.png"))
    det = teacher(frame)
    assert det.names == COCO_NAMES
    assert set(det.class_id.tolist()) <= {PERSON, BICYCLE, CAR, MOTORBIKE, BUS, TRUCK}
    cars = det[(det.class_id == CAR) & (det.score >= 0.5)]
    truth = np.array([o.bbox for o in read_labels(KITTI / "label_2" / "000008.txt")
                      if o.type == "Car"])  # fmt: skip
    assert len(truth) == 6
    best = box_iou(truth, cars.xyxy).max(axis=1)
    assert (best >= 0.5).all(), f"IoU of each labelled car with its best FastestDet box: {best}"
    assert (cars.xyxy[:, 2] <= 1242).all() and (cars.xyxy[:, 3] <= 375).all()


def test_a_small_pass_runs_unless_the_whole_frame_pass_covers_it() -> None:
    """KITTI at 0.6 is shorter than a tile: beside the whole-frame pass it adds nothing and is
    skipped; alone (a teacher at a student's scale) it runs as one row of padded tiles."""
    (teacher,) = load_teachers(TEACHERS)
    frame = cv2.imread(str(KITTI / "image_2" / "000008.png"))
    whole = teacher(frame, TilingConfig(scales=(0.0,)))
    both = teacher(frame, TilingConfig(scales=(0.6, 0.0)))
    np.testing.assert_array_equal(both.xyxy, whole.xyxy)
    alone = teacher(frame, TilingConfig(scales=(0.6,)))
    cars = alone[(alone.class_id == CAR) & (alone.score >= 0.5)]
    truth = np.array([o.bbox for o in read_labels(KITTI / "label_2" / "000008.txt")
                      if o.type == "Car"])  # fmt: skip
    assert (box_iou(truth, cars.xyxy).max(axis=1) >= 0.5).sum() >= 3  # frame pixels, not 0.6x
    assert (cars.xyxy[:, 2] <= 1242).all() and (cars.xyxy[:, 3] <= 375).all()


def test_teacher_files_are_checked_by_sha256(tmp_path: Path) -> None:
    from monodist.errors import MonodistError

    (tmp_path / TEACHER_SPECS["fastestdet"].filename).write_bytes(b"not the model")
    with pytest.raises(MonodistError, match="sha256"):
        load_teachers(tmp_path)


# --- weighted boxes fusion ----------------------------------------------------------------------


def test_wbf_fuses_overlapping_boxes_to_the_weighted_mean() -> None:
    a = np.array([[0, 0, 100, 100]], np.float32)
    b = np.array([[10, 10, 110, 110]], np.float32)  # IoU 0.68 with a
    fused = weighted_boxes_fusion([a, b], [np.array([0.9]), np.array([0.3])],
                                  [np.array([0]), np.array([0])])  # fmt: skip
    assert len(fused) == 1
    np.testing.assert_allclose(fused.xyxy[0], (0.9 * a[0] + 0.3 * b[0]) / 1.2, atol=1e-4)
    assert fused.score[0] == pytest.approx((0.9 + 0.3) / 2)
    assert fused.n_models[0] == 2
    # model weights scale both the mean and the score
    fused = weighted_boxes_fusion([a, b], [np.array([0.9]), np.array([0.3])],
                                  [np.array([0]), np.array([0])], weights=[1, 3])  # fmt: skip
    np.testing.assert_allclose(fused.xyxy[0], (0.9 * a[0] + 0.9 * b[0]) / 1.8, atol=1e-4)
    assert fused.score[0] == pytest.approx((0.9 + 3 * 0.3) / 4)


def test_wbf_counts_each_model_once_and_keeps_visiting_order() -> None:
    a = np.array([[0, 0, 100, 100], [2, 2, 102, 102]], np.float32)  # two boxes of one model
    b = np.array([[300, 0, 400, 100], [1, 1, 101, 101]], np.float32)
    fused = weighted_boxes_fusion(
        [a, b], [np.array([0.5, 0.7]), np.array([0.6, 0.6])], [np.zeros(2), np.zeros(2)]
    )
    assert len(fused) == 2
    # members by weighted score: a[1] (0.7), then b's two boxes at 0.6 in input order, a[0]
    assert fused.members[0].tolist() == [1, 3, 0]  # indices into a then b
    assert fused.n_models[0] == 2
    assert fused.score[0] == pytest.approx((0.7 + 0.6) / 2)  # a counts once, with its best
    assert fused.members[1].tolist() == [2] and fused.score[1] == pytest.approx(0.3)
    # equal fused scores keep the order in which the clusters were started
    tie = weighted_boxes_fusion(
        [np.array([[0, 0, 10, 10], [50, 0, 60, 10]], np.float32)],
        [np.array([0.4, 0.4])],
        [np.array([1, 0])],
    )
    assert [m.tolist() for m in tie.members] == [[0], [1]]


def test_wbf_keeps_disjoint_boxes_and_other_labels_apart() -> None:
    a = np.array([[0, 0, 50, 50], [200, 0, 250, 50]], np.float32)
    b = np.array([[0, 0, 50, 50]], np.float32)
    fused = weighted_boxes_fusion(
        [a, b], [np.array([0.8, 0.6]), np.array([0.4])], [np.array([0, 0]), np.array([1])]
    )
    assert len(fused) == 3  # b has another label, so it does not join a's first box
    np.testing.assert_allclose(fused.score, [0.4, 0.3, 0.2])  # each alone: score / 2 models
    assert fused.n_models.tolist() == [1, 1, 1]
    np.testing.assert_allclose(fused.xyxy[1], a[1])


# --- class mapping, riders, thresholds ----------------------------------------------------------


def test_coco_classes_map_to_the_model_classes() -> None:
    kinds = coco_kind(np.array([CAR, BUS, TRUCK, PERSON, BICYCLE, MOTORBIKE]))
    assert (
        kinds.tolist() == [KIND_CAR, KIND_TRUCK, KIND_TRUCK, KIND_PERSON] + [KIND_TWO_WHEELER] * 2
    )


def _det(rows: list[tuple[list[float], float, int]]) -> Detections:
    return Detections(
        np.array([r[0] for r in rows], np.float32).reshape(-1, 4),
        np.array([r[1] for r in rows]),
        np.array([r[2] for r in rows], np.int64),
        COCO_NAMES,
    )


def test_fusion_votes_car_against_truck_within_one_vehicle_box() -> None:
    box = [100, 100, 200, 180]
    teachers = [_det([(box, 0.9, CAR)]), _det([(box, 0.8, CAR)]), _det([(box, 0.7, TRUCK)])]
    fused = fuse_teachers(teachers)
    assert len(fused) == 1 and fused.kind[0] == KIND_CAR and fused.n_teachers[0] == 3
    teachers = [_det([(box, 0.5, CAR)]), _det([(box, 0.9, BUS)]), _det([(box, 0.8, TRUCK)])]
    assert fuse_teachers(teachers).kind.tolist() == [KIND_TRUCK]  # 77% of the vote
    # a near-tie (COCO calls many pickups and SUVs "truck") goes to the common class
    teachers = [_det([(box, 0.9, CAR)]), _det([(box, 0.8, TRUCK)]), _det([(box, 0.3, TRUCK)])]
    assert fuse_teachers(teachers).kind.tolist() == [KIND_CAR]  # truck: 55% of the vote


def _objects(rows: list[tuple[list[float], float, int, int]]) -> FusedObjects:
    return FusedObjects(
        np.array([r[0] for r in rows], np.float32).reshape(-1, 4),
        np.array([r[1] for r in rows], np.float32),
        np.array([r[2] for r in rows], np.int64),
        np.array([r[3] for r in rows], np.int64),
    )


def test_a_person_on_a_bicycle_becomes_one_cyclist() -> None:
    rider = [100, 50, 140, 170]  # person: head well above the bike, feet within it
    bike = [90, 110, 160, 180]
    objects = pair_riders(
        _objects([(rider, 0.8, 3, KIND_PERSON), (bike, 0.5, 2, KIND_TWO_WHEELER)])
    )
    assert objects.kind.tolist() == [KIND_CYCLIST]
    np.testing.assert_allclose(objects.xyxy[0], [90, 50, 160, 180])  # the union
    assert objects.score[0] == pytest.approx(0.8) and objects.n_teachers[0] == 3
    labels = assign_labels(objects, LabelConfig())
    assert labels.types == ("Cyclist",)


def test_a_pedestrian_beside_a_parked_bicycle_stays_a_pedestrian() -> None:
    walker = [150, 50, 190, 185]  # feet on the ground next to the bike, centre outside it
    bike = [90, 110, 160, 180]
    same = [300, 100, 340, 200]  # a person box that another teacher called "bicycle"
    objects = pair_riders(_objects([
        (walker, 0.8, 3, KIND_PERSON), (bike, 0.6, 3, KIND_TWO_WHEELER),
        (same, 0.7, 3, KIND_PERSON), (same, 0.5, 2, KIND_TWO_WHEELER),
    ]))  # fmt: skip
    assert KIND_CYCLIST not in objects.kind.tolist()
    labels = assign_labels(objects, LabelConfig(high=0.4, low=0.1))
    # a riderless two-wheeler is an ignore region, never a class; the one that duplicates a
    # confident person box lies inside it and is dropped
    assert sorted(labels.types) == [DONTCARE, "Pedestrian", "Pedestrian"]
    np.testing.assert_allclose(labels.xyxy[labels.types.index(DONTCARE)], bike)


def test_thresholds_make_labels_ignore_regions_and_background() -> None:
    config = LabelConfig(high=0.5, low=0.2, min_teachers=2, min_height_px=10)
    objects = _objects([
        ([0, 0, 50, 40], 0.7, 4, KIND_CAR),  # confident: label
        ([100, 0, 150, 40], 0.3, 3, KIND_CAR),  # between low and high: DontCare
        ([200, 0, 250, 40], 0.6, 1, KIND_TRUCK),  # one teacher only: DontCare
        ([300, 0, 350, 40], 0.1, 2, KIND_CAR),  # below low: background, not written
        ([400, 0, 406, 6], 0.9, 5, KIND_CAR),  # too small to learn: DontCare
        ([5, 5, 30, 30], 0.25, 2, KIND_PERSON),  # inside the confident car: dropped
    ])  # fmt: skip
    labels = assign_labels(objects, config)
    assert labels.types == ("Car", DONTCARE, DONTCARE, DONTCARE)
    np.testing.assert_allclose(labels.xyxy[0], [0, 0, 50, 40])
    assert sorted(map(tuple, labels.xyxy[1:].tolist())) == [
        (100, 0, 150, 40), (200, 0, 250, 40), (400, 0, 406, 6)
    ]  # fmt: skip
    # with the frame size known, a huge unconfident box (the bonnet, a wall) is not ignored
    huge = _objects([([0, 0, 500, 300], 0.3, 3, KIND_CAR), ([0, 0, 100, 100], 0.3, 3, KIND_CAR)])
    assert len(assign_labels(huge, config)) == 2
    kept = assign_labels(huge, config, frame_size=(1000, 500))
    assert kept.types == (DONTCARE,) and kept.xyxy[0].tolist() == [0, 0, 100, 100]
    (line,) = [o.to_line() for o in labels.to_objects() if o.bbox[0] == 100]
    assert line.split() == ["DontCare", "-1.00", "-1", "-10.00", "100.00", "0.00", "150.00",
                                "40.00", "-1.00", "-1.00", "-1.00", "-1000.00", "-1000.00",
                                "-1000.00", "-10.00"]  # fmt: skip


# --- the whole recipe on tiny inputs ------------------------------------------------------------


def test_build_writes_a_kitti_dataset_that_parses(tmp_path: Path) -> None:
    # inputs: KITTI 000008 with its labels, 000001 as an unlabelled KITTI frame, a 3-frame video
    # made from 000001 (with intrinsics beside it), and a still (a crop of 000008, unknown camera)
    labelled = tmp_path / "kitti"
    for sub in ("image_2", "label_2", "calib"):
        (labelled / sub).mkdir(parents=True)
    for sub, name in (("image_2", "000008.png"), ("label_2", "000008.txt"),
                      ("calib", "000008.txt")):  # fmt: skip
        shutil.copy(KITTI / sub / name, labelled / sub / name)
    unlabelled = tmp_path / "kitti_nolabels"
    (unlabelled / "image_2").mkdir(parents=True)
    (unlabelled / "calib").mkdir()
    shutil.copy(KITTI / "image_2" / "000001.png", unlabelled / "image_2")
    shutil.copy(KITTI / "calib" / "000001.txt", unlabelled / "calib")
    frame = cv2.imread(str(KITTI / "image_2" / "000001.png"))[:352, :640]
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 352))
    for _ in range(3):
        writer.write(frame)
    writer.release()
    (tmp_path / "clip.intrinsics.json").write_text(json.dumps(
        {"image_size": [640, 352], "K": [[500, 0, 320], [0, 510, 176], [0, 0, 1]]}
    ))  # fmt: skip
    still = tmp_path / "still_a.jpg"
    cv2.imwrite(str(still), cv2.imread(str(KITTI / "image_2" / "000008.png"))[:, 300:940])
    out = tmp_path / "out"

    manifest = build_pseudo_dataset(
        out, kitti_dirs=[labelled, unlabelled], videos=[video], stills=[still],
        teachers_dir=TEACHERS, video_stride=2,
        config=LabelConfig(min_teachers=1, high=0.5, low=0.2),  # one teacher here
    )  # fmt: skip

    ids = find_object_frames(out)  # the layout monodist.kitti (and `monodist train`) reads
    assert ids == ["000000", "000001", "000002", "000003", "000004"]
    assert manifest.frames == 5
    assert manifest.frames_by_kind == {"kitti": 2, "video": 2, "still": 1}
    # the labelled KITTI frame keeps its real labels, byte for byte
    assert (out / "label_2" / "000000.txt").read_bytes() == (
        KITTI / "label_2" / "000008.txt"
    ).read_bytes()
    written: dict[str, int] = {}
    for frame_id in ids:
        for line in (out / "label_2" / f"{frame_id}.txt").read_text().splitlines():
            assert len(line.split()) == 15, line
        for obj in read_labels(out / "label_2" / f"{frame_id}.txt"):
            written[obj.type] = written.get(obj.type, 0) + 1
            if frame_id != "000000":
                assert obj.type in ("Car", "Truck", "Pedestrian", "Cyclist", DONTCARE)
                assert obj.location == (-1000, -1000, -1000) and obj.rotation_y == -10
    assert manifest.counts["pseudo"].get("Car", 0) >= 2  # cars of 000001 and of the still
    assert manifest.counts["kitti_gt"]["Car"] == 6
    # calib: real for KITTI, the video's own intrinsics, nominal for the still
    assert (out / "calib" / "000001.txt").read_bytes() == (
        KITTI / "calib" / "000001.txt"
    ).read_bytes()
    video_cam = load_calib(out / "calib" / "000002.txt")
    assert (video_cam.fx, video_cam.fy, video_cam.cx, video_cam.cy) == (500, 510, 320, 176)
    still_cam = load_calib(out / "calib" / "000004.txt")
    assert still_cam.fx == pytest.approx(320 / np.tan(np.radians(30)))
    rows = (out / "frames.csv").read_text().splitlines()
    assert rows[0].startswith("id,kind,source,index") and len(rows) == 6
    assert "nominal-hfov-60" in rows[5] and "file:clip.intrinsics.json" in rows[3]
    data = json.loads((out / "manifest.json").read_text())
    assert data["teachers"][0]["sha256"] == TEACHER_SPECS["fastestdet"].sha256
    assert data["evaluation"]["fastestdet"]["AP50_vehicle"] > 0.5  # on the labelled frame
    assert (out / "ImageSets" / "train.txt").read_text().split() == ids
    # a second run refuses to overwrite unless asked
    from monodist.errors import MonodistError

    with pytest.raises(MonodistError, match="agreeing teachers"):  # one teacher cannot agree
        build_pseudo_dataset(out, kitti_dirs=[labelled], videos=[], stills=[],
                             teachers_dir=TEACHERS)  # fmt: skip
    with pytest.raises(MonodistError, match="overwrite"):
        build_pseudo_dataset(out, kitti_dirs=[labelled], videos=[], stills=[],
                             teachers_dir=TEACHERS, config=LabelConfig(min_teachers=1))  # fmt: skip
