"""How the detector's input size trades AP50, AP70 and time, per labelled vehicle height.

One model at several `--imgsz` on labelled KITTI frames (the by-drive validation frames): vehicle
AP50 / AP70 by the code of `monodist eval`; the share of labelled vehicles matched at IoU 0.5 /
0.7 (`monodist eval`'s one-to-one matching) in four height bands (score >= 0.25, from the
boxes of the AP: NMS at IoU 0.6, where `detect` uses 0.45), and how many are found at IoU 0.5
per KITTI occlusion level (fully visible, partly, largely occluded); the boxes that overlap no label
(IoU < 0.3) and lie not half inside a DontCare region (the AP's rule), nearly all false; and
the detector's time per frame (letterbox, model and NMS). `--two-pass N` adds a row that runs
the smallest `--imgsz` and input N and keeps N's boxes under `--small` px only (class-aware NMS
over both): each size from the input that boxes it best. models/README.md ("Where AP70 is
lost") has the figures.

Usage: python benchmarks/input_size.py --data VAL/object [--model M] [--imgsz 640 --imgsz 1248]
           [--two-pass 1248 --small 45] [--threads 2]
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import cv2
import numpy as np

from monodist import kitti
from monodist.ap import REGION_OVERLAP, box_iou, inside_fraction
from monodist.detections import Detections
from monodist.detector import OnnxDetector, default_model_path
from monodist.evaluate import (
    AP_CONF,
    AP_NMS_IOU,
    detection_ap,
    ground_truth,
    match_detections,
    model_class_groups,
)
from monodist.postprocess import batched_nms
from monodist.preprocess import letterbox_shape

HEIGHTS = (0.0, 25.0, 40.0, 80.0, np.inf)  # px; KITTI's moderate and easy minima: 25, 40
SCORE = 0.25  # what detect keeps by default


OCCLUSION = ("fully visible", "partly occluded", "largely occluded")  # KITTI's occluded 0, 1, 2


def found_by_height(
    runs: list[Detections], frames: list[kitti.LabelledFrame]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray, np.ndarray]:
    """(labelled vehicles per band, found at IoU 0.5, found at IoU 0.7, boxes near no label,
    labelled vehicles per KITTI occlusion level 0-2, found at IoU 0.5)."""
    bands = len(HEIGHTS) - 1
    total, loose, tight, stray = np.zeros(bands), np.zeros(bands), np.zeros(bands), 0
    occ_total, occ_found = np.zeros(len(OCCLUSION)), np.zeros(len(OCCLUSION))
    vehicle_ids = model_class_groups(runs[0].names, ("vehicle",))["vehicle"] if runs else []
    for dets, frame in zip(runs, frames, strict=True):
        mine = dets[(dets.score >= SCORE) & np.isin(dets.class_id, vehicle_ids)]
        vehicles = [o for o in frame.objects if o.type in kitti.VEHICLES]
        truth = np.array([o.bbox for o in vehicles]).reshape(-1, 4)
        labels = np.array([o.bbox for o in frame.objects]).reshape(-1, 4)  # DontCare too
        regions = ground_truth(frame.objects, "vehicle").ignore_regions  # DontCare, as the AP
        band = np.searchsorted(HEIGHTS, truth[:, 3] - truth[:, 1], side="right") - 1
        np.add.at(total, band, 1)
        matched = match_detections(mine, truth, 0.5) >= 0
        np.add.at(loose, band, matched)
        # KITTI's 3 (unknown) counts as largely occluded
        occlusion = np.clip([o.occluded for o in vehicles], 0, 2).astype(int)
        np.add.at(occ_total, occlusion, 1)
        np.add.at(occ_found, occlusion, matched)
        np.add.at(tight, band, match_detections(mine, truth, 0.7) >= 0)
        near = box_iou(mine.xyxy, labels).max(1) >= 0.3 if len(labels) else np.zeros(len(mine))
        inside = (inside_fraction(mine.xyxy, regions) > REGION_OVERLAP).any(1)
        stray += int((~near & ~inside).sum())
    return total, loose, tight, stray, occ_total, occ_found


def two_pass(plain: Detections, large: Detections, small: float) -> Detections:
    """`plain`'s boxes and `large`'s boxes under `small` px tall, after class-aware NMS."""
    picked = large[large.height < small]
    xyxy = np.concatenate([plain.xyxy, picked.xyxy])
    score = np.concatenate([plain.score, picked.score])
    class_id = np.concatenate([plain.class_id, picked.class_id])
    keep = batched_nms(xyxy, score, class_id, AP_NMS_IOU)
    return Detections(xyxy[keep], score[keep], class_id[keep], plain.names)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="KITTI object or tracking folder")
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--imgsz", type=int, action="append", help="repeatable; default 640, 1248")
    parser.add_argument("--two-pass", type=int, default=None, help="second input size")
    parser.add_argument("--small", type=float, default=45.0, help="px: the second pass's boxes")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    model = args.model or default_model_path()
    frames = kitti.labelled_frames(args.data, need_images=True)
    images = [cv2.imread(str(f.image)) for f in frames]
    sizes = sorted(set(args.imgsz or [640, 1248]) | ({args.two_pass} if args.two_pass else set()))
    runs: dict[str, list[Detections]] = {}
    ms: dict[str, float] = {}
    shapes: dict[str, str] = {}
    for size in sizes:
        detector = OnnxDetector(
            model, imgsz=size, conf=AP_CONF, iou=AP_NMS_IOU, threads=args.threads
        )
        detector(images[0])  # warm-up
        start = time.perf_counter()
        runs[str(size)] = [detector(image) for image in images]
        ms[str(size)] = 1000 * (time.perf_counter() - start) / len(images)
        h, w = letterbox_shape(images[0].shape[:2], size)
        shapes[str(size)] = f"{w}x{h}"
    if args.two_pass:
        first, second = str(min(sizes)), str(args.two_pass)
        name = f"{first} + {second} under {args.small:g} px"
        runs[name] = [
            two_pass(a, b, args.small) for a, b in zip(runs[first], runs[second], strict=True)
        ]
        ms[name] = ms[first] + ms[second]
        shapes[name] = f"{shapes[first]} + {shapes[second]}"

    print(f"{args.data}: {len(frames)} frames, model {model}")
    bands = [f"{lo:g}-{hi:g} px" for lo, hi in itertools.pairwise(HEIGHTS)]
    header = ["--imgsz", "input", "vehicle AP50 / AP70", *bands, "boxes near no label",
              *(f"{o} (IoU 0.5)" for o in OCCLUSION), "ms"]  # fmt: skip
    print("| " + " | ".join(header) + " |")
    print("|---|---|" + "---:|" * (len(header) - 2))
    for name, dets in runs.items():
        ap = detection_ap(dets, [f.objects for f in frames], ("vehicle",))["vehicle"]
        total, loose, tight, stray, occ_total, occ_found = found_by_height(dets, frames)
        found = [
            f"{a / n:.2f} / {b / n:.2f} ({n:.0f})" if n else "-"
            for a, b, n in zip(loose, tight, total, strict=True)
        ]
        row = [name, shapes[name], f"{ap['ap50']:.3f} / {ap['ap70']:.3f}", *found, str(stray)]
        row += [f"{f:.0f} of {n:.0f}" for f, n in zip(occ_found, occ_total, strict=True)]
        print("| " + " | ".join([*row, f"{ms[name]:.0f}"]) + " |")


if __name__ == "__main__":
    main()
