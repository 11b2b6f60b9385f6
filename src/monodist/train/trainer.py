"""The training loop of `monodist train`, readable top to bottom.

`train(config)` splits the KITTI frames 7:3 (the paper's random split, fixed seed) or, with
`val_data`, trains on every frame of `data` and validates on another folder (the default
detector's by-drive split: frames of the same raw drive are near-copies, so a random split of
them measures memory, not generalisation). It builds the model, and runs SGD (momentum 0.937,
Nesterov; weight decay on conv weights only) with a linear warm-up and a cosine learning-rate
schedule, keeping an EMA of the weights (what gets saved, validated and exported). Each epoch it
measures AP on the held-out frames and writes `last.pt`, `best.pt` (best fitness: the mean of
vehicle AP50 and AP70, see `fitness_of`), `results.csv` and `train.log` into the output folder,
next to the split lists `train.txt` and `val.txt`.

Speed choices, measured on the 2-core AVX-512/AMX CPU this was written on (cbam-yolov7-tiny,
one SGD step of batch 8 at 640x224, 1 thread, configurations interleaved, best of 5): float32
1.95 s, channels-last 1.71 s, bf16 autocast 1.29 s, bf16 autocast + channels-last 0.89 s. So
models and inputs are channels-last, and `amp` means bfloat16 autocast on CPUs with native bf16
(float16 autocast with a gradient scaler on CUDA). Losses are always computed in float32.

`--resume` is exact: the loader order is seeded by (seed, epoch) and augmentation by
(seed, epoch, sample), and the checkpoint holds raw and EMA weights, optimizer, scaler and RNG
state, so an interrupted run continues as if it had not stopped. Within an epoch `last.pt` is
also written every `checkpoint_s` seconds (with the batches done and their loss sums): an epoch
of the default detector's pool takes 10-25 minutes on a 2-core CPU, and a session that stops
mid-epoch loses at most those seconds, not the epoch.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable
from copy import deepcopy
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from monodist import kitti
from monodist.ap import GroundTruth, box_iou, evaluate_ap
from monodist.detections import Detections
from monodist.errors import MonodistError
from monodist.train.augment import AugmentConfig, Placement
from monodist.train.checkpoint import (
    arch_of,
    load_checkpoint,
    load_matching,
    load_state_dict,
    save_checkpoint,
)
from monodist.train.data import (
    BucketBatchSampler,
    KittiDataset,
    collate,
    read_split,
    split_frames,
    write_split,
)
from monodist.train.loss import ASSIGNERS, LossConfig, YoloLoss
from monodist.train.model import ARCHS, ModelConfig, Yolo, build_model, decode_outputs

NOMINAL_BATCH = 64  # YOLO's weight decay is defined for this batch size


@dataclass
class TrainConfig:
    """Everything a run depends on; mirrors the `monodist train` options and is saved in
    every checkpoint (so `--resume` continues with the same settings)."""

    data: Path  # KITTI object folder: image_2/, label_2/ (calib/ not needed for training)
    out: Path = Path("runs/train")
    arch: str = "cbam-yolov7-tiny"
    epochs: int = 100
    batch: int = 8
    imgsz: int = 640  # long side of the input rectangle (a multiple of 32)
    device: str = "auto"  # "auto", "cpu", "cuda", "cuda:1"
    init: Path | None = None  # start from matching tensors of this checkpoint
    resume: bool = False  # continue out/last.pt
    split: float = 0.7  # train fraction of the random split; 1.0 = validate on the train frames
    seed: int = 0
    classes: tuple[str, ...] = kitti.DEFAULT_CLASSES
    ignore_types: tuple[str, ...] = kitti.DEFAULT_IGNORE_TYPES
    workers: int = 2
    lr0: float = 0.01
    lrf: float = 0.01  # final learning rate as a fraction of lr0
    momentum: float = 0.937
    weight_decay: float = 0.0005  # at batch 64, scaled by batch / 64
    warmup_epochs: float = 3.0
    warmup_momentum: float = 0.8
    warmup_bias_lr: float = 0.1
    augment: bool = True  # HSV jitter, horizontal flip, random scale and translate
    mosaic: bool = False
    zoom: float = 0.0  # probability of a near-vehicle close-up per sample (augment.zoom_placement)
    occlude: float = 0.0  # probability of a crop pasted in front of a vehicle (occluding_box)
    assign: str = "ota"  # "ota" (YOLOv7) or "yolov5"
    box: float = 0.05
    obj: float = 0.7
    cls: float = 0.3
    amp: bool = True  # autocast: float16 on CUDA, bfloat16 on CPUs with native bf16
    val_every: int = 1
    checkpoint_s: float = 300.0  # within an epoch, write last.pt this often (0: every batch)
    val_data: Path | None = None  # validate on this KITTI folder (all of it) instead of a split
    paste_positions: Path | None = None  # copy-paste: text file of normalised vehicle boxes
    # parts of the init kept as they are (FREEZABLE): a fine-tune on a small folder changes
    # only the rest, and a frozen backbone halves the step time
    freeze: tuple[str, ...] = ()
    conf_thres: float = 0.001  # validation NMS settings (YOLO's test.py values)
    iou_thres: float = 0.6


FREEZABLE = ("backbone", "neck")  # TrainConfig.freeze: the model's top-level parts but the head

# The EMA's update count a fine-tune (--init) starts at: decay 0.995, a memory of ~200 steps.
FINE_TUNE_EMA_UPDATES = 10_600

# Settings a resumed run may change; everything else comes from the checkpoint.
RESUME_OVERRIDES = (
    "data", "out", "epochs", "device", "workers", "resume", "val_data", "checkpoint_s",
)  # fmt: skip


@dataclass
class EpochStart:
    """Where an epoch begins: at batch 0, or where a mid-epoch checkpoint left it (the batches
    done, the sums of their (box, obj, cls) losses, and the seconds they took)."""

    batches: int = 0
    loss_sum: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seconds: float = 0.0


def train(config: TrainConfig, progress: bool = True) -> Path:
    """Train a detector; returns the path of the best checkpoint (best.pt)."""
    config = _check(config)
    out = Path(config.out)
    resumed = _load_resume(config) if config.resume else None
    if resumed is not None:
        config = _resumed_config(config, resumed)
    elif (out / "last.pt").exists():
        raise MonodistError(
            "already holds a training run (last.pt); use --resume or another --out", path=out
        )
    out.mkdir(parents=True, exist_ok=True)
    log = RunLog(out, progress)
    device = select_device(config.device)
    names = tuple(config.classes)

    # Data: the split is drawn once and written next to the checkpoints; a resumed run reads it.
    frame_ids = kitti.find_object_frames(config.data)
    if config.val_data is not None:  # every frame trains; validation is another folder
        train_ids, val_ids = frame_ids, kitti.find_object_frames(config.val_data)
        write_split(out, train_ids, val_ids)
    elif resumed is not None:
        train_ids, val_ids = read_split(out)
        unknown = sorted(set(train_ids + val_ids) - set(frame_ids))
        if unknown:
            raise MonodistError(
                f"frame {unknown[0]} of the saved split is not in the dataset", path=config.data
            )
    else:
        train_ids, val_ids = split_frames(frame_ids, config.split, config.seed)
        write_split(out, train_ids, val_ids)
    val_source = config.val_data or config.data
    log(
        f"data {config.data}: {len(train_ids)} train / {len(val_ids)} val frames"
        f"{f' (from {val_source})' if config.val_data else ''}, classes {', '.join(names)}"
    )

    # Model, optionally initialised from another checkpoint's matching tensors.
    torch.manual_seed(config.seed)
    model = build_model(ModelConfig(config.arch, len(names)))
    if config.init is not None and resumed is None:
        matched, total = load_matching(model, load_state_dict(init_path(config.init)))
        log(f"init {config.init}: {matched}/{total} tensors matched by name and shape")
        if matched == 0:
            raise MonodistError(f"no tensor fits {config.arch}", path=config.init)
    model = model.to(device, memory_format=torch.channels_last)
    for part in config.freeze:  # no gradients; train_one_epoch keeps their norms' stats
        getattr(model, part).requires_grad_(False)

    train_set, val_set = make_datasets(config, train_ids, val_ids, int(model.strides.max()))
    if not any(len(frame.boxes.xyxy) for frame in train_set.frames):
        raise MonodistError(
            f"no labelled box of {', '.join(names)} in the training frames: nothing to learn "
            "(check --classes against the label types)",
            path=config.data,
        )

    # Batches come from one input rectangle each (KITTI 736x224, 16:9 672x384, ...); workers
    # persist so that each keeps its decoded-image cache across epochs.
    train_sampler = BucketBatchSampler(train_set, config.batch, shuffle=True, seed=config.seed)
    loader_args = dict(
        num_workers=config.workers,
        collate_fn=collate,
        pin_memory=device.type == "cuda",
        persistent_workers=config.workers > 0,
    )
    train_loader = DataLoader(train_set, batch_sampler=train_sampler, **loader_args)
    val_loader = DataLoader(
        val_set, batch_sampler=BucketBatchSampler(val_set, config.batch, shuffle=False),
        **loader_args,
    )  # fmt: skip

    loss_config = LossConfig(box=config.box, obj=config.obj, cls=config.cls, assign=config.assign)
    compute_loss = YoloLoss(model.anchors, model.strides, len(names), config.imgsz, loss_config)
    optimizer = make_optimizer(model, config)
    ema = ModelEMA(model)
    if config.init is not None:
        # Fine-tuning: the init weights are already the EMA of a long run. A ramp restarted at 0
        # makes the EMA follow the first noisy steps and throw that average away; started warm,
        # it moves from the init towards what the new steps bring (with the biases' ramp below,
        # a restart of the shipped model lost 0.016 validation AP50 in its first epoch at lr0
        # 0.001; without both, 0.086 at lr0 0.002).
        ema.updates = FINE_TUNE_EMA_UPDATES
    amp_dtype = autocast_dtype(device) if config.amp else None
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    precision = str(amp_dtype).removeprefix("torch.") + " autocast" if amp_dtype else "float32"
    fit = _anchor_fit(train_set, model)
    shapes = ", ".join(f"{w}x{h} ({len(ids)})" for (h, w), ids in train_set.buckets.items())
    log(
        f"input {shapes}, device {device}, {precision}, "
        f"{fit:.1%} of training boxes fit an anchor (anchor_t 4.0)"
    )

    start_epoch, best_fitness, metrics, start = 0, -1.0, {}, EpochStart()
    if resumed is not None:
        start_epoch, best_fitness, metrics = _restore(resumed, model, ema, optimizer, scaler)
        start = EpochStart(**resumed["train_state"].get("epoch_start", {}))
        within = f" and {start.batches} batches of epoch {start_epoch + 1}" if start.batches else ""
        log(
            f"resume {out / 'last.pt'}: epoch {start_epoch} done{within}, "
            f"best fitness {best_fitness:.4f}"
        )

    results = ResultsCsv(out / "results.csv", names)
    for epoch in range(start_epoch, config.epochs):
        started = time.perf_counter() - start.seconds
        train_set.set_epoch(epoch)
        train_sampler.set_epoch(epoch, skip=start.batches)  # batches of this epoch still to do

        # (bound now: the last validation's figures, as this epoch has none yet)
        def save_within(
            done: EpochStart, epoch: int = epoch, metrics: dict = metrics, best=best_fitness
        ) -> None:
            ckpt = make_checkpoint(config, epoch, metrics, model, ema, optimizer, scaler, best)
            ckpt["train_state"]["epoch_start"] = asdict(done)
            save_checkpoint(out / "last.pt", ckpt)

        train_parts, lr = train_one_epoch(
            model, train_loader, compute_loss, optimizer, scaler, ema, config, epoch, progress,
            amp_dtype, start=start, save_within=save_within,
        )  # fmt: skip
        start = EpochStart()

        last_epoch = epoch + 1 == config.epochs
        if (epoch + 1) % config.val_every == 0 or last_epoch:
            metrics = validate(ema.ema, val_loader, val_set, device, config, amp_dtype)
        fitness = fitness_of(metrics)
        improved = not math.isnan(fitness) and fitness > best_fitness
        best_fitness = max(best_fitness, fitness) if improved else best_fitness
        elapsed = time.perf_counter() - started

        ckpt = make_checkpoint(
            config, epoch + 1, metrics, model, ema, optimizer, scaler, best_fitness
        )
        save_checkpoint(out / "last.pt", ckpt)
        if improved:
            save_checkpoint(out / "best.pt", {k: v for k, v in ckpt.items() if k != "train_state"})
        results.append(epoch + 1, elapsed, lr, train_parts, metrics)
        summary = " ".join(f"{k} {v:.4f}" for k, v in metrics.items() if not math.isnan(v))
        box, obj, cls = train_parts
        mark = " *" if improved else ""
        log(
            f"epoch {epoch + 1}/{config.epochs}: loss box {box:.4f} obj {obj:.4f} cls {cls:.4f}"
            f" | {summary} | {elapsed:.1f} s{mark}"
        )

    best = out / "best.pt"
    if not best.exists():  # never validated with a finite mAP: the last weights are the best known
        save_checkpoint(
            best, {k: v for k, v in load_checkpoint(out / "last.pt").items() if k != "train_state"}
        )
    log(f"done: best fitness {best_fitness:.4f}, {best}")
    return best


def train_one_epoch(
    model: Yolo,
    loader: DataLoader,
    compute_loss: YoloLoss,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    ema: ModelEMA,
    config: TrainConfig,
    epoch: int,
    progress: bool = True,
    amp_dtype: torch.dtype | None = None,
    start: EpochStart | None = None,
    save_within: Callable[[EpochStart], None] | None = None,
) -> tuple[list[float], float]:
    """One pass over the loader (the batches after `start.batches`, which the sampler skips);
    returns the mean (box, obj, cls) losses and the last lr. Every `config.checkpoint_s`
    seconds `save_within` gets the epoch's state so far (a mid-epoch checkpoint)."""
    model.train()
    for part in config.freeze:
        getattr(model, part).eval()
    start = start or EpochStart()
    device = next(model.parameters()).device
    n_batches = start.batches + len(loader)
    warmup_steps = round(config.warmup_epochs * n_batches)
    parts_sum, lr = torch.tensor(start.loss_sum), config.lr0
    began, saved = time.perf_counter() - start.seconds, time.perf_counter()
    bar = tqdm(loader, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress, leave=False)
    for i, batch in enumerate(bar, start=start.batches):
        lr = set_learning_rate(optimizer, config, epoch, epoch * n_batches + i, warmup_steps)
        images = batch.images.to(device, non_blocking=True).float().div_(255)
        images = images.contiguous(memory_format=torch.channels_last)
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            raw = model(images)
        loss, parts = compute_loss(raw, batch.targets, batch.ignore)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss is {loss.item()} at epoch {epoch + 1}, batch {i}")
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
        nn.utils.clip_grad_norm_(model.parameters(), max_norm=10.0)
        scaler.step(optimizer)
        scaler.update()
        ema.update(model)

        parts_sum += parts.cpu()
        box, obj, cls = (parts_sum / (i + 1)).tolist()
        bar.set_postfix(box=f"{box:.4f}", obj=f"{obj:.4f}", cls=f"{cls:.4f}", lr=f"{lr:.2e}")
        now = time.perf_counter()
        if save_within is not None and i + 1 < n_batches and now - saved >= config.checkpoint_s:
            box_sum, obj_sum, cls_sum = parts_sum.tolist()
            save_within(EpochStart(i + 1, (box_sum, obj_sum, cls_sum), now - began))
            saved = time.perf_counter()
    return (parts_sum / max(n_batches, 1)).tolist(), lr


