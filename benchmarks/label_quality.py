"""What each teacher ensemble would teach: its labels against real ones, on held-out drives.

The pseudo-labels are the ceiling of what the default detector learns, so the choice of teachers
is measured where the labels are known: the by-drive validation frames of
`benchmarks/detector_data.py` (OUT/val/object and every `--seq-stride`-th frame of
sequence 0002), which no training input comes from. Per ensemble (`--ensemble a,b,c`,
repeatable): the fused boxes' vehicle AP50 / AP70 (the ranking), and the vehicle labels the recipe
would write (`LabelConfig`: fused score >= high, >= 2 teachers, >= 10 px) as true positives at
IoU 0.5 and 0.7 and false positives, against every labelled Car / Van / Truck (KITTI's DontCare
regions ignored). Each teacher runs once per frame; `--cache FILE` keeps their outputs.

Usage: python benchmarks/label_quality.py --data /work/cache/detector --teachers ../shared/teachers
           --ensemble fastestdet,yolo-fastestv2,nanodet-m-416,yolox-nano
           --ensemble yolox-nano,nanodet-m-416,nanodet-m-320 [--high 0.4 --high 0.5]
           [--cache /tmp/teachers.pkl]
"""

from __future__ import annotations

import argparse
import pickle
from pathlib import Path

import cv2
import numpy as np

from monodist.ap import evaluate_ap
from monodist.detections import Detections
from monodist.kitti import labelled_frames
from monodist.train.pseudolabel import (
    KIND_CAR,
    KIND_TRUCK,
    LabelConfig,
    assign_labels,
    fuse_teachers,
    pair_riders,
    vehicle_truth,
)
from monodist.train.teachers import TilingConfig, load_teachers


def vehicles(xyxy: np.ndarray, score: np.ndarray) -> Detections:
    return Detections(xyxy, score, np.zeros(len(xyxy), np.int64), ("vehicle",))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="detector_data.py's --out")
    parser.add_argument("--teachers", type=Path, required=True)
    parser.add_argument("--ensemble", action="append", required=True, metavar="A,B,...")
    parser.add_argument("--high", type=float, action="append", default=None)
    parser.add_argument("--seq-stride", type=int, default=3, help="neighbours are near-copies")
    parser.add_argument("--cache", type=Path, default=None)
    args = parser.parse_args()

    frames = labelled_frames(args.data / "val/object", need_images=True)
    frames += labelled_frames(args.data / "val/tracking", need_images=True)[:: args.seq_stride]
    cached = args.cache is not None and args.cache.exists()
    if cached:
        outputs = pickle.loads(args.cache.read_bytes())
        if set(outputs) != {f.key for f in frames}:
            parser.error(f"--cache {args.cache} holds other frames than {args.data}: delete it")
        known = set(outputs[frames[0].key])
    else:
        teachers = load_teachers(args.teachers)
        known = {t.name for t in teachers}
    unknown = {n for e in args.ensemble for n in e.split(",")} - known
    if unknown:  # before the teachers' minutes, not after
        parser.error(f"--ensemble: no teacher named {', '.join(sorted(unknown))}")
    if not cached:
        tiling, outputs = TilingConfig(), {}
        for f in frames:
            image = cv2.imread(str(f.image))
            outputs[f.key] = {t.name: t(image, tiling) for t in teachers}
        if args.cache is not None:
            args.cache.write_bytes(pickle.dumps(outputs))
    truths = [vehicle_truth(f.objects)[0] for f in frames]
    n_gt = sum(len(t.xyxy) for t in truths)
    print(f"{len(frames)} validation frames, {n_gt} labelled vehicles\n")
    print("| ensemble | AP50 | AP70 | high | labels | true at IoU 0.5 | at 0.7 | false |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for ensemble in args.ensemble:
        names = ensemble.split(",")
        config = LabelConfig()
        fused = [
            fuse_teachers(
                [outputs[f.key][n] for n in names], None, config.wbf_iou, config.truck_share
            )
            for f in frames
        ]  # the fusion does not depend on `high`: once per ensemble
        riders = [pair_riders(objects, config.rider_overlap, config.low) for objects in fused]
        is_vehicle = [np.isin(objects.kind, (KIND_CAR, KIND_TRUCK)) for objects in fused]
        fused_runs = [
            vehicles(o.xyxy[v], o.score[v]) for o, v in zip(fused, is_vehicle, strict=True)
        ]
        fa50, fa70 = (evaluate_ap(fused_runs, truths, ("vehicle",), t) for t in (0.5, 0.7))
        for high in args.high or [LabelConfig.high]:
            # (a one-teacher "ensemble" cannot have the two votes a label needs)
            config = LabelConfig(high=high, min_teachers=min(LabelConfig.min_teachers, len(names)))
            label_runs = []
            for objects in riders:
                labels = assign_labels(objects, config)
                written = np.isin(np.array(labels.types, dtype=object), ("Car", "Truck"))
                label_runs.append(vehicles(labels.xyxy[written], labels.score[written]))
            at50, at70 = (evaluate_ap(label_runs, truths, ("vehicle",), t) for t in (0.5, 0.7))
            n_labels = sum(len(d) for d in label_runs)
            print(
                f"| {' + '.join(names)} | {fa50.ap[0]:.3f} | {fa70.ap[0]:.3f} | {high} "
                f"| {n_labels} | {at50.n_tp[0]} | {at70.n_tp[0]} | {at50.n_fp[0]} |"
            )


if __name__ == "__main__":
    main()
