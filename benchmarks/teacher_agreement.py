"""How well the detector reproduces its teachers: on training frames against held-out drives.

The validation table compares the model with KITTI's labels, where the teachers' own misses set
a ceiling. This scores the model against what its recipe would teach instead: teacher labels
(`build_pseudo_dataset`, the frames taken as unlabelled stills) on the validation frames, beside
the labels it trained on for the frames of its pool whose source matches `--train-source`. A
model that scores far higher on the second has learned its training drives rather than
vehicles. Also prints the median shape of matched boxes (IoU >= 0.5, score >= 0.25) against
each label set, KITTI's included, for vehicles under and over 40 px.

Usage: python benchmarks/teacher_agreement.py --model models/default.onnx
           --val /work/cache/detector/val/object --pool /work/cache/detector/pseudo_stills
           --train-source kitti_road --teachers ../shared/teachers --work /tmp/agreement
           [--teacher fastestdet --teacher yolo-fastestv2 ...]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from detector_data import SUBDIRS, link  # benchmarks/, beside this script

from monodist import kitti
from monodist.detector import OnnxDetector
from monodist.evaluate import AP_CONF, AP_NMS_IOU, EvalConfig, evaluate
from monodist.io.sources import read_image
from monodist.postprocess import box_iou
from monodist.train.pseudolabel import build_pseudo_dataset


def training_view(pool: Path, source: str, out: Path) -> Path:
    """Symlinks to the pool's frames whose source path contains `source` (a KITTI folder)."""
    with open(pool / "frames.csv", newline="") as f:
        ids = [row["id"] for row in csv.DictReader(f) if source in row["source"]]
    for sub in SUBDIRS:
        for frame_id in ids:
            (src,) = (pool / sub).glob(f"{frame_id}.*")
            link(src, out / sub / src.name)
    return out


def box_shape(detector: OnnxDetector, folder: Path) -> str:
    """Median height and width ratios of matched vehicles to their labels, under / over 40 px
    (unoccluded or partly occluded, truncated <= 0.3; pseudo-labels pass as unknown, -1)."""
    ratios: list[tuple[float, float, float]] = []  # (label height, h ratio, w ratio)
    for image in sorted((folder / "image_2").iterdir()):
        dets = detector(read_image(image))
        boxes = dets.xyxy[np.isin(dets.class_names, kitti.VEHICLES)]
        for obj in kitti.read_labels(folder / "label_2" / f"{image.stem}.txt"):
            if obj.type not in kitti.VEHICLES or obj.truncated > 0.3 or obj.occluded > 1:
                continue
            g = np.array(obj.bbox, np.float32)
            overlap = box_iou(g, boxes)
            if len(overlap) and overlap.max() >= 0.5:
                d = boxes[overlap.argmax()]
                gh, gw = g[3] - g[1], g[2] - g[0]
                ratios.append((gh, (d[3] - d[1]) / gh, (d[2] - d[0]) / gw))
    r = np.array(ratios).reshape(-1, 3)
    parts = []
    for name, m in (("< 40 px", r[:, 0] < 40), (">= 40 px", r[:, 0] >= 40)):
        if m.any():
            h, w = np.median(r[m, 1]), np.median(r[m, 2])
            parts.append(f"{name}: n {m.sum()}, height {h:.2f}, width {w:.2f}")
    return "; ".join(parts) or "no matches"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--val", type=Path, required=True, help="validation KITTI folder")
    parser.add_argument("--pool", type=Path, required=True, help="a pseudo-labelled pool part")
    parser.add_argument("--train-source", required=True, help="pool frames whose source has this")
    parser.add_argument("--teachers", type=Path, required=True)
    parser.add_argument("--teacher", action="append", default=None, help="default: all")
    parser.add_argument("--work", type=Path, required=True, help="folder for the label sets")
    args = parser.parse_args()

    val_images = sorted((args.val / "image_2").iterdir())
    # one label set per teacher choice, reused by later runs with the same teachers
    val_teacher = args.work / ("val_labels_" + "+".join(sorted(args.teacher or ["all"])))
    if not (val_teacher / "frames.csv").exists():
        build_pseudo_dataset(
            val_teacher, kitti_dirs=[], videos=[], stills=val_images,
            teachers_dir=args.teachers, teacher_names=args.teacher, threads=1,
        )  # fmt: skip
    train = training_view(args.pool, args.train_source, args.work / "train_frames")

    detector = OnnxDetector(args.model, conf=AP_CONF, iou=AP_NMS_IOU, threads=2)
    shapes = OnnxDetector(args.model, conf=0.25, iou=0.6, threads=2)
    rows = [
        ("validation frames, teacher labels", val_teacher),
        (f"training frames ({args.train_source}), the labels it trained on", train),
        ("validation frames, KITTI labels", args.val),
    ]
    print(f"model {args.model.name}")
    print("| frames, labels | vehicle AP50 / AP70 | matched box / label (median) |")
    print("|---|---:|---|")
    for name, data in rows:
        a = evaluate(EvalConfig(data=data, model=args.model), detector=detector).detection
        ap = f"{a['vehicle']['ap50']:.3f} / {a['vehicle']['ap70']:.3f}"
        print(f"| {name} | {ap} | {box_shape(shapes, data)} |")


if __name__ == "__main__":
    main()