def make_checkpoint(
    config: TrainConfig,
    epoch: int,
    metrics: dict[str, float],
    model: Yolo,
    ema: ModelEMA,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    best_fitness: float,
) -> dict[str, Any]:
    """The checkpoint dict (see monodist.train.checkpoint) after `epoch` completed epochs."""
    return {
        "state_dict": _cpu(ema.ema.state_dict()),
        "config": {
            "model": asdict(ModelConfig(config.arch, len(config.classes))),
            "train": _plain(config),
        },
        "names": list(config.classes),
        "training_data": f"{config.data} (KITTI layout, split {config.split}, seed {config.seed})",
        "epoch": epoch,
        "metrics": dict(metrics),
        "train_state": {
            "model": _cpu(model.state_dict()),
            "optimizer": optimizer.state_dict(),
            "ema_updates": ema.updates,
            "scaler": scaler.state_dict(),
            "best_fitness": best_fitness,
            "rng": _rng_state(),
        },
    }


# --- setup -----------------------------------------------------------------------------------


def autocast_dtype(device: torch.device) -> torch.dtype | None:
    """Mixed precision that pays: float16 on CUDA; bfloat16 on CPUs with native bf16 (AVX512-BF16
    or AMX), where it halves the step time; none on other CPUs, which would emulate it."""
    if device.type == "cuda":
        return torch.float16
    if device.type == "cpu" and (
        torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    ):
        return torch.bfloat16
    return None


