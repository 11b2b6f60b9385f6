"""How far box geometry alone can range KITTI cars: the evidence behind the distance targets.

docs/distance-methods.md says the targets set for the distance step (AbsRel <= 0.05, RMSE <=
1.6 m, delta1 >= 0.97, AbsRel <= 0.10 at 0-10 m, on ground-truth Car boxes of held-out drives)
are out of reach of any method that sees only the box, the class and the intrinsics. This
script measures why, on the shipped regressor's own split:

1. Capacity. An MLP 4x wider and one layer deeper than the shipped one (3 x 256), trained four
   times longer without augmentation, is scored on the very boxes it was trained on (the
   training drives' object-layout Car boxes). A figure it cannot reach on boxes it has seen is
   beyond what these inputs determine: different depths give the same box.
2. Height oracle. The shipped model's held-out log residuals against the true car height's
   deviation from the median height: their correlation, and the AbsRel the model would have if
   each car's real height were known (residual plus log(H / median H), on boxes not cut by the
   border, whose pixel height is the car's whole height). What the oracle removes is the share
   of the error that only appearance (the kind of car) could remove.
3. Frame oracle. The held-out residual corrected by the mean residual of the *other* cars of the
   same frame, with the labels' depths, at the best weight of a grid (0 included): the most a
   per-frame correction (pitch, road slope, horizon from the other boxes) could give.
4. Twins. Labelled Car boxes (all drives) whose four edges, as viewing rays in the pixels of
   one KITTI camera, lie within a few pixels of a box from *another* drive: how far apart are
   their depths? The same box at different depths is ambiguity no method of the box removes.

KITTI labels: (c) KITTI Vision Benchmark Suite (Geiger, Lenz, Urtasun, CVPR 2012), CC BY-NC-SA.

Usage: python benchmarks/distance_limits.py [--labels DIR] [--tracking DIR] [--json OUT]
(needs torch; about two minutes on two cores)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from monodist.depth.dataset import LabelBoxes, is_holdout, load_kitti_boxes
from monodist.depth.features import CLASSES, border_cuts
from monodist.depth.learned import LearnedDistance
from monodist.depth.metrics import binned_metrics

LABELS = Path("/work/shared/data/kitti/object/labels_only")
TRACKING = Path("/work/shared/data/kitti/tracking/training")
TARGETS = {"abs_rel": 0.05, "rmse": 1.6, "delta1": 0.97, "abs_rel_0_10": 0.10}


def _summary(m: dict) -> dict:
    """The four target figures of binned_metrics output, plus the far bin's AbsRel."""
    return {
        "n": m["all"]["n"],
        "abs_rel": m["all"]["abs_rel"],
        "rmse": m["all"]["rmse"],
        "delta1": m["all"]["delta1"],
        "abs_rel_0_10": m["bins"]["0-10"]["abs_rel"],
        "abs_rel_gt20": m["bins"][">20"]["abs_rel"],
    }


def _cars(b: LabelBoxes) -> LabelBoxes:
    """Car boxes with 0 < z <= 80 m, as the benchmarks count them."""
    return b[(b.cls == CLASSES.index("Car")) & (b.depth_m > 0) & (b.depth_m <= 80)]


def capacity_floor(train: LabelBoxes) -> dict:
    """In-sample figures of a 3 x 256 MLP fitted to the labelled training boxes (no copies)."""
    import torch

    from monodist.train import distance_regressor as reg

    torch.set_num_threads(1)
    cfg = reg.RegressorConfig(
        hidden=(256, 256, 256), epochs=480, lr=2e-3, reposed_copies=0, crop_fraction=0.0
    )
    x, y = reg.training_arrays(train, cfg, np.random.default_rng(cfg.seed))
    model = reg._fit(x, y, cfg, lambda _: None)
    return _summary(reg.evaluate_cars(model, train[train.in_object_layout]))


def oracles(cars: LabelBoxes, model: LearnedDistance) -> dict:
    """The shipped model on held-out cars, with the height and frame oracles (see docstring)."""
    log_pred, _ = model.predict(cars.xyxy, cars.cls, cars.intrinsics, cars.frame_wh)
    resid = log_pred - np.log(cars.depth_m)  # (N,) log(Z_hat / z)
    height_dev = np.log(cars.height_m / np.median(cars.height_m))
    # A taller car than the median looks nearer than a median one would: residual ~ -height_dev.
    uncut = ~border_cuts(cars.xyxy, cars.frame_wh).any(1)
    with_height = np.where(uncut, resid + height_dev, resid)
    _, inverse, counts = np.unique(cars.frame.astype(str), return_inverse=True, return_counts=True)
    others = counts[inverse] - 1
    frame_sum = np.bincount(inverse, resid)[inverse]
    loo = np.where(others > 0, (frame_sum - resid) / np.maximum(others, 1), 0.0)

    def summary(r: np.ndarray) -> dict:
        return _summary(binned_metrics(cars.depth_m * np.exp(r), cars.depth_m))

    by_weight = {w: summary(resid - w * loo) for w in np.linspace(0.0, 1.0, 11)}
    weight = min(by_weight, key=lambda w: by_weight[w]["abs_rel"])
    return {
        "shipped": summary(resid),
        "height_oracle": summary(with_height),
        "frame_oracle": by_weight[weight] | {"weight": float(weight)},
        "corr_resid_height": float(np.corrcoef(resid[uncut], -height_dev[uncut])[0, 1]),
        "cars_with_other_cars": int((others > 0).sum()),
    }


