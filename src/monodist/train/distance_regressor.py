"""Train the learned distance regressor on KITTI labels and export it to ONNX.

The model is a small MLP on the box-geometry features of `monodist.depth.features`. It has two
outputs per box: a point estimate of log depth, trained on the relative error |Z_hat / Z - 1|
(the abs_rel that distance benchmarks report, so near objects weigh as much as far ones), and a
log-variance of the log-depth residual around it, trained by Gaussian negative log-likelihood
with the point estimate held fixed, so the model also says how far to trust each answer. After
export, the 90 % intervals of learned and fused are calibrated on the training drives and half
of the held-out ones and stored in the model's metadata ("intervals", monodist.depth.calibrate);
the other held-out half gives the coverage figures of the model card.

KITTI 2D boxes are projections of the labelled 3D boxes (within about a pixel, clipped to the
image), which allows honest augmentation: every labelled 3D box is also moved to new places on
its ground plane, mirrored left-right, and projected again, clipped against the real image
border or a virtually shifted one. That multiplies the near, border-cut cars, the weak spot of
every box-geometry method. Held-out parts are whole recording drives, never random objects.

KITTI labels: Geiger, Lenz, Urtasun, CVPR 2012, CC BY-NC-SA 3.0.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from monodist.depth.calibrate import (
    box_outputs,
    calibration_drives,
    fit_methods,
    write_model_intervals,
)
from monodist.depth.dataset import (
    LabelBoxes,
    is_holdout,
    load_kitti_boxes,
    project_boxes,
    replace_boxes,
)
from monodist.depth.features import (
    BORDER_MARGIN_PX,
    CLASSES,
    FEATURE_NAMES,
    FEATURE_VERSION,
    border_cuts,
    box_features,
)
from monodist.depth.fused import (
    CueCalibration,
    FusedDistance,
    FusionCalibration,
    fuse_log,
    ground_cue,
    pinhole_cue,
)
from monodist.depth.ground import GroundDistance
from monodist.depth.interval import MIN_COUNT, gaussian
from monodist.depth.learned import LOG_VAR_RANGE, MODEL_FORMAT, LearnedDistance
from monodist.depth.metrics import binned_metrics
from monodist.errors import MonodistError


@dataclass(frozen=True)
class RegressorConfig:
    """Everything that decides the trained model; saved in the ONNX metadata and model card."""

    hidden: tuple[int, ...] = (64, 64)
    epochs: int = 120
    batch_size: int = 512
    lr: float = 3e-3
    weight_decay: float = 1e-4
    holdout_fraction: float = 0.2  # share of recording drives held out (stable hash per drive)
    split_seed: int = 0
    min_depth_m: float = 0.5  # labels closer than this (box centre beside the camera) are skipped
    max_depth_m: float = 100.0
    reposed_copies: int = 1  # moved-and-reprojected copies of every labelled box
    repose_depth_sigma: float = 0.25  # log-normal spread of the moved depth
    repose_lateral_sigma_m: float = 0.5
    crop_fraction: float = 0.3  # share of copies clipped against a virtually shifted border
    crop_max: float = 0.25  # a virtual border moves in by up to this share of the frame size
    flip: bool = True  # half the copies mirrored left-right
    point_loss: str = "rel"  # "rel": |Z_hat / Z - 1|; "log_l1": |log Z_hat - log Z|; "nll": joint
    seed: int = 0


# ---------------------------------------------------------------------------------------------
# Data: labelled boxes, moved 3D boxes projected again, features.


def _mirror(b: LabelBoxes) -> LabelBoxes:
    """The same scene mirrored left-right in 3D (x -> -x, yaw -> pi - yaw)."""
    return replace_boxes(b, lateral_m=-b.lateral_m, yaw=np.pi - b.yaw)


def _clip_to_window(
    xyxy: np.ndarray, window: np.ndarray, margin: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip boxes to per-box windows (x0, y0, x1, y1); cut flags and a keep mask (>= 2 px left)."""
    lo = np.concatenate([window[:, :2], window[:, :2]], axis=1)
    hi = np.concatenate([window[:, 2:], window[:, 2:]], axis=1)
    clipped = np.clip(xyxy, lo, hi)
    cuts = np.stack(
        [
            clipped[:, 0] <= window[:, 0] + margin,
            clipped[:, 1] <= window[:, 1] + margin,
            clipped[:, 2] >= window[:, 2] - margin,
            clipped[:, 3] >= window[:, 3] - margin,
        ],
        axis=1,
    )
    size = clipped[:, 2:] - clipped[:, :2]
    return clipped, cuts, (size >= 2.0).all(1)