def init_path(init: Path) -> Path:
    """`--init default` is the shipped default detector's checkpoint (models/default.pt, fp16
    weights and config), for fine-tuning it on one's own data; anything else is a file."""
    if str(init) != "default":
        return Path(init)
    from monodist.models import shipped_model

    path = shipped_model("default.pt")
    if path is None:
        raise MonodistError("this installation has no default checkpoint (models/default.pt)")
    return path


def select_device(name: str) -> torch.device:
    """ "auto" picks CUDA when there is one; asking for CUDA without one is an error, not a
    silent fallback to CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise MonodistError(f"unknown device {name!r} (use auto, cpu, cuda or cuda:N)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise MonodistError(f"device {name!r} asked for, but torch sees no CUDA GPU")
    return device


def make_datasets(
    config: TrainConfig, train_ids: list[str], val_ids: list[str], stride: int
) -> tuple[KittiDataset, KittiDataset]:
    """Train (augmented) and val datasets on the same input rectangle."""
    augment = None
    if config.augment:
        augment = AugmentConfig(
            mosaic=1.0 if config.mosaic else 0.0, zoom=config.zoom, occlude=config.occlude
        )
    positions = None
    if config.paste_positions is not None:
        positions = read_paste_positions(config.paste_positions)
    train_set = KittiDataset(
        config.data, train_ids, config.classes, config.imgsz, augment, config.ignore_types,
        seed=config.seed, stride=stride, paste_positions=positions,
    )  # fmt: skip
    val_set = KittiDataset(
        config.val_data or config.data, val_ids, config.classes, config.imgsz, None,
        config.ignore_types, stride=stride,
    )  # fmt: skip
    return train_set, val_set


def read_paste_positions(path: Path) -> np.ndarray:
    """(P, 4) vehicle boxes as fractions of their frame (x1 y1 x2 y2 a line), checked."""
    try:
        rows = np.loadtxt(path, dtype=np.float32, ndmin=2)
    except (OSError, ValueError) as error:
        raise MonodistError(f"cannot read paste positions ({error})", path=path) from None
    ok = (rows.shape[1:] == (4,) and len(rows) > 0 and np.isfinite(rows).all()
          and ((rows >= 0) & (rows <= 1)).all() and (rows[:, 2:] > rows[:, :2]).all())  # fmt: skip
    if not ok:
        raise MonodistError("paste positions must be rows of 4 fractions x1 y1 x2 y2", path=path)
    return rows


def _check(config: TrainConfig) -> TrainConfig:
    """Validate the settings that would otherwise fail deep inside the loop."""
    if config.arch not in ARCHS:
        raise MonodistError(f"unknown arch {config.arch!r}, expected one of {', '.join(ARCHS)}")
    if config.assign not in ASSIGNERS:
        raise MonodistError(f"unknown assign {config.assign!r}, expected one of {ASSIGNERS}")
    if not config.classes or len(set(config.classes)) != len(config.classes):
        raise MonodistError(f"classes must be distinct names, got {list(config.classes)}")
    for name, value in (
        ("epochs", config.epochs),
        ("batch", config.batch),
        ("imgsz", config.imgsz),
        ("val_every", config.val_every),
    ):
        if value < 1:
            raise MonodistError(f"{name} must be at least 1, got {value}")
    if config.imgsz % 32:
        raise MonodistError(f"imgsz {config.imgsz} is not a multiple of 32")
    unknown = sorted(set(config.freeze) - set(FREEZABLE))
    if unknown:
        raise MonodistError(f"cannot freeze {', '.join(unknown)}: only {', '.join(FREEZABLE)}")
    if config.freeze and config.init is None:
        raise MonodistError("freeze keeps parts of the --init model: give --init too")
    if not 0 < config.lr0 <= 1:  # torch refuses a negative rate only at the optimiser
        raise MonodistError(f"learning rate lr0 (--lr0) must be in (0, 1], got {config.lr0:g}")
    return replace(
        config,
        data=Path(config.data),
        out=Path(config.out),
        classes=tuple(config.classes),
        ignore_types=tuple(config.ignore_types),
        freeze=tuple(config.freeze),
    )


def _load_resume(config: TrainConfig) -> dict[str, Any]:
    path = Path(config.out) / "last.pt"
    if not path.is_file():
        raise MonodistError("nothing to resume: no last.pt in the output folder", path=config.out)
    ckpt = load_checkpoint(path, require_train_state=True)
    if arch_of(ckpt) != config.arch:
        raise MonodistError(
            f"checkpoint is {arch_of(ckpt)}, cannot resume it as {config.arch}", path=path
        )
    return ckpt


def _resumed_config(config: TrainConfig, ckpt: dict[str, Any]) -> TrainConfig:
    """The saved settings, except those a resumed run may change (RESUME_OVERRIDES)."""
    saved = ckpt["config"].get("train", {})
    known = {f.name for f in fields(TrainConfig)}
    values = {k: v for k, v in saved.items() if k in known and k not in RESUME_OVERRIDES}
    for key in ("classes", "ignore_types"):
        if key in values:
            values[key] = tuple(values[key])
    if values.get("init") is not None:
        values["init"] = Path(values["init"])
    resumed = replace(config, **values)
    if resumed.epochs <= ckpt["epoch"]:
        raise MonodistError(
            f"the run has done {ckpt['epoch']} epochs already; pass a larger --epochs to continue",
            path=Path(config.out) / "last.pt",
        )
    return resumed


def _restore(
    ckpt: dict[str, Any],
    model: Yolo,
    ema: ModelEMA,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
) -> tuple[int, float, dict[str, float]]:
    """Put raw weights, EMA, optimizer, scaler and RNG back; returns (epoch, best, metrics)."""
    state = ckpt["train_state"]
    model.load_state_dict(state["model"])
    ema.ema.load_state_dict(ckpt["state_dict"])
    ema.updates = int(state["ema_updates"])
    optimizer.load_state_dict(state["optimizer"])
    scaler.load_state_dict(state["scaler"])
    torch.set_rng_state(state["rng"]["torch"])
    if torch.cuda.is_available() and state["rng"].get("cuda"):
        torch.cuda.set_rng_state_all(state["rng"]["cuda"])
    return int(ckpt["epoch"]), float(state["best_fitness"]), dict(ckpt.get("metrics", {}))


def make_optimizer(model: nn.Module, config: TrainConfig) -> torch.optim.SGD:
    """SGD with three groups, as YOLOv5/7: [0] norm and other weights without decay,
    [1] conv/linear weights with decay, [2] biases (warmed up from warmup_bias_lr)."""
    no_decay, decay, biases = [], [], []
    for module in model.modules():
        for name, param in module.named_parameters(recurse=False):
            if not param.requires_grad:  # a frozen part (config.freeze)
                continue
            if name == "bias":
                biases.append(param)
            elif name == "weight" and isinstance(module, nn.Conv2d | nn.Linear):
                decay.append(param)
            else:  # BatchNorm weights, implicit-knowledge vectors, ...
                no_decay.append(param)
    trained = [param for param in model.parameters() if param.requires_grad]
    assert len(no_decay) + len(decay) + len(biases) == len(trained)
    weight_decay = config.weight_decay * config.batch / NOMINAL_BATCH
    return torch.optim.SGD(
        [
            {"params": no_decay, "weight_decay": 0.0},
            {"params": decay, "weight_decay": weight_decay},
            {"params": biases, "weight_decay": 0.0},
        ],
        lr=config.lr0,
        momentum=config.momentum,
        nesterov=True,
    )


def set_learning_rate(
    optimizer: torch.optim.Optimizer, config: TrainConfig, epoch: int, step: int, warmup_steps: int
) -> float:
    """Cosine decay per epoch from lr0 to lr0 * lrf; during warm-up the biases come down from
    warmup_bias_lr (from scratch; a fine-tune's ramp up from 0) while the other groups (and
    momentum) ramp up linearly. Returns group 1's lr."""
    cosine = (1 - math.cos(epoch * math.pi / config.epochs)) / 2 * (config.lrf - 1) + 1
    target = config.lr0 * cosine
    for j, group in enumerate(optimizer.param_groups):
        if step < warmup_steps:
            # biases come down from warmup_bias_lr when training from scratch; a fine-tune's
            # biases (the objectness priors among them) ramp up from 0 with the rest
            start = config.warmup_bias_lr if j == 2 and config.init is None else 0.0
            group["lr"] = float(np.interp(step, [0, warmup_steps], [start, target]))
            group["momentum"] = float(
                np.interp(step, [0, warmup_steps], [config.warmup_momentum, config.momentum])
            )
        else:
            group["lr"] = target
            group["momentum"] = config.momentum
    return optimizer.param_groups[1]["lr"]


