"""How closely int8 copies reproduce their fp32 model's boxes, on many unlabelled frames.

Validation AP on a few dozen labelled frames moves by a box or two between two nearly equal
int8 copies; agreement with fp32 on hundreds of frames shows the difference the copies make.
For each int8 model: the share of fp32's boxes (score >= --conf) that it finds again with the
same class at IoU >= 0.5 / 0.7 / 0.9, its box count, and the mean score difference on matches.
Frames: a random sample of --pool, leaving out --exclude (the calibration frames; files are
compared after resolving links). Use training-pool frames, never validation frames.

Usage: python benchmarks/int8_agreement.py --fp32 models/default.onnx
           --int8 models/default-int8.onnx [--int8 OTHER ...]
           --pool /work/cache/det3t15/train/image_2 --exclude /work/cache/calib200
           [--frames 400] [--seed 1]
"""

from __future__ import annotations

import argparse
import os
import random
from pathlib import Path

import cv2
import numpy as np

from monodist.ap import box_iou
from monodist.detections import Detections
from monodist.detector import OnnxDetector

IOUS = (0.5, 0.7, 0.9)


def agreement(reference: list[Detections], other: list[Detections]) -> tuple[list[float], float]:
    """Per IoU threshold, the share of reference boxes matched; mean |score difference|."""
    found = np.zeros(len(IOUS))
    diffs: list[float] = []
    total = sum(len(r.score) for r in reference)
    for r, q in zip(reference, other, strict=True):
        if len(r.score) == 0 or len(q.score) == 0:
            continue
        iou = box_iou(r.xyxy, q.xyxy) * (r.class_id[:, None] == q.class_id[None, :])
        best, which = iou.max(axis=1), iou.argmax(axis=1)
        found += [(best >= t).sum() for t in IOUS]
        diffs += list(np.abs(r.score - q.score[which])[best >= 0.5])
    return list(found / max(total, 1)), float(np.mean(diffs)) if diffs else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fp32", type=Path, required=True)
    parser.add_argument("--int8", type=Path, action="append", required=True)
    parser.add_argument("--pool", type=Path, required=True)
    parser.add_argument("--exclude", type=Path)
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--conf", type=float, default=0.25)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    excluded = {os.path.realpath(p) for p in args.exclude.iterdir()} if args.exclude else set()
    pool = [p for p in sorted(args.pool.iterdir()) if os.path.realpath(p) not in excluded]
    random.Random(args.seed).shuffle(pool)
    frames = [cv2.imread(str(p)) for p in pool[: args.frames]]
    reference = [OnnxDetector(args.fp32, conf=args.conf, threads=2)(f) for f in frames]
    print(f"{len(frames)} frames, {sum(len(r.score) for r in reference)} fp32 boxes")
    for path in args.int8:
        detector = OnnxDetector(path, conf=args.conf, threads=2)
        boxes = [detector(f) for f in frames]
        shares, diff = agreement(reference, boxes)
        print(f"{path}: {sum(len(b.score) for b in boxes)} boxes; fp32 boxes found at IoU "
              + " / ".join(f"{t}: {s:.3f}" for t, s in zip(IOUS, shares, strict=True))
              + f"; mean |score difference| {diff:.4f}")  # fmt: skip


if __name__ == "__main__":
    main()
