"""Does temporal consistency improve pseudo-labels? Measured on a labelled video.

The teacher ensemble labels each frame of KITTI tracking sequence 0002 (a validation drive: this
measures the label step, nothing here is trained on), then `temporal_consistency` checks each
frame's labels against its neighbours (blips become DontCare, one-frame gaps are bridged). Both
label sets are scored against the ground truth as the pseudo-label manifest scores written
labels: vehicle labels (Car, Truck) against Car/Van/Truck boxes at IoU 0.5, DontCare regions
ignored; `--stride` thins the sequence first (a clip sampled every k-th frame).

Usage: python benchmarks/temporal_labels.py --data /work/cache/detector/val/tracking
           --teachers ../shared/teachers [--frames 91] [--stride 1] [--threads 1]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from monodist import kitti
from monodist.io.sources import read_image
from monodist.train.pseudolabel import (
    LabelConfig,
    _Evaluation,
    label_frame,
    temporal_consistency,
)
from monodist.train.teachers import TilingConfig, load_teachers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="KITTI tracking folder")
    parser.add_argument("--teachers", type=Path, required=True)
    parser.add_argument("--teacher", action="append", default=None)
    parser.add_argument("--frames", type=int, default=91)
    parser.add_argument("--stride", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    frames = kitti.labelled_frames(args.data, need_images=True)[: args.frames : args.stride]
    teachers = load_teachers(args.teachers, args.teacher, threads=args.threads)
    config = LabelConfig()
    labelled = [label_frame(read_image(f.image), teachers, TilingConfig(), config) for f in frames]
    checked = temporal_consistency([labels for labels, *_ in labelled])
    print(f"{args.data}: {len(frames)} frames (every {args.stride})")
    print("| labels | vehicle AP50 | TP | FP | recall |")
    print("|---|---:|---:|---:|---:|")
    for name, label_sets in (("per frame", [x[0] for x in labelled]), ("temporal", checked)):
        evaluation = _Evaluation([t.name for t in teachers])
        for frame, (_, per_teacher, fused, seconds), labels in zip(
            frames, labelled, label_sets, strict=True
        ):
            evaluation.add(frame.objects, per_teacher, fused, labels, seconds)
        row = evaluation.summary()["written labels"]
        recall = row["tp"] / max(row["n_gt"], 1)
        print(f"| {name} | {row['AP50_vehicle']:.3f} | {row['tp']} | {row['fp']} | {recall:.3f} |")


if __name__ == "__main__":
    main()