class ModelEMA:
    """Exponential moving average of weights and buffers (YOLOv5's ModelEMA): the decay ramps
    up as 0.9999 * (1 - exp(-updates / 2000)), so early weights are forgotten quickly."""

    def __init__(self, model: nn.Module, decay: float = 0.9999, tau: float = 2000.0) -> None:
        self.ema = deepcopy(model).eval()
        for param in self.ema.parameters():
            param.requires_grad_(False)
        self.decay, self.tau, self.updates = decay, tau, 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.tau))
        current = model.state_dict()
        for name, value in self.ema.state_dict().items():
            if value.dtype.is_floating_point:
                value.mul_(d).add_(current[name].detach(), alpha=1 - d)
            else:
                value.copy_(current[name])


# --- validation ------------------------------------------------------------------------------


@torch.no_grad()
def validate(
    model: Yolo,
    loader: DataLoader,
    dataset: KittiDataset,
    device: torch.device,
    config: TrainConfig,
    amp_dtype: torch.dtype | None = None,
) -> dict[str, float]:
    """mAP@0.5 and AP per class of the model on the dataset (boxes mapped back to original
    frame pixels), and vehicle AP50 / AP70 when the classes include vehicles."""
    model.eval()
    names = dataset.classes
    detections: list[Detections] = [Detections.empty(names)] * len(dataset)
    for batch in loader:
        images = (
            batch.images.to(device).float().div_(255).contiguous(memory_format=torch.channels_last)
        )
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            raw = model(images)
        rows = decode_outputs([r.float() for r in raw], model.anchors, model.strides).cpu().numpy()
        for row, index, placement in zip(
            rows, batch.indices.tolist(), batch.placements.tolist(), strict=True
        ):
            sx, sy, ox, oy = placement
            detections[index] = postprocess(
                row,
                Placement(sx, sy, int(ox), int(oy)),
                dataset.frames[index].size,
                names,
                config.conf_thres,
                config.iou_thres,
            )
    truths = [dataset.ground_truth(i) for i in range(len(dataset))]
    metrics = evaluate_ap(detections, truths, names, iou_threshold=0.5).as_dict()
    vehicle_ids = [i for i, name in enumerate(names) if name in kitti.VEHICLES]
    if vehicle_ids:
        group = [_as_group(d, t, vehicle_ids) for d, t in zip(detections, truths, strict=True)]
        for iou in (0.5, 0.7):
            result = evaluate_ap([d for d, _ in group], [t for _, t in group], ("vehicle",), iou)
            metrics[f"AP{round(iou * 100)}/vehicle"] = float(result.ap[0])
    return metrics


