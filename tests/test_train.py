"""Training side: split, dataset, loss and assignment, trainer, checkpoints, resume and init."""

from __future__ import annotations

import csv
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from monodist.errors import MonodistError
from monodist.train import trainer
from monodist.train.augment import AugmentConfig, Placement, letterbox_placement
from monodist.train.checkpoint import load_checkpoint, load_matching, save_checkpoint
from monodist.train.data import KittiDataset, collate, input_shape, split_frames
from monodist.train.loss import LossConfig, Positives, YoloLoss
from monodist.train.model import ModelConfig, build_model
from monodist.train.trainer import TrainConfig, train

FIXTURE = Path(__file__).parent / "data" / "kitti_train"
SMALL = 256  # 256x96 inputs keep CPU steps around 0.1 s


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small_config(out: Path, **changes: object) -> TrainConfig:
    config = TrainConfig(data=FIXTURE, out=out, epochs=2, batch=2, imgsz=SMALL, workers=0)
    return replace(config, **changes)


# --- split and data --------------------------------------------------------------------------


def test_split_is_seeded_and_7_to_3() -> None:
    ids = [f"{i:06d}" for i in range(10)]
    train_ids, val_ids = split_frames(ids, 0.7, seed=0)
    assert len(train_ids) == 7 and len(val_ids) == 3
    assert sorted(train_ids + val_ids) == ids and not set(train_ids) & set(val_ids)
    assert split_frames(list(reversed(ids)), 0.7, seed=0) == (train_ids, val_ids)
    assert split_frames(ids, 0.7, seed=1) != (train_ids, val_ids)
    assert [len(part) for part in split_frames([f"{i}" for i in range(13)])] == [9, 4]
    assert split_frames(ids, 1.0) == (ids, ids)
    with pytest.raises(MonodistError):
        split_frames(ids, 0.0)


def test_input_rectangle_follows_kitti_frames() -> None:
    assert input_shape((1242, 375), 640) == (224, 736)  # what detect runs a KITTI frame at
    assert input_shape((1224, 370), 640) == (224, 736)
    assert input_shape((1242, 375), 1248) == (384, 1248)
    assert input_shape((640, 640), 640) == (640, 640)
    assert input_shape((375, 1242), 640) == (736, 224)
    with pytest.raises(MonodistError, match="multiple of the model stride"):
        input_shape((1242, 375), 650)


def test_dataset_letterboxes_and_keeps_boxes() -> None:
    dataset = KittiDataset(FIXTURE, ["000001", "000008"], imgsz=640)
    assert dataset.shape == (224, 736)
    sample = dataset[0]
    assert sample.image.shape == (3, 224, 736) and sample.image.dtype == torch.uint8
    assert sample.targets.shape == (3, 5) and sample.ignore.shape == (4, 4)
    # Back in frame pixels, the targets are the label boxes.
    cx, cy, w, h = sample.targets[:, 1:].T.numpy()
    placement = Placement(*sample.placement[:2].tolist(), *map(int, sample.placement[2:]))
    xyxy = placement.unmap_boxes(np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1))
    np.testing.assert_allclose(xyxy, dataset.ground_truth(0).xyxy, atol=1e-3)
    assert sample.targets[:, 0].tolist() == [2, 0, 4]

    batch = next(iter(DataLoader(dataset, batch_size=2, collate_fn=collate)))
    assert batch.images.shape == (2, 3, 224, 736)
    assert batch.targets.shape == (3 + 6, 6) and batch.targets[:, 0].tolist() == [0] * 3 + [1] * 6
    assert batch.ignore.shape == (8, 5)


def test_augmentation_is_seeded_per_epoch_and_sample() -> None:
    dataset = KittiDataset(
        FIXTURE, ["000001", "000008"], imgsz=640, augment=AugmentConfig(mosaic=0.5)
    )
    first, again = dataset[1], dataset[1]
    assert torch.equal(first.image, again.image) and torch.equal(first.targets, again.targets)
    dataset.set_epoch(1)
    assert not torch.equal(dataset[1].image, first.image)
    for epoch in range(6):  # boxes stay inside the canvas under flips, scales and mosaics
        dataset.set_epoch(epoch)
        for sample in (dataset[0], dataset[1]):
            cx, cy, w, h = sample.targets[:, 1:].T
            assert (w >= 2).all() and (h >= 2).all()
            assert (cx - w / 2 >= -1e-3).all() and (cx + w / 2 <= 736 + 1e-3).all()
            assert (cy - h / 2 >= -1e-3).all() and (cy + h / 2 <= 224 + 1e-3).all()