def augmented(b: LabelBoxes, cfg: RegressorConfig, rng: np.random.Generator) -> tuple:
    """One set of moved copies of `b`: (xyxy, cuts, boxes) of the copies that stay visible.

    Each 3D box moves to depth Z * exp(N(0, sigma)) along roughly the same viewing ray (the
    lateral offset scales with depth, plus a little jitter), keeps its size, yaw and height
    below the camera, is mirrored with probability 1/2, and is projected and clipped against
    the real frame border or, for `crop_fraction` of the copies, a border moved inwards.
    """
    n = len(b)
    scale = np.exp(rng.normal(0.0, cfg.repose_depth_sigma, n))
    lateral = b.lateral_m * scale + rng.normal(0.0, cfg.repose_lateral_sigma_m, n)
    moved = replace_boxes(b, depth_m=b.depth_m * scale, lateral_m=lateral)
    if cfg.flip:
        mirror = rng.random(n) < 0.5
        flipped = _mirror(moved)
        moved = replace_boxes(
            moved,
            lateral_m=np.where(mirror, flipped.lateral_m, moved.lateral_m),
            yaw=np.where(mirror, flipped.yaw, moved.yaw),
        )
    xyxy, valid = project_boxes(moved)
    w, h = b.frame_w - 1, b.frame_h - 1
    window = np.stack([np.zeros(n), np.zeros(n), w, h], axis=1)
    crop = rng.random(n) < cfg.crop_fraction
    # A virtual border moved in on the left, right and bottom (the top is rarely cut in driving).
    shift = rng.uniform(0.0, cfg.crop_max, (n, 3)) * np.stack([w, w, h], axis=1)
    window[crop, 0] += shift[crop, 0]
    window[crop, 2] -= shift[crop, 1]
    window[crop, 3] -= shift[crop, 2]
    clipped, cuts, big_enough = _clip_to_window(xyxy, window, BORDER_MARGIN_PX)
    keep = valid & big_enough & (moved.depth_m >= cfg.min_depth_m)
    keep &= moved.depth_m <= cfg.max_depth_m
    return clipped[keep], cuts[keep], moved[keep]