def fitness_of(metrics: dict[str, float]) -> float:
    """What picks best.pt: the mean of vehicle AP50 and AP70 (finding vehicles and drawing their
    boxes tightly, which the distance step needs), else mAP50 for a model without vehicles."""
    if "AP50/vehicle" in metrics:
        return (metrics["AP50/vehicle"] + metrics["AP70/vehicle"]) / 2
    return metrics.get("mAP50", float("nan"))


def _as_group(
    detections: Detections, truth: GroundTruth, members: list[int]
) -> tuple[Detections, GroundTruth]:
    """One frame's detections and truth with the member classes merged into class 0 and the
    other classes dropped (class-agnostic inside the group, as `monodist eval`'s vehicle AP)."""
    keep = np.isin(detections.class_id, members)
    merged = Detections(
        detections.xyxy[keep], detections.score[keep], np.zeros(int(keep.sum()), np.int64),
        ("vehicle",),
    )  # fmt: skip
    mine = np.isin(truth.class_id, members)
    return merged, GroundTruth(
        truth.xyxy[mine], np.zeros(int(mine.sum()), np.int64), truth.ignore[mine],
        truth.ignore_regions,
    )  # fmt: skip


def postprocess(
    rows: np.ndarray,
    placement: Placement,
    size: tuple[int, int],
    names: tuple[str, ...],
    conf_thres: float,
    iou_thres: float,
    max_candidates: int = 3000,
    max_det: int = 300,
) -> Detections:
    """Decoded rows (N, 5 + nc) of one image -> Detections in original pixels (best class per
    box, score obj * cls, class-wise NMS)."""
    scores = rows[:, 5:] * rows[:, 4:5]
    class_id = scores.argmax(1)
    score = scores[np.arange(len(rows)), class_id]
    keep = np.flatnonzero(score > conf_thres)
    keep = keep[np.argsort(-score[keep], kind="stable")[:max_candidates]]
    cxcy, wh = rows[keep, :2], rows[keep, 2:4]
    xyxy = np.concatenate([cxcy - wh / 2, cxcy + wh / 2], 1)
    # Class-wise NMS in one pass: boxes of different classes are shifted apart.
    kept = nms(xyxy + class_id[keep, None] * 8192.0, score[keep], iou_thres)[:max_det]
    xyxy = placement.unmap_boxes(xyxy[kept])
    xyxy = xyxy.clip(0, np.array([size[0], size[1], size[0], size[1]], np.float32))
    return Detections(xyxy, score[keep][kept], class_id[keep][kept], names)


