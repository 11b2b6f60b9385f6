"""A KITTI-shaped copy of a detector_data.py pool: every sample trains at KITTI's input.

The pool's KITTI-shaped samples (wider than `monodist.train.data.WIDE_ASPECT`, the rule
detector_data.py and the copy-paste use) are linked as they are; every other sample at least
--min-width px wide becomes one full-width strip of KITTI's aspect
(`monodist.train.augment.kitti_strip`: centred on its vehicles), its labels clipped to the
strip and those cut below 60 % of their height made DontCare (neither target nor background);
narrower samples are left out (a strip of a 480 px frame would be enlarged 1.5x at the KITTI
input). val/ and paste_positions.txt are linked from the pool. The fine-tunes on such copies
and why none was shipped: models/README.md, "What did not beat it".

Usage: python benchmarks/kitti_strips.py --data POOL --out OUT [--min-width 640]
       then: python benchmarks/train_default.py --data OUT --init models/default.pt ...
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

import cv2
import numpy as np

from monodist import kitti
from monodist.train.augment import clip_boxes, kitti_strip
from monodist.train.data import WIDE_ASPECT

MIN_VISIBLE = 0.6  # a label keeps its (clipped) box when this much of its height is inside


def strip_sample(image: np.ndarray, objects: list[kitti.KittiObject]):
    """The strip of one sample and its labels."""
    h, w = image.shape[:2]
    vehicles = np.array([o.bbox for o in objects if o.type in kitti.VEHICLES]).reshape(-1, 4)
    top, height = kitti_strip((w, h), vehicles)
    boxes = np.array([o.bbox for o in objects], np.float32).reshape(-1, 4) - [0, top, 0, top]
    clipped, keep, cut = clip_boxes(boxes, (w, height), min_size=1.0, min_visible=MIN_VISIBLE)
    out = []
    for obj, box, kept, was_cut in zip(objects, clipped, keep, cut, strict=True):
        if kept or was_cut:
            kind = obj.type if kept or obj.type == "DontCare" else "DontCare"
            out.append(dataclasses.replace(obj, type=kind, bbox=tuple(map(float, box))))
    return image[top : top + height], out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="detector_data.py's --out")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--min-width", type=int, default=640)
    args = parser.parse_args()
    images, labels = args.out / "train" / "image_2", args.out / "train" / "label_2"
    images.mkdir(parents=True, exist_ok=True)
    labels.mkdir(parents=True, exist_ok=True)
    for name in ("val", "paste_positions.txt"):
        if not (args.out / name).exists():
            os.symlink((args.data / name).resolve(), args.out / name)
    linked = strips = narrow = 0
    for path in sorted((args.data / "train" / "image_2").iterdir()):
        image = cv2.imread(str(path))
        objects = kitti.read_labels(args.data / "train" / "label_2" / f"{path.stem}.txt", True)
        h, w = image.shape[:2]
        if w / h > WIDE_ASPECT:
            (images / path.name).unlink(missing_ok=True)
            os.symlink(path.resolve(), images / path.name)
            kitti.write_labels(labels / f"{path.stem}.txt", objects)
            linked += 1
        elif w >= args.min_width:
            strip, kept = strip_sample(image, objects)
            quality = [cv2.IMWRITE_JPEG_QUALITY, 95]
            cv2.imwrite(str(images / f"{path.stem}_strip.jpg"), strip, quality)
            kitti.write_labels(labels / f"{path.stem}_strip.txt", kept)
            strips += 1
        else:
            narrow += 1
    print(f"{args.out}: {linked} KITTI-shaped samples linked, {strips} strips, {narrow} samples "
          f"under {args.min_width} px wide left out")  # fmt: skip


if __name__ == "__main__":
    main()
