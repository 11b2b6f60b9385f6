"""The default detector's recipe: the by-drive split, clip sampling, copy-paste and buckets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from monodist.ap import inside_fraction
from monodist.errors import MonodistError
from monodist.train.augment import (
    AugmentConfig,
    copy_paste,
    kitti_strip,
    occluding_box,
    zoom_placement,
)
from monodist.train.data import BucketBatchSampler, KittiDataset
from monodist.train.holdout import (
    ANCESTOR_DRIVES,
    VAL_DRIVES,
    from_validation_drive,
    split_by_drive,
)
from monodist.train.pseudolabel import DONTCARE, FrameLabels, clip_stride, temporal_consistency
from monodist.train.trainer import _as_group, read_paste_positions

FIXTURE = Path(__file__).parent / "data" / "kitti_train"


def test_split_by_drive_keeps_whole_drives_out() -> None:
    drives = {"a": "2011_09_26_drive_0011_sync", "b": "2011_09_28_drive_0002_sync"}
    drives |= {"c": "2011_09_26_drive_0011_sync", "d": "2011_09_26_drive_0052_sync"}
    train, val = split_by_drive(["d", "c", "b", "a"], drives)
    assert train == ["b"] and val == ["a", "c", "d"]
    assert {drives[i] for i in val} <= VAL_DRIVES
    with pytest.raises(MonodistError, match="no drive"):
        split_by_drive(["e"], drives)


def test_the_first_defaults_drives_are_validation_drives() -> None:
    # its 13 training frames include 5 validation frames of these drives (models/README.md):
    # the clean validation view leaves them out, and they stay out of every training input
    assert ANCESTOR_DRIVES < VAL_DRIVES and len(VAL_DRIVES - ANCESTOR_DRIVES) == 2


def test_sources_of_validation_drives_are_recognised() -> None:
    assert from_validation_drive("shared/data/kitti/tracking/training/image_02/0002")
    assert from_validation_drive("shared/data/unlabelled_more/kitti_raw_udacitySFND/0001.jpg")
    assert not from_validation_drive("shared/data/unlabelled_more/kitti_road_dvu4/um_01.jpg")
    assert not from_validation_drive("shared/data/video/more/kitti06_residential_gray.mp4")


def test_clip_stride_keeps_about_n_frames() -> None:
    assert clip_stride(1010, 1, 30) == 34  # 30 of a 1,010-frame clip
    assert clip_stride(40, 2, 30) == 2  # never below the base stride
    assert clip_stride(0, 3, 30) == 3  # unknown length: the base stride
    assert clip_stride(500, 2, None) == 2


def test_copy_paste_lands_on_real_positions_and_covers_nothing() -> None:
    rng = np.random.default_rng(0)
    canvas = np.zeros((224, 640, 3), np.uint8)
    crop = np.full((40, 60, 3), 200, np.uint8)
    positions = np.array([[0.40, 0.45, 0.50, 0.70], [0.05, 0.40, 0.15, 0.60]], np.float32)
    occupied = np.array([[256.0, 100.0, 320.0, 157.0]], np.float32)  # over the first position
    out, boxes, which = copy_paste(rng, canvas, [crop, crop], positions, occupied)
    assert len(boxes) >= 1 and which == list(range(len(boxes)))
    scale = np.array([640, 224, 640, 224])
    for box in boxes:
        # stands on the bottom edge of a real position, at its height, with the crop's aspect
        bottoms = positions[:, 3] * 224
        assert np.isclose(bottoms, box[3], atol=1).any()
        h, w = box[3] - box[1], box[2] - box[0]
        assert abs(w / h - 60 / 40) < 0.1
        x1, y1, x2, y2 = box.astype(int)
        assert (out[y1:y2, x1:x2] == 200).all()
        # never over the occupied box
        ix = min(box[2], occupied[0, 2]) - max(box[0], occupied[0, 0])
        iy = min(box[3], occupied[0, 3]) - max(box[1], occupied[0, 1])
        assert ix <= 0 or iy <= 0 or ix * iy <= 0.1 * h * w
    assert (boxes / scale <= 1).all()
    assert canvas.max() == 0  # the input canvas is not modified


def test_copy_paste_refuses_when_everything_is_taken() -> None:
    rng = np.random.default_rng(1)
    canvas = np.zeros((224, 640, 3), np.uint8)
    positions = np.array([[0.40, 0.45, 0.50, 0.70]], np.float32)
    occupied = np.array([[0.0, 0.0, 640.0, 224.0]], np.float32)
    crop = np.ones((10, 10, 3), np.uint8)
    out, boxes, which = copy_paste(rng, canvas, [crop], positions, occupied)
    assert len(boxes) == 0 and which == [] and out is canvas


def test_dataset_pastes_targets_on_wide_frames(tmp_path: Path) -> None:
    positions = np.array([[0.40, 0.50, 0.48, 0.75], [0.60, 0.50, 0.66, 0.70]], np.float32)
    plain = KittiDataset(FIXTURE, ["000001", "000008"], augment=AugmentConfig(paste_max=0))
    pasted = KittiDataset(
        FIXTURE, ["000001", "000008"], augment=AugmentConfig(paste_max=3),
        paste_positions=positions,
    )  # fmt: skip
    assert pasted._crops, "the fixture's cars make a crop bank"
    added = 0
    for epoch in range(6):
        plain.set_epoch(epoch)
        pasted.set_epoch(epoch)
        for i in range(2):
            added += len(pasted[i].targets) - len(plain[i].targets)
    assert added > 0


def test_occluding_box_stands_in_front_and_hides_part_of_the_vehicle() -> None:
    car = np.array([300, 100, 360, 140], np.float32)  # 60 x 40 px
    for seed in range(50):
        box = occluding_box(np.random.default_rng(seed), car, (90, 60), (736, 224), (0.25, 0.6))
        assert box is not None
        assert car[3] + 0.02 * 40 - 1e-3 <= box[3] <= car[3] + 0.15 * 40 + 1e-3  # lower: nearer
        assert 40 - 1e-3 <= box[3] - box[1] <= 1.3 * 40 + 1e-3  # and larger
        assert abs((box[2] - box[0]) / (box[3] - box[1]) - 1.5) < 1e-3  # the crop's aspect
        hidden = min(box[2], car[2]) - max(box[0], car[0])  # of the car's width, from one side
        assert 0.25 * 60 - 1e-3 <= hidden <= 0.6 * 60 + 1e-3
        assert box[0] <= car[0] or box[2] >= car[2]
    edge = np.array([0, 100, 40, 140], np.float32)  # hidden from the left would leave the canvas
    boxes = [occluding_box(np.random.default_rng(s), edge, (90, 60), (736, 224)) for s in range(20)]
    assert any(b is None for b in boxes) and all(b is None or b[0] >= 0 for b in boxes)


def test_dataset_occlusion_keeps_the_hidden_vehicle_and_adds_the_nearer_one() -> None:
    positions = np.array([[0.40, 0.50, 0.48, 0.75]], np.float32)
    fixed = {"paste_max": 0, "scale": 0.0, "translate": 0.0, "fliplr": 0.0}  # same targets
    frames = ["000001", "000008"]
    plain = KittiDataset(FIXTURE, frames, augment=AugmentConfig(**fixed), paste_positions=positions)
    occluded = KittiDataset(
        FIXTURE, frames, augment=AugmentConfig(**fixed, occlude=1.0), paste_positions=positions
    )

    def xyxy(targets) -> np.ndarray:
        cx, cy, w, h = targets[:, 1:].numpy().T
        return np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1)

    behind = 0
    for epoch in range(4):
        plain.set_epoch(epoch)
        occluded.set_epoch(epoch)
        for i in range(2):
            before, after = plain[i], occluded[i]
            hidden = len(after.ignore) - len(before.ignore)  # targets now ignore regions
            if len(after.targets) == len(before.targets):  # nowhere to stand: nothing pasted
                continue
            assert len(after.targets) == len(before.targets) - hidden + 1
            nearer, rest = xyxy(after.targets)[-1], xyxy(after.targets)[:-1]
            shares = inside_fraction(rest, nearer)[:, 0]  # of each, under the nearer
            assert (shares <= 0.6 + 1e-3).all()  # the rest shows at least 40 %
            behind += bool((shares > 0.05).any())  # the vehicle it stands in front of
    assert behind > 0


def test_bucket_sampler_batches_one_shape_and_is_seeded() -> None:
    dataset = KittiDataset(FIXTURE, ["000001", "000008"], imgsz=256)
    dataset.shapes[1] = (160, 256)  # pretend the second frame has another aspect
    dataset.buckets = {(96, 256): [0], (160, 256): [1]}
    sampler = BucketBatchSampler(dataset, batch_size=2, seed=3)
    batches = list(sampler)
    assert sorted(map(tuple, batches)) == [(0,), (1,)] and len(sampler) == 2
    sampler.set_epoch(1)
    assert list(BucketBatchSampler(dataset, 2, seed=3)) == batches
    assert dataset[1].image.shape == (3, 160, 256)


def test_paste_positions_file_is_checked(tmp_path: Path) -> None:
    good = tmp_path / "good.txt"
    good.write_text("0.1 0.4 0.2 0.6\n0.5 0.5 0.6 0.7\n")
    assert read_paste_positions(good).shape == (2, 4)
    bad = tmp_path / "bad.txt"
    bad.write_text("0.1 0.4 1.2 0.6\n")
    with pytest.raises(MonodistError, match="fractions"):
        read_paste_positions(bad)


def test_vehicle_group_merges_car_van_truck() -> None:
    from monodist.ap import GroundTruth
    from monodist.detections import Detections

    names = ("Car", "Van", "Truck", "Pedestrian")
    det = Detections(np.array([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10]], np.float32),
                     np.array([0.9, 0.8, 0.7], np.float32), np.array([1, 2, 3]), names)  # fmt: skip
    truth = GroundTruth(np.array([[0, 0, 10, 10], [40, 0, 50, 10]]), np.array([0, 3]))
    merged, group_truth = _as_group(det, truth, [0, 1, 2])
    assert merged.class_id.tolist() == [0, 0] and len(group_truth.xyxy) == 1


def _labels(boxes: list[list[float]], types: list[str]) -> FrameLabels:
    n = len(boxes)
    return FrameLabels(
        np.array(boxes, np.float32).reshape(-1, 4), tuple(types),
        np.full(n, 0.6, np.float32), np.full(n, 3, np.int64),
    )  # fmt: skip


def test_temporal_consistency_demotes_blips_and_bridges_gaps() -> None:
    car = [100.0, 100.0, 150.0, 140.0]
    moved = [104.0, 100.0, 154.0, 140.0]
    blip = [400.0, 50.0, 440.0, 80.0]
    frames = [
        _labels([car], ["Car"]),
        _labels([blip], ["Car"]),  # the car missed, a box nowhere else
        _labels([moved], ["Car"]),
    ]
    out = temporal_consistency(frames)
    assert out[0].types == ("Car",) and out[2].types == ("Car",)  # seen in a neighbour: kept
    middle = out[1]
    assert middle.types[0] == DONTCARE  # the blip: ignored, not taught
    assert middle.types[1] == "Car"  # the gap: bridged with the mean box
    assert np.allclose(middle.xyxy[1], [102, 100, 152, 140])
    assert temporal_consistency(frames[:1]) == frames[:1]


def test_temporal_consistency_keeps_dontcare_and_does_not_bridge_it() -> None:
    box = [10.0, 10.0, 40.0, 40.0]
    frames = [_labels([box], [DONTCARE]), _labels([], []), _labels([box], [DONTCARE])]
    out = temporal_consistency(frames)
    assert out[0].types == (DONTCARE,) and len(out[1]) == 0


@pytest.mark.usefixtures("one_torch_thread")
def test_train_cli_validates_on_another_folder_with_copy_paste_zoom_and_occlusion(
    tmp_path: Path,
) -> None:
    from typer.testing import CliRunner

    from monodist.cli import app
    from monodist.train.checkpoint import load_checkpoint

    positions = tmp_path / "positions.txt"
    positions.write_text("0.40 0.50 0.48 0.75\n0.60 0.50 0.66 0.70\n")
    out = tmp_path / "run"
    args = ["train", "--data", str(FIXTURE), "--val-data", str(FIXTURE), "--paste-positions",
            str(positions), "--zoom", "0.5", "--occlude", "0.5", "--epochs", "1", "--batch", "2",
            "--imgsz", "256", "--workers", "0", "--out", str(out), "-q"]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert (out / "val.txt").read_text().split() == ["000001", "000008"]
    checkpoint = load_checkpoint(out / "best.pt")
    assert {"AP50/vehicle", "AP70/vehicle", "mAP50"} <= set(checkpoint["metrics"])
    assert checkpoint["config"]["train"]["zoom"] == 0.5
    assert checkpoint["config"]["train"]["occlude"] == 0.5
    bad = CliRunner().invoke(app, [*args[:5], "--paste-positions", str(tmp_path / "none.txt")])
    assert bad.exit_code == 2
    bad = CliRunner().invoke(app, [*args[:5], "--zoom", "1.5"])
    assert bad.exit_code == 2 and "--zoom" in bad.output


def test_init_default_is_the_shipped_fine_tunable_checkpoint() -> None:
    from monodist.train.checkpoint import load_checkpoint, load_matching, load_state_dict
    from monodist.train.model import ModelConfig, build_model
    from monodist.train.trainer import init_path

    path = init_path(Path("default"))
    assert path.name == "default.pt" and path.stat().st_size < 15_000_000  # fp16
    ckpt = load_checkpoint(path)
    assert "train_state" not in ckpt and ckpt["config"]["model"]["arch"] == "cbam-yolov7-tiny"
    model = build_model(ModelConfig("cbam-yolov7-tiny", len(ckpt["names"])))
    matched, total = load_matching(model, load_state_dict(path))
    assert matched == total
    assert init_path(Path("runs/x.pt")) == Path("runs/x.pt")


def test_validation_frames_are_the_pixels_detect_feeds_the_model() -> None:
    """best.pt is picked by the trainer's validation AP: its frames must be shrunk exactly as
    `monodist.preprocess.letterbox` shrinks them at inference, or that AP drifts from eval's."""
    import cv2

    from monodist.preprocess import letterbox

    dataset = KittiDataset(FIXTURE, ["000001"], augment=None)
    sample = dataset[0]
    bgr = cv2.imread(str(FIXTURE / "image_2" / "000001.png"))
    tensor, _ = letterbox(bgr, sample.image.shape[1:], 32)  # same (H, W) rectangle
    expected = np.rint(tensor[0] * 255).astype(np.uint8)
    difference = np.abs(sample.image.numpy().astype(int) - expected.astype(int))
    assert difference.max() <= 1  # the same resize; letterbox's pad may round differently