def test_label_that_disagrees_with_its_image_is_reported(tmp_path: Path) -> None:
    root = tmp_path / "training"
    shutil.copytree(FIXTURE, root)
    label = root / "label_2" / "000008.txt"
    label.write_text(label.read_text().replace("1241.00", "1900.00"))
    with pytest.raises(MonodistError, match=r"000008\.txt: .*outside its 1242x375 image"):
        KittiDataset(root, ["000001", "000008"])
    with pytest.raises(MonodistError, match=r"000008\.txt"):
        train(small_config(tmp_path / "run", data=root))


def test_missing_dataset_folder(tmp_path: Path) -> None:
    with pytest.raises(MonodistError, match="dataset folder not found"):
        train(small_config(tmp_path / "run", data=tmp_path / "nowhere"))


# --- loss and assignment ---------------------------------------------------------------------


def test_letterbox_placement_round_trip() -> None:
    placement = letterbox_placement((1242, 375), (640, 224))
    boxes = np.array([[0, 0, 1242, 375], [100, 50, 300, 200]], np.float32)
    np.testing.assert_allclose(placement.unmap_boxes(placement.map_boxes(boxes)), boxes, atol=1e-3)
    assert placement.map_boxes(boxes)[0, 2] == 640


def test_assignment_ota_refines_yolov5_candidates() -> None:
    model = build_model(ModelConfig("cbam-yolov7-tiny", 5))
    raw = [torch.zeros(2, 3, 96 // s, 256 // s, 10) for s in (8, 16, 32)]
    targets = torch.tensor(
        [[0, 0, 100.0, 40, 30, 20], [1, 3, 60, 50, 12, 40], [1, 1, 180, 30, 60, 30]]
    )
    yolov5 = YoloLoss(model.anchors, model.strides, 5, SMALL, LossConfig(assign="yolov5"))
    ota = YoloLoss(model.anchors, model.strides, 5, SMALL, LossConfig(assign="ota"))
    cand, pos = yolov5.assign(raw, targets), ota.assign(raw, targets)
    # Every box has candidates, among them the cell holding its centre at its level.
    assert set(cand.t.tolist()) == {0, 1, 2}

    def key(p: Positives) -> set[tuple[int, ...]]:
        rows = (p.level, p.b, p.a, p.gj, p.gi, p.t)
        return set(zip(*(x.tolist() for x in rows), strict=True))

    assert key(pos) <= key(cand) and set(pos.t.tolist()) == {0, 1, 2}
    predictions = list(
        zip(*(x.tolist() for x in (pos.level, pos.b, pos.a, pos.gj, pos.gi)), strict=True)
    )
    assert len(predictions) == len(set(predictions))  # one target per prediction
    centre = [(lv, gj, gi) for lv, b, a, gj, gi, t in key(cand) if t == 0]
    assert (0, 40 // 8, 100 // 8) in centre


def test_objectness_is_masked_inside_ignore_regions() -> None:
    model = build_model(ModelConfig("cbam-yolov7-tiny", 5))
    loss = YoloLoss(model.anchors, model.strides, 5, SMALL)
    p = torch.zeros(2, 3, 12, 32, 10)  # sigmoid(0) * 2 - 0.5 = 0.5: centres at cell centres
    ignore = torch.tensor([[1, 0.0, 0.0, 40.0, 24.0]])  # image 1, cells x 0..4, y 0..2
    weight = loss._objectness_weight(p, 0, ignore)
    assert weight[0].all() and not weight[1, :, :3, :5].any()
    assert weight[1].sum() == 3 * (12 * 32 - 3 * 5)


@pytest.mark.parametrize("assign", ["yolov5", "ota"])
def test_loss_is_finite_and_falls(assign: str) -> None:
    torch.manual_seed(0)
    dataset = KittiDataset(FIXTURE, ["000001", "000008"], imgsz=SMALL)
    batch = collate([dataset[0], dataset[1]])
    model = build_model(ModelConfig("cbam-yolov7-tiny", 5)).train()
    compute_loss = YoloLoss(model.anchors, model.strides, 5, SMALL, LossConfig(assign=assign))
    optimizer = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9, nesterov=True)
    images = batch.images.float() / 255
    losses = []
    for _ in range(10):
        loss, parts = compute_loss(model(images), batch.targets, batch.ignore)
        assert torch.isfinite(loss) and parts.shape == (3,) and (parts > 0).all()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    # OTA re-assigns every step (a lone P5 positive makes a level mean jump), so its loss is
    # noisy over 10 steps; the fixed YOLOv5 assignment must fall steadily.
    if assign == "yolov5":
        assert losses[-1] < 0.97 * losses[0], losses
        assert np.mean(losses[-3:]) < 0.98 * np.mean(losses[:3]), losses


# --- trainer, checkpoints, resume, init ------------------------------------------------------


def test_train_writes_checkpoints_and_resumes_exactly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    best = train(small_config(tmp_path / "a"), progress=False)
    out = tmp_path / "a"
    assert best == out / "best.pt"
    for name in ("last.pt", "best.pt", "train.txt", "val.txt", "results.csv", "train.log"):
        assert (out / name).is_file(), name
    assert len((out / "train.txt").read_text().split()) == 1
    assert len((out / "val.txt").read_text().split()) == 1

    ckpt = torch.load(out / "last.pt", weights_only=True)
    assert {"state_dict", "config", "names", "epoch", "metrics", "train_state"} <= ckpt.keys()
    assert ckpt["epoch"] == 2 and ckpt["names"] == ["Car", "Van", "Truck", "Pedestrian", "Cyclist"]
    assert ckpt["config"]["model"] == {"arch": "cbam-yolov7-tiny", "num_classes": 5}
    assert ckpt["config"]["train"]["imgsz"] == SMALL and "mAP50" in ckpt["metrics"]
    assert {"model", "optimizer", "ema_updates", "scaler", "rng"} <= ckpt["train_state"].keys()
    assert "train_state" not in torch.load(best, weights_only=True)

    # A 3-epoch run interrupted after epoch 2 and resumed == the same run in one go.
    straight = tmp_path / "b"
    train(small_config(straight, epochs=3), progress=False)
    out = tmp_path / "c"
    real_epoch = trainer.train_one_epoch

    def interrupted(*args: object, **kwargs: object) -> object:
        if args[7] == 2:  # the epoch index
            raise KeyboardInterrupt
        return real_epoch(*args, **kwargs)

    monkeypatch.setattr(trainer, "train_one_epoch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(small_config(out, epochs=3), progress=False)
    monkeypatch.setattr(trainer, "train_one_epoch", real_epoch)
    assert load_checkpoint(out / "last.pt")["epoch"] == 2
    train(small_config(out, epochs=3, resume=True), progress=False)
    resumed, direct = load_checkpoint(out / "last.pt"), load_checkpoint(straight / "last.pt")
    assert resumed["epoch"] == direct["epoch"] == 3
    for name, tensor in direct["state_dict"].items():
        assert torch.equal(resumed["state_dict"][name], tensor), name
    with (out / "results.csv").open() as file:
        assert [row["epoch"] for row in csv.DictReader(file)] == ["1", "2", "3"]

    with pytest.raises(MonodistError, match="cannot resume it as yolov7-tiny"):
        train(small_config(out, epochs=4, resume=True, arch="yolov7-tiny"), progress=False)
    with pytest.raises(MonodistError, match="3 epochs already"):
        train(small_config(out, epochs=3, resume=True), progress=False)
    with pytest.raises(MonodistError, match="already holds a training run"):
        train(small_config(out), progress=False)
    with pytest.raises(MonodistError, match="nothing to resume"):
        train(small_config(tmp_path / "empty", resume=True), progress=False)


def test_a_run_stopped_within_an_epoch_resumes_from_the_batch_it_reached(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # both frames train (split 1.0), one per batch: 2 batches an epoch; last.pt after each batch
    config = dict(epochs=2, batch=1, split=1.0, checkpoint_s=0.0)
    straight = tmp_path / "straight"
    train(small_config(straight, **config), progress=False)

    out = tmp_path / "stopped"
    real_save = trainer.save_checkpoint

    def stop_after_first_batch_of_epoch_2(path: Path, ckpt: dict) -> None:
        real_save(path, ckpt)
        if ckpt["epoch"] == 1 and ckpt.get("train_state", {}).get("epoch_start"):
            raise KeyboardInterrupt

    monkeypatch.setattr(trainer, "save_checkpoint", stop_after_first_batch_of_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        train(small_config(out, **config), progress=False)
    monkeypatch.setattr(trainer, "save_checkpoint", real_save)
    partial = load_checkpoint(out / "last.pt")
    assert partial["epoch"] == 1 and partial["train_state"]["epoch_start"]["batches"] == 1

    skipped: list[int] = []
    real_epoch = trainer.train_one_epoch

    def record(*args: object, **kwargs: object) -> object:
        skipped.append(kwargs["start"].batches)  # type: ignore[attr-defined]
        return real_epoch(*args, **kwargs)

    monkeypatch.setattr(trainer, "train_one_epoch", record)
    train(small_config(out, **config, resume=True), progress=False)
    assert skipped == [1]  # only epoch 2's second batch ran again
    assert "and 1 batches of epoch 2" in (out / "train.log").read_text()
    resumed, direct = load_checkpoint(out / "last.pt"), load_checkpoint(straight / "last.pt")
    assert resumed["epoch"] == direct["epoch"] == 2 and "epoch_start" not in resumed["train_state"]
    for name, tensor in direct["state_dict"].items():
        assert torch.equal(resumed["state_dict"][name], tensor), name
    with (out / "results.csv").open() as a, (straight / "results.csv").open() as b:
        losses = [[row[k] for k in ("box", "obj", "cls")] for row in csv.DictReader(a)]
        assert losses == [[row[k] for k in ("box", "obj", "cls")] for row in csv.DictReader(b)]


def test_init_copies_matching_tensors(tmp_path: Path) -> None:
    source = build_model(ModelConfig("yolov7-tiny", 80))
    target = build_model(ModelConfig("cbam-yolov7-tiny", 5))
    matched, total = load_matching(target, source.state_dict())
    assert 0 < matched < total  # CBAM tensors and the 80-class head rows do not match
    name = "backbone.stem.0.conv.weight"
    assert torch.equal(target.state_dict()[name], source.state_dict()[name])

    path = tmp_path / "yolov7-tiny.pt"
    save_checkpoint(
        path, {"state_dict": source.state_dict(), "config": {"model": {"arch": "yolov7-tiny"}}}
    )
    train(small_config(tmp_path / "run", init=path, epochs=1), progress=False)
    assert f"{matched}/{total} tensors matched" in (tmp_path / "run" / "train.log").read_text()

    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(MonodistError, match=r"junk\.pt: not a torch checkpoint"):
        train(small_config(tmp_path / "run2", init=tmp_path / "junk.pt"), progress=False)


def test_fine_tune_keeps_biases_and_ema_near_the_init() -> None:
    """From scratch the biases warm down from warmup_bias_lr and the EMA ramp starts at 0; a
    fine-tune (init) ramps its biases up from 0 and starts the EMA warm, so the first steps
    neither jolt the objectness priors nor replace the init's averaged weights."""
    model = build_model(ModelConfig("cbam-yolov7-tiny", 5))
    scratch = TrainConfig(data=Path("unused"), lr0=0.001, warmup_bias_lr=0.1)
    tune = replace(scratch, init=Path("default"))
    for config, first_bias_lr in ((scratch, 0.1), (tune, 0.0)):
        optimizer = trainer.make_optimizer(model, config)
        trainer.set_learning_rate(optimizer, config, epoch=0, step=0, warmup_steps=10)
        assert optimizer.param_groups[2]["lr"] == pytest.approx(first_bias_lr)
        assert optimizer.param_groups[1]["lr"] == 0.0
    ema = trainer.ModelEMA(model)
    ema.updates = trainer.FINE_TUNE_EMA_UPDATES
    before = ema.ema.state_dict()["backbone.stem.0.conv.weight"].clone()
    changed = {k: torch.zeros_like(v) for k, v in model.state_dict().items()}
    model.load_state_dict(changed)
    ema.update(model)  # one step of weights far off: the warm EMA moves by 1 - 0.995
    after = ema.ema.state_dict()["backbone.stem.0.conv.weight"]
    assert torch.allclose(after, before * 0.995, atol=1e-3 * before.abs().max())


def test_frozen_backbone_stays_as_the_init(tmp_path: Path) -> None:
    """`freeze=("backbone",)`: its weights and its norms' running statistics come out as they
    went in; the neck and head train."""
    init = build_model(ModelConfig("cbam-yolov7-tiny", 5))
    path = tmp_path / "init.pt"
    save_checkpoint(
        path, {"state_dict": init.state_dict(), "config": {"model": {"arch": "cbam-yolov7-tiny"}}}
    )
    config = small_config(tmp_path / "run", init=path, epochs=1, warmup_epochs=0.0)
    train(replace(config, freeze=("backbone",)), progress=False)
    raw = load_checkpoint(tmp_path / "run" / "last.pt")["train_state"]["model"]  # not the EMA
    before = init.state_dict()
    backbone = [n for n in before if n.startswith("backbone.")]
    assert all(torch.equal(raw[n], before[n]) for n in backbone)  # running stats too
    neck_stats = [n for n in before if n.startswith("neck.") and n.endswith(".running_mean")]
    assert all(not torch.equal(raw[n], before[n]) for n in neck_stats)  # the neck trained
    assert not torch.equal(raw["neck.spp.cv1.conv.weight"], before["neck.spp.cv1.conv.weight"])


def test_freeze_names_a_part_of_an_init(tmp_path: Path) -> None:
    with pytest.raises(MonodistError, match="cannot freeze head: only backbone, neck"):
        train(small_config(tmp_path, init=Path("default"), freeze=("head",)), progress=False)
    with pytest.raises(MonodistError, match="freeze keeps parts of the --init model"):
        train(small_config(tmp_path, freeze=("backbone",)), progress=False)