def nms(xyxy: np.ndarray, score: np.ndarray, iou_thres: float) -> np.ndarray:
    """Greedy non-maximum suppression; indices of the kept boxes, best first."""
    order = np.argsort(-score, kind="stable")
    kept = []
    while len(order):
        best, order = order[0], order[1:]
        kept.append(best)
        order = order[box_iou(xyxy[best : best + 1], xyxy[order])[0] <= iou_thres]
    return np.array(kept, np.int64)


def _anchor_fit(dataset: KittiDataset, model: Yolo, anchor_t: float = 4.0) -> float:
    """Share of training boxes (at input scale) that some anchor can predict (YOLO's BPR)."""
    wh = [
        (f.boxes.xyxy[:, 2:] - f.boxes.xyxy[:, :2]) * dataset.letterbox_placement(i).sx
        for i, f in enumerate(dataset.frames)
    ]
    wh = np.concatenate(wh) if wh else np.zeros((0, 2))
    if not len(wh):
        return float("nan")
    anchors = model.anchors.reshape(-1, 2).cpu().numpy()
    ratio = wh[:, None] / anchors[None]
    return float((np.maximum(ratio, 1 / ratio).max(-1) < anchor_t).any(1).mean())


# --- records ---------------------------------------------------------------------------------


class RunLog:
    """train.log in the output folder (and the console when progress is on)."""

    def __init__(self, out: Path, echo: bool) -> None:
        self.path, self.echo = out / "train.log", echo

    def __call__(self, message: str) -> None:
        with self.path.open("a", encoding="utf-8") as file:
            file.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")
        if self.echo:
            tqdm.write(message)


