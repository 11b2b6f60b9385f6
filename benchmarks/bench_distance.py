"""Every distance method on held-out KITTI ground-truth boxes, beside the paper's figures.

The held-out part is the set of recording drives the shipped regressor never saw (its metadata
give the split: `is_holdout(drive, fraction, seed)` over `frame_to_drive.csv`); objects of one
drive are never on both sides. For each held-out frame, all its labelled boxes (DontCare
dropped) go through pinhole, ground, learned and fused as one Detections, with the frame's P2
intrinsics and image size (looked up from P2's date, see monodist.depth.dataset). Metrics
compare the method's depth Z with the label's z, for Car boxes with 0 < z <= 80 m (truncated and
occluded ones as they come), overall and per range bin; other classes briefly. Also: how well
each method's depth_std_m is calibrated (share of boxes with |log(Z / z)| below the std of log
depth, ideally 68 %), and the learned model's size and speed (boxes/s through onnxruntime, one
thread, batched and per frame).

Camera height: the held-out Car 3D labels are also moved vertically, as if seen from a camera
1.3 m and 2.0 m above the road instead of KITTI's 1.65 m, projected again through P2 and
clipped to the frame; every method runs on those boxes (ground told the new height), which shows
what a rig unlike KITTI's does to each (1.65 m re-projected is the reference).

--cv additionally retrains the regressor recipe 5 times, once per by-drive fold, and reports
the pooled out-of-fold learned figures (needs torch; minutes).

KITTI labels: (c) KITTI Vision Benchmark Suite (Geiger, Lenz, Urtasun, CVPR 2012), CC BY-NC-SA.

Usage: python benchmarks/bench_distance.py [--labels DIR] [--json OUT] [--docs FILE] [--cv]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from monodist.camera import Intrinsics
from monodist.cpu import cpu_features
from monodist.depth.calibrate import box_outputs
from monodist.depth.dataset import (
    LabelBoxes,
    is_holdout,
    load_kitti_boxes,
    project_boxes,
    replace_boxes,
)
from monodist.depth.features import CLASSES
from monodist.depth.fused import FusedDistance
from monodist.depth.ground import KITTI_CAMERA_HEIGHT_M, GroundDistance, ground
from monodist.depth.learned import LearnedDistance
from monodist.depth.metrics import binned_metrics, depth_metrics
from monodist.distance import pinhole

LABELS = Path("/work/shared/data/kitti/object/labels_only")
TRACKING = Path("/work/shared/data/kitti/tracking/training")
DOC_START, DOC_END = "<!-- bench_distance:start -->", "<!-- bench_distance:end -->"
# "Vehicle-Related Distance Estimation Using Customized YOLOv7", KITTI, its own detector boxes
# and split: AbsRel, SqRel, RMSE overall, AbsRel per range bin.
PAPER = {
    "abs_rel": 0.134,
    "sq_rel": 1.528,
    "rmse": 4.253,
    "bins": {"0-10": 0.117, "10-20": 0.139, ">20": 0.173},
}


def run_methods(
    boxes: LabelBoxes, methods: dict[str, Callable]
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per method, (N,) depth and depth_std of every box, each frame run as one Detections."""
    out = box_outputs(boxes, methods)
    return {n: o["depth"] for n, o in out.items()}, {n: o["std"] for n, o in out.items()}


def camera_height_study(
    cars: LabelBoxes, methods: dict[str, Callable], heights: tuple[float, ...] = (1.3, 1.65, 2.0)
) -> dict[str, dict[str, float]]:
    """AbsRel per method on Car labels re-projected from other camera heights (see docstring)."""
    out = {}
    for height in heights:
        moved = replace_boxes(cars, bottom_m=cars.bottom_m + height - KITTI_CAMERA_HEIGHT_M)
        xyxy, valid = project_boxes(moved)
        hi = np.stack([cars.frame_w, cars.frame_h, cars.frame_w, cars.frame_h], 1) - 1
        xyxy = np.clip(xyxy, 0, hi)
        keep = valid & ((xyxy[:, 2:] - xyxy[:, :2]) >= 2).all(1)
        moved = replace_boxes(moved[keep], xyxy=xyxy[keep])
        runs = methods | {"ground": GroundDistance(camera_height_m=height)}
        depth, _ = run_methods(moved, runs)
        out[f"{height:g} m"] = {
            name: depth_metrics(d, moved.depth_m)["abs_rel"] for name, d in depth.items()
        }
    return out


def std_coverage(depth: np.ndarray, std: np.ndarray, gt: np.ndarray) -> float | None:
    """Share of boxes whose |log(Z / z)| is below their std of log depth (Gaussian: 0.683)."""
    ok = np.isfinite(depth) & (depth > 0)
    if not ok.any():
        return None
    log_std = np.where(np.isfinite(std[ok]), std[ok] / depth[ok], np.inf)
    return float(np.mean(np.abs(np.log(depth[ok] / gt[ok])) < log_std))