def test_kitti_strip_is_centred_on_the_vehicles_inside_the_frame() -> None:
    # a 1280x720 frame: a strip of 1280 / (1242 / 375) = 386 rows
    cars = np.array([[100, 380, 200, 440], [600, 390, 700, 450], [900, 300, 1000, 900]])
    assert kitti_strip((1280, 720), cars) == (420 - 193, 386)  # median centre 420
    assert kitti_strip((1280, 720), np.zeros((0, 4))) == (360 - 193, 386)  # none: the middle
    lower = cars + np.array([0, 300, 0, 300])
    assert kitti_strip((1280, 720), lower) == (720 - 386, 386)  # at the bottom
    assert kitti_strip((1242, 375), cars) == (0, 375)  # already KITTI-shaped: the whole frame


def test_zoom_placement_makes_a_near_vehicle_of_a_far_one() -> None:
    config = AugmentConfig()  # zoom_height (0.45, 1.0), zoom_max 2.0
    car = np.array([[600, 180, 700, 280]], np.float32)  # 100 px tall in a 1242x375 frame
    kitti_wh, canvas_wh = (1242, 375), (736, 224)
    for seed in range(50):
        placement = zoom_placement(np.random.default_rng(seed), kitti_wh, canvas_wh, car, config)
        assert placement is not None and placement.sx <= 2.0
        x1, y1, x2, y2 = placement.map_boxes(car)[0]
        assert 0.45 * 224 - 1 <= y2 - y1 <= 200 + 1  # 200: the 2x cap
        assert 0 <= (x1 + x2) / 2 <= 736 and 0 <= (y1 + y2) / 2 <= 224
        # the enlarged frame covers the whole canvas: no grey border
        assert placement.ox <= 0 and placement.ox + round(1242 * placement.sx) >= 736
        assert placement.oy <= 0 and placement.oy + round(375 * placement.sy) >= 224
    far = np.array([[600, 180, 620, 200]], np.float32)  # 20 px: not without a 5x blow-up
    assert zoom_placement(np.random.default_rng(0), kitti_wh, canvas_wh, far, config) is None


def test_dataset_zoom_shows_vehicles_near() -> None:
    def tallest(augment: AugmentConfig) -> float:
        dataset = KittiDataset(FIXTURE, ["000008"], augment=augment)
        heights = []
        for epoch in range(6):
            dataset.set_epoch(epoch)
            heights.append(float(dataset[0].targets[:, 4].max()))
        return max(heights)

    # 000008's nearest car is 182 of 375 rows: 109 of the canvas's 224 at the letterbox scale
    assert tallest(AugmentConfig(zoom=0.0, scale=0.0)) < 115
    assert tallest(AugmentConfig(zoom=1.0, scale=0.0)) > 160