class ResultsCsv:
    """One row per epoch: losses, learning rate, mAP and AP per class."""

    def __init__(self, path: Path, names: tuple[str, ...]) -> None:
        self.path = path
        self.columns = ["epoch", "time_s", "lr", "box", "obj", "cls", "mAP50"]
        self.columns += [f"AP50/{name}" for name in names]
        if not path.exists():
            with path.open("w", newline="", encoding="utf-8") as file:
                csv.writer(file).writerow(self.columns)

    def append(
        self, epoch: int, seconds: float, lr: float, parts: list[float], metrics: dict[str, float]
    ) -> None:
        row = [epoch, f"{seconds:.1f}", f"{lr:.6g}", *(f"{p:.6g}" for p in parts)]
        row += [f"{metrics.get(c, float('nan')):.6g}" for c in self.columns[6:]]
        with self.path.open("a", newline="", encoding="utf-8") as file:
            csv.writer(file).writerow(row)


def _plain(config: TrainConfig) -> dict[str, Any]:
    """The config as weights_only-loadable values (str for paths, lists for tuples)."""
    values = asdict(config)
    for key, value in values.items():
        if isinstance(value, Path):
            values[key] = str(value)
        elif isinstance(value, tuple):
            values[key] = list(value)
    return values


def _cpu(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in state.items()}


def _rng_state() -> dict[str, Any]:
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []
    return {"torch": torch.get_rng_state(), "cuda": cuda}