def learned_speed(model: LearnedDistance, boxes: LabelBoxes, frames: int = 300) -> dict:
    """boxes/s of LearnedDistance.predict: one batch of all boxes, and frame by frame."""
    k = Intrinsics(boxes.fx[0], boxes.fy[0], boxes.cx[0], boxes.cy[0])
    wh = (int(boxes.frame_w[0]), int(boxes.frame_h[0]))
    model.predict(boxes.xyxy[:8], boxes.cls[:8], k, wh)  # warm-up
    best = np.inf
    for _ in range(5):
        t = time.perf_counter()
        model.predict(boxes.xyxy, boxes.cls, k, wh)
        best = min(best, time.perf_counter() - t)
    f = boxes.frame.astype(str)
    groups = [np.nonzero(f == name)[0] for name in np.unique(f)[:frames]]
    t = time.perf_counter()
    for idx in groups:
        model.predict(boxes.xyxy[idx], boxes.cls[idx], k, wh)
    per_frame = time.perf_counter() - t
    n_frame_boxes = sum(len(i) for i in groups)
    return {
        "batch_boxes": len(boxes),
        "batch_boxes_per_s": round(len(boxes) / best),
        "frames": len(groups),
        "mean_boxes_per_frame": round(n_frame_boxes / len(groups), 2),
        "per_frame_ms": round(1000 * per_frame / len(groups), 3),
        "per_frame_boxes_per_s": round(n_frame_boxes / per_frame),
    }


def cross_validate(labels: Path, tracking: Path) -> dict:
    """Pooled out-of-fold learned figures on object Car boxes, 5 folds by drive (torch)."""
    import torch

    from monodist.depth.dataset import drive_folds
    from monodist.depth.features import box_features
    from monodist.train import distance_regressor as reg

    torch.set_num_threads(1)
    cfg = reg.RegressorConfig()
    dirs = [labels, tracking] if tracking.is_dir() else [labels]
    boxes = LabelBoxes.concat(load_kitti_boxes(d) for d in dirs)
    boxes = boxes[(boxes.depth_m >= cfg.min_depth_m) & (boxes.depth_m <= cfg.max_depth_m)]
    cars = load_kitti_boxes(labels)
    cars = cars[(cars.cls == 0) & (cars.depth_m > 0) & (cars.depth_m <= 80)]
    fold_b, fold_c = drive_folds(boxes.drive), drive_folds(cars.drive)
    pred = np.full(len(cars), np.nan)
    for k in range(5):
        x, y = reg.training_arrays(boxes[fold_b != k], cfg, np.random.default_rng(cfg.seed))
        model = reg._fit(x, y, cfg, lambda _: None)
        test = cars[fold_c == k]
        feats = box_features(test.xyxy, test.cls, test.intrinsics, test.frame_wh)
        pred[fold_c == k] = np.exp(reg._predict(model, feats)[:, 0])
    return binned_metrics(pred, cars.depth_m)


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def markdown_table(cars: dict[str, dict]) -> str:
    """One row per method (and the paper): overall metrics and abs_rel per range bin."""
    bins = ["0-10", "10-20", "20-40", "40-80", ">20"]
    head = "| method | n | AbsRel | SqRel | RMSE m | RMSElog | d1 | d2 | " + " | ".join(
        f"AbsRel {b}" for b in bins
    )
    lines = [head + " |", "|" + "---|" * (8 + len(bins))]
    p = PAPER
    paper_bins = " | ".join(_fmt(p["bins"].get(b)) for b in bins)
    lines.append(
        f"| paper (own boxes) | - | {p['abs_rel']:.3f} | {p['sq_rel']:.3f} | {p['rmse']:.3f} "
        f"| - | - | - | {paper_bins} |"
    )
    for name, m in cars.items():
        a = m["all"]
        per_bin = " | ".join(_fmt(m["bins"][b]["abs_rel"]) for b in bins)
        lines.append(
            f"| {name} | {a['n']} | {_fmt(a['abs_rel'])} | {_fmt(a['sq_rel'])} | "
            f"{_fmt(a['rmse'])} | {_fmt(a['rmse_log'])} | {_fmt(a['delta1'])} | "
            f"{_fmt(a['delta2'])} | {per_bin} |"
        )
    return "\n".join(lines)