def twins(cars: LabelBoxes, max_boxes: int = 4000) -> dict:
    """Median |z_twin / z - 1| over boxes that have twins from other drives (see docstring)."""
    centre = np.stack([cars.cx, cars.cy, cars.cx, cars.cy], axis=1)
    focal = np.stack([cars.fx, cars.fy, cars.fx, cars.fy], axis=1)
    rays = (cars.xyxy - centre) / focal * 721.5  # (N, 4) edges as rays, in KITTI P2 pixels
    cut = border_cuts(cars.xyxy, cars.frame_wh).any(1)
    groups = {
        "0-10 m, cut by the border": ((cars.depth_m <= 10) & cut, 3.0),
        "0-10 m, whole": ((cars.depth_m <= 10) & ~cut, 3.0),
        "40-80 m": (cars.depth_m > 40, 1.0),
    }
    out = {}
    for name, (sel, tol_px) in groups.items():
        idx = np.flatnonzero(sel)[:max_boxes]  # the first ones in load order: memory is n^2
        r, z, drive = rays[idx], cars.depth_m[idx], cars.drive[idx]
        gap = np.abs(r[:, None, :] - r[None, :, :]).max(2)  # (n, n) largest edge difference
        close = (gap <= tol_px) & (drive[:, None] != drive[None, :])
        spread = [np.median(np.abs(z[c] / z[i] - 1)) for i, c in enumerate(close) if c.any()]
        out[name] = {
            "boxes": len(idx),
            "with_twins": len(spread),
            "tolerance_px": tol_px,
            "median_rel_depth_gap": float(np.median(spread)) if spread else None,
        }
    return out


def markdown(result: dict) -> str:
    rows = [
        ("target", {**TARGETS, "n": "-", "abs_rel_gt20": None}),
        ("shipped learned, held-out drives", result["held_out"]["shipped"]),
        ("... if each car's true height were known", result["held_out"]["height_oracle"]),
        ("... corrected by the other cars of its frame", result["held_out"]["frame_oracle"]),
        ("3 x 256 MLP on its own training boxes", result["capacity_in_sample"]),
    ]

    def f(x: float | str | None) -> str:
        return "-" if x is None else x if isinstance(x, str) else f"{x:.3f}"

    lines = [
        "| Car boxes, 0 < z <= 80 m | n | AbsRel | RMSE m | d1 | AbsRel 0-10 | AbsRel >20 |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, m in rows:
        cells = [m["abs_rel"], m["rmse"], m["delta1"], m["abs_rel_0_10"], m["abs_rel_gt20"]]
        lines.append(f"| {name} | {m['n']} | " + " | ".join(f(c) for c in cells) + " |")
    corr = result["held_out"]["corr_resid_height"]
    weight = result["held_out"]["frame_oracle"]["weight"]
    lines.append(
        f"\nUncut held-out cars: correlation of the log residual with -log(H / median H) "
        f"{corr:.2f}. Frame correction weight: {weight:.1f}.\n"
    )
    lines += [
        "| Car boxes with a twin from another drive | boxes | with twins | edges within | "
        "median depth gap |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, t in result["twins"].items():
        gap = "-" if t["median_rel_depth_gap"] is None else f"{t['median_rel_depth_gap']:.1%}"
        lines.append(
            f"| {name} | {t['boxes']} | {t['with_twins']} | {t['tolerance_px']:g} px | {gap} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", type=Path, default=LABELS)
    parser.add_argument("--tracking", type=Path, default=TRACKING)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    model = LearnedDistance()
    model._load()
    split = model.metadata["holdout"]
    cfg = model.metadata["config"]
    dirs = [args.labels, args.tracking] if args.tracking.is_dir() else [args.labels]
    boxes = LabelBoxes.concat(load_kitti_boxes(d) for d in dirs)
    held = is_holdout(boxes.drive, split["fraction"], split["seed"])
    ok = (boxes.depth_m >= cfg["min_depth_m"]) & (boxes.depth_m <= cfg["max_depth_m"])
    result = {
        "held_out": oracles(_cars(boxes[held & boxes.in_object_layout]), model),
        "twins": twins(_cars(boxes)),
        "capacity_in_sample": capacity_floor(boxes[ok & ~held]),
    }
    print(markdown(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