def training_arrays(
    b: LabelBoxes, cfg: RegressorConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(X, log Z) of the labelled boxes plus `cfg.reposed_copies` moved copies of each."""
    feats = [box_features(b.xyxy, b.cls, b.intrinsics, b.frame_wh)]
    depths = [b.depth_m]
    for _ in range(cfg.reposed_copies):
        xyxy, cuts, moved = augmented(b, cfg, rng)
        feats.append(box_features(xyxy, moved.cls, moved.intrinsics, moved.frame_wh, cuts=cuts))
        depths.append(moved.depth_m)
    return np.concatenate(feats), np.log(np.concatenate(depths)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Model and loss.


class DistanceMLP(nn.Module):
    """features (N, F) -> (N, 2): log depth (point estimate) and log-variance of log depth.

    The feature standardisation (mean, std of the training features) is part of the model, so
    the ONNX takes raw features and nothing outside it has to know the statistics.
    """

    def __init__(self, n_features: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(n_features))
        self.register_buffer("std", torch.ones(n_features))
        layers: list[nn.Module] = []
        width = n_features
        for h in hidden:
            layers += [nn.Linear(width, h), nn.SiLU()]
            width = h
        layers.append(nn.Linear(width, 2))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std)


def regressor_loss(out: torch.Tensor, log_z: torch.Tensor, point_loss: str = "rel") -> torch.Tensor:
    """Point-estimate loss + Gaussian NLL of the log-variance head.

    "rel" is the relative absolute error |Z_hat / Z - 1| (what abs_rel measures; the ratio is
    capped at e^2 so a wild early guess cannot blow the gradient up); "log_l1" is |log Z_hat -
    log Z|. For both the NLL sees the point estimate detached: the variance explains the
    residual, it does not pull the point estimate towards boxes it finds easy. "nll" trains both
    heads by the joint Gaussian NLL of log depth (point = its mean, the log-normal median).
    """
    log_pred, log_var = out[:, 0], out[:, 1].clamp(-12.0, 6.0)
    if point_loss == "nll":
        resid = log_z - log_pred
        return (0.5 * (log_var + resid**2 * torch.exp(-log_var))).mean()
    if point_loss == "rel":
        point = (torch.exp((log_pred - log_z).clamp(max=2.0)) - 1.0).abs()
    elif point_loss == "log_l1":
        point = (log_pred - log_z).abs()
    else:
        raise ValueError(f"unknown point_loss {point_loss!r}")
    resid = log_z - log_pred.detach()
    nll = 0.5 * (log_var + resid**2 * torch.exp(-log_var))
    return point.mean() + nll.mean()


# ---------------------------------------------------------------------------------------------
# Training, evaluation, export.


@dataclass
class TrainReport:
    """What `train_distance` did: sizes, held-out figures, timings; written to the model card."""

    config: dict
    data_dirs: list[str]
    n_train_boxes: int
    n_train_rows: int
    holdout_drives: list[str]
    holdout_car_metrics: dict = field(default_factory=dict)
    # the 90 % intervals on the test half of the held-out drives (never used to calibrate)
    interval_test_drives: list[str] = field(default_factory=list)
    interval_car_metrics: dict = field(default_factory=dict)
    train_seconds: float = 0.0
    onnx_bytes: int = 0


def _fit(
    x: np.ndarray, y: np.ndarray, cfg: RegressorConfig, log: Callable[[str], None]
) -> DistanceMLP:
    torch.manual_seed(cfg.seed)
    model = DistanceMLP(x.shape[1], cfg.hidden)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    model.mean.copy_(xt.mean(0))
    # Flags and one-hot columns that never vary keep std 1 (no division by zero).
    std = xt.std(0)
    model.std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))
    steps = cfg.epochs * ((len(xt) + cfg.batch_size - 1) // cfg.batch_size)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=steps)
    gen = torch.Generator().manual_seed(cfg.seed)
    for epoch in range(cfg.epochs):
        perm = torch.randperm(len(xt), generator=gen)
        total = 0.0
        for i in range(0, len(xt), cfg.batch_size):
            idx = perm[i : i + cfg.batch_size]
            loss = regressor_loss(model(xt[idx]), yt[idx], cfg.point_loss)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
        if epoch % 20 == 0 or epoch == cfg.epochs - 1:
            log(f"epoch {epoch + 1}/{cfg.epochs} loss {total / len(xt):.4f}")
    return model.eval()


def _predict(model: DistanceMLP, x: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model(torch.from_numpy(x)).numpy()


# Std scales tried for the pinhole and ground cues when calibrating the fusion (inf: cue off).
_SCALES = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, float("inf"))


def calibrate_fusion(model: DistanceMLP, b: LabelBoxes, max_depth_m: float = 80.0) -> tuple:
    """FusionCalibration fitted on labelled boxes `b` (training drives), and its abs_rel.

    Biases are the median log residuals of the pinhole and ground cues; their std scales are
    searched on a grid (learned fixed at 1) for the lowest abs_rel of the fused depth; "inf"
    is on the grid, so the result is never worse on these boxes than the learned cue alone.
    The output factor scales the fused std (see below).
    """
    b = b[b.depth_m <= max_depth_m]
    cuts = border_cuts(b.xyxy, b.frame_wh)
    out = _predict(model, box_features(b.xyxy, b.cls, b.intrinsics, b.frame_wh, cuts=cuts))
    log_var = np.clip(out[:, 1].astype(np.float64), *LOG_VAR_RANGE)
    cues = {
        "pinhole": pinhole_cue(b.xyxy, b.cls, b.intrinsics, cuts),
        "ground": ground_cue(b.xyxy, b.intrinsics, cuts, GroundDistance()),
        "learned": (out[:, 0].astype(np.float64), np.exp(0.5 * log_var)),
    }
    log_gt = np.log(b.depth_m)
    bias = {}
    for name in ("pinhole", "ground"):
        log_z, std = cues[name]
        ok = np.isfinite(std)
        bias[name] = float(np.median(log_z[ok] - log_gt[ok])) if ok.any() else 0.0

    def calibration(sp: float, sg: float, output_scale: float = 1.0) -> FusionCalibration:
        return FusionCalibration(
            {
                "pinhole": CueCalibration(bias["pinhole"], sp),
                "ground": CueCalibration(bias["ground"], sg),
                "learned": CueCalibration(0.0, 1.0),
            },
            output_scale,
        )

    def abs_rel(cal: FusionCalibration) -> float:
        log_z, _ = fuse_log(cues, cal)
        return float(np.mean(np.abs(np.exp(log_z - log_gt) - 1.0)))

    scores = {(sp, sg): abs_rel(calibration(sp, sg)) for sp in _SCALES for sg in _SCALES}
    (sp, sg), best = min(scores.items(), key=lambda item: item[1])
    # The fused std shrinks with every cue as if they were independent; scale it so that its
    # residuals on these boxes look like the learned cue's alone. (Measured against the learned
    # cue rather than against 1: on its own training boxes the model is over-precise, and its
    # NLL-trained std is the better-calibrated reference on new drives.)
    log_z, std = fuse_log(cues, calibration(sp, sg))
    learned_log, learned_std = cues["learned"]
    ratio_fused = np.median(np.abs(log_z - log_gt) / std)
    ratio_learned = np.median(np.abs(learned_log - log_gt) / learned_std)
    scale = float(ratio_fused / ratio_learned)
    return calibration(sp, sg, scale), best, scores[(float("inf"), float("inf"))]


def export_onnx(model: DistanceMLP, out: Path, metadata: dict[str, object]) -> None:
    """Write the model as ONNX (input `features` (N, F), output `depth` (N, 2)), check it with
    onnx.checker and against PyTorch on random features."""
    import onnx

    out.parent.mkdir(parents=True, exist_ok=True)
    n_features = model.mean.numel()
    dummy = torch.zeros(4, n_features)
    with warnings.catch_warnings(), torch.no_grad():
        # The TorchScript exporter (as monodist.train.export uses: small graph, no dynamo
        # dependencies) says it is deprecated; that is known and not the user's concern.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (dummy,),
            str(out),
            input_names=["features"],
            output_names=["depth"],
            dynamic_axes={"features": {0: "n"}, "depth": {0: "n"}},
            opset_version=17,
            dynamo=False,
        )
    proto = onnx.load(str(out))
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(out))

    from monodist.runtime import import_onnxruntime

    ort = import_onnxruntime()
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    probe = (model.mean + model.std * torch.randn(64, n_features)).numpy().astype(np.float32)
    got = session.run(None, {"features": probe})[0]
    want = _predict(model, probe)
    if not np.allclose(got, want, atol=1e-4, rtol=1e-4):
        raise MonodistError("ONNX output differs from PyTorch", path=out)


def evaluate_cars(model: DistanceMLP, b: LabelBoxes, max_depth_m: float = 80.0) -> dict:
    """binned_metrics of the point estimate on the Car boxes of `b` with 0 < Z <= max_depth_m."""
    sel = b[(b.cls == CLASSES.index("Car")) & (b.depth_m > 0) & (b.depth_m <= max_depth_m)]
    x = box_features(sel.xyxy, sel.cls, sel.intrinsics, sel.frame_wh)
    pred = np.exp(_predict(model, x)[:, 0])
    return binned_metrics(pred, sel.depth_m, max_depth=max_depth_m)


def calibrate_intervals(
    path: Path, boxes: LabelBoxes, held: np.ndarray, min_count: int = MIN_COUNT
) -> tuple[list, dict]:
    """Calibrate the intervals of the regressor at `path` and store them in its metadata.

    Calibration boxes: every drive but the test half of the held-out ones
    (`monodist.depth.calibrate`); returns the test drives and the Car figures on them.
    """
    half = calibration_drives(boxes.drive)
    raw = {"learned": gaussian(), "fused": gaussian()}  # outputs to fit on: no notice
    learned = LearnedDistance(path, intervals=raw)
    methods = {"learned": learned, "fused": FusedDistance(learned)}
    calib = boxes[~held | half]
    source = f"{len(calib)} KITTI boxes of the training drives and half of the held-out ones"
    write_model_intervals(path, fit_methods(calib, methods, source, min_count))
    test = boxes[held & ~half & boxes.in_object_layout]
    test = test[(test.cls == CLASSES.index("Car")) & (test.depth_m <= 80.0)]
    if not len(test):
        return [], {}
    o = box_outputs(test, {"learned": LearnedDistance(path)})["learned"]
    metrics = binned_metrics(o["depth"], test.depth_m, interval=(o["lo"], o["hi"]))
    return sorted(set(test.drive.tolist())), metrics


def train_distance(
    data_dirs: list[Path],
    out: Path,
    config: RegressorConfig | None = None,
    log: Callable[[str], None] = print,
) -> TrainReport:
    """Train the regressor on KITTI label folders, evaluate it on held-out drives, export ONNX.

    data_dirs: KITTI object (label_2 + calib) or tracking (label_02 + calib) folders. An object
    folder finds its frame -> drive table (`frame_to_drive.csv`) in itself or a parent; without
    one, frames are their own groups. Drives picked by `is_holdout` are left out of training and
    their Car boxes (object layout) give the held-out figures. Also writes `<out>.json`, a card.
    """
    cfg = config or RegressorConfig()
    start = time.perf_counter()
    boxes = LabelBoxes.concat(load_kitti_boxes(Path(d)) for d in data_dirs)
    held = is_holdout(boxes.drive, cfg.holdout_fraction, cfg.split_seed)
    ok = (boxes.depth_m >= cfg.min_depth_m) & (boxes.depth_m <= cfg.max_depth_m)
    ok &= (boxes.height_m > 0) & (boxes.width_m > 0) & (boxes.length_m > 0)
    train = boxes[ok & ~held]
    if not len(train):
        raise MonodistError("no training boxes left after the drive hold-out", path=data_dirs[0])
    rng = np.random.default_rng(cfg.seed)
    x, y = training_arrays(train, cfg, rng)
    log(f"{len(train)} labelled boxes -> {len(x)} training rows; {held.sum()} boxes held out")
    model = _fit(x, y, cfg, log)
    fusion, fused_abs_rel, learned_abs_rel = calibrate_fusion(model, train)
    log(f"fusion on training drives: abs_rel {fused_abs_rel:.4f}, learned {learned_abs_rel:.4f}")

    # Held-out figures come from object-layout frames only, one box per real label, all depths
    # (as benchmarks/bench_distance.py counts them).
    test = boxes[held & boxes.in_object_layout]
    report = TrainReport(
        config=asdict(cfg),
        data_dirs=[str(d) for d in data_dirs],
        n_train_boxes=len(train),
        n_train_rows=len(x),
        holdout_drives=sorted(set(boxes.drive[held].tolist())),
        holdout_car_metrics=evaluate_cars(model, test) if len(test) else {},
        train_seconds=round(time.perf_counter() - start, 1),
    )
    metadata = {
        "format": MODEL_FORMAT,
        "feature_version": FEATURE_VERSION,
        "feature_names": list(FEATURE_NAMES),
        "classes": list(CLASSES),
        "outputs": ["log_depth", "log_var"],
        "training_data": "KITTI labels (Geiger et al., CVPR 2012), CC BY-NC-SA 3.0",
        "holdout": {"fraction": cfg.holdout_fraction, "seed": cfg.split_seed},
        "config": asdict(cfg),
        "fusion": fusion.to_json(),
    }
    export_onnx(model, out, metadata)
    log("calibrating the 90 % intervals of learned and fused")
    try:
        report.interval_test_drives, report.interval_car_metrics = calibrate_intervals(
            out, boxes[ok], held[ok]
        )
    except MonodistError as exc:  # too few boxes: the model's own std, as a Gaussian, stays
        log(f"intervals not calibrated: {exc}")
    report.onnx_bytes = out.stat().st_size
    card = out.with_suffix(".json")
    card.write_text(json.dumps(asdict(report) | {"metadata": metadata}, indent=2) + "\n")
    log(f"wrote {out} ({report.onnx_bytes} bytes) and {card}")
    return report