def class_table(per_class: dict[str, dict[str, dict]]) -> str:
    """abs_rel / rmse / delta1 per class and method (0 < z <= 80 m)."""
    methods = list(next(iter(per_class.values())))
    head = "| class | n | " + " | ".join(f"{m} AbsRel / RMSE / d1" for m in methods) + " |"
    lines = [head, "|" + "---|" * (2 + len(methods))]
    for cls, by_method in per_class.items():
        n = next(iter(by_method.values()))["n"]
        cells = " | ".join(
            f"{_fmt(m['abs_rel'])} / {_fmt(m['rmse'], 2)} / {_fmt(m['delta1'], 2)}"
            for m in by_method.values()
        )
        lines.append(f"| {cls} | {n} | {cells} |")
    return "\n".join(lines)


def write_docs(path: Path, block: str) -> None:
    """Replace the text between the benchmark markers of `path` with `block`."""
    text = path.read_text()
    start, end = text.index(DOC_START) + len(DOC_START), text.index(DOC_END)
    path.write_text(text[:start] + "\n" + block + "\n" + text[end:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", type=Path, default=LABELS)
    parser.add_argument("--tracking", type=Path, default=TRACKING)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--docs", type=Path, help="markdown file with the benchmark markers")
    parser.add_argument("--cv", action="store_true", help="also 5-fold by-drive CV (torch)")
    args = parser.parse_args()

    learned = LearnedDistance()
    learned._load()
    split = learned.metadata["holdout"]
    boxes = load_kitti_boxes(args.labels)
    held = boxes[is_holdout(boxes.drive, split["fraction"], split["seed"])]
    fused = FusedDistance(learned=learned)
    methods = {"pinhole": pinhole, "ground": ground, "learned": learned, "fused": fused}
    depth, std = run_methods(held, methods)

    in_range = (held.depth_m > 0) & (held.depth_m <= 80)
    car = in_range & (held.cls == CLASSES.index("Car"))
    cars = {name: binned_metrics(depth[name][car], held.depth_m[car]) for name in methods}
    coverage = {
        name: std_coverage(depth[name][car], std[name][car], held.depth_m[car]) for name in methods
    }
    per_class = {}
    for cls in ("Car", "Van", "Truck", "Pedestrian", "Cyclist"):
        sel = in_range & (held.cls == CLASSES.index(cls))
        per_class[cls] = {n: depth_metrics(depth[n][sel], held.depth_m[sel]) for n in methods}
    heights = camera_height_study(held[car], methods)
    speed = learned_speed(learned, held)
    size = learned.model_path.stat().st_size
    result = {
        "holdout": split | {"drives": len(set(held.drive)), "frames": len(set(held.frame))},
        "cars": cars,
        "std_coverage_1sigma": coverage,
        "per_class": per_class,
        "camera_height_abs_rel": heights,
        "learned_model": {"path": str(learned.model_path), "bytes": size, **speed},
        "paper": PAPER,
    }
    if args.cv:
        result["cv_learned"] = cross_validate(args.labels, args.tracking)

    h = result["holdout"]
    block = [
        f"Held-out drives: {h['drives']} ({h['frames']} frames; fraction {h['fraction']}, seed "
        f"{h['seed']}). Ground-truth Car boxes, 0 < z <= 80 m, depth Z against the label's z.",
        "",
        markdown_table(cars),
        "",
        "Share of Car boxes within one predicted std (ideal 0.68): "
        + ", ".join(f"{k} {_fmt(v, 2)}" for k, v in coverage.items())
        + ".",
        "",
        class_table(per_class),
        "",
        "Car AbsRel when the same held-out labels are seen from another camera height "
        "(re-projected; ground told the height):",
        "",
        "| camera height | " + " | ".join(methods) + " |",
        "|" + "---|" * (1 + len(methods)),
        *(
            f"| {h} | " + " | ".join(_fmt(v) for v in row.values()) + " |"
            for h, row in heights.items()
        ),
        "",
        f"Learned model: {size / 1024:.1f} KiB; {speed['batch_boxes_per_s']:,} boxes/s in one "
        f"batch of {speed['batch_boxes']}, {speed['per_frame_ms']} ms per frame of "
        f"{speed['mean_boxes_per_frame']} boxes ({speed['per_frame_boxes_per_s']:,} boxes/s), "
        f"features + onnxruntime on CPU ({cpu_features().describe()}).",
    ]
    if args.cv:
        cv = result["cv_learned"]
        block += [
            "",
            "5-fold by-drive cross-validation of the learned recipe (pooled out-of-fold, all "
            f"{cv['all']['n']} Car boxes): AbsRel {_fmt(cv['all']['abs_rel'])}, RMSE "
            f"{_fmt(cv['all']['rmse'])} m, d1 {_fmt(cv['all']['delta1'])}, AbsRel 0-10 m "
            f"{_fmt(cv['bins']['0-10']['abs_rel'])}.",
        ]
    text = "\n".join(block)
    print(text)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    if args.docs:
        write_docs(args.docs, text)


if __name__ == "__main__":
    main()
