"""Is one detector better than another on the validation frames, or is it their noise?

The validation drives hold 148 vehicles on 42 object frames and 266 on sequence 0002: one car
found or missed moves AP50 by about 0.007, so a 0.02 difference between two checkpoints can be
chance. Each model runs once over each data set (at the AP thresholds of `monodist eval`); its
vehicle AP50 / AP70 is then recomputed on bootstrap resamples of the frames, the same resamples
for every model (`monodist.ap.resample_frames`). The table gives each model's AP with its 95 %
interval and, paired, its difference from the first model (the reference) with the interval of
that difference and the share of resamples in which it is ahead. Object frames are resampled
one by one; a tracking sequence in blocks of `--block` consecutive frames, since neighbouring
frames are near-copies. Frames of one raw drive are alike too (the 42 object frames come from
five drives), so read the intervals as a lower bound of the noise, not a test that settles a
close call.

Usage: python benchmarks/compare_detectors.py --data VAL/object --data VAL/tracking
           --model models/default.onnx --model OTHER.onnx [--imgsz 640] [--resamples 2000]
           [--block 10] [--threads 2]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from monodist import kitti
from monodist.ap import resample_frames
from monodist.detector import OnnxDetector
from monodist.evaluate import AP_CONF, AP_NMS_IOU, detection_ap, resampled_detection_ap

GROUP = "vehicle"


def interval(samples: np.ndarray) -> str:
    """'[lo, hi]': the central 95 % of the finite samples."""
    lo, hi = np.nanpercentile(samples, [2.5, 97.5])
    return f"[{lo:+.3f}, {hi:+.3f}]" if lo < 0 else f"[{lo:.3f}, {hi:.3f}]"


def compare(
    models: list[Path], data: Path, imgsz: int | None, resamples: int, block: int, threads: int
) -> None:
    frames = kitti.labelled_frames(data, need_images=True)
    images = [cv2.imread(str(f.image)) for f in frames]
    objects = [f.objects for f in frames]
    tracking = any(f.track_ids for f in frames)
    indices = resample_frames(len(frames), resamples, block if tracking else 1, seed=0)
    point, boot = {}, {}
    for model in models:
        detector = OnnxDetector(model, imgsz=imgsz, conf=AP_CONF, iou=AP_NMS_IOU, threads=threads)
        runs = [detector(image) for image in images]
        point[model] = detection_ap(runs, objects, (GROUP,))[GROUP]
        boot[model] = resampled_detection_ap(runs, objects, GROUP, indices)

    n_gt = point[models[0]]["n_gt"]
    how = f"blocks of {block} frames" if tracking else "frames one by one"
    print(f"\n{data}: {len(frames)} frames, {n_gt} {GROUP} boxes; {resamples} resamples, {how}")
    print("| model | AP50 [95 %] | AP70 [95 %] | AP50 - reference [95 %], ahead | AP70 - reference "
          "[95 %], ahead |")  # fmt: skip
    print("|---|---:|---:|---:|---:|")
    ref = models[0]
    for model in models:
        cells = [f"{point[model][k]:.3f} {interval(boot[model][k])}" for k in ("ap50", "ap70")]
        for k in ("ap50", "ap70"):
            if model == ref:
                cells.append("reference")
                continue
            diff = boot[model][k] - boot[ref][k]
            ahead = np.nanmean(diff > 0)
            delta = point[model][k] - point[ref][k]
            cells.append(f"{delta:+.3f} {interval(diff)}, {ahead:.0%}")
        print(f"| {model} | " + " | ".join(cells) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, action="append", required=True,
                        help="a KITTI object or tracking folder; repeatable")  # fmt: skip
    parser.add_argument("--model", type=Path, action="append", required=True,
                        help="an ONNX detector; repeatable, the first the reference")  # fmt: skip
    parser.add_argument("--imgsz", type=int, default=None)
    parser.add_argument("--resamples", type=int, default=2000)
    parser.add_argument("--block", type=int, default=10, help="frames a tracking block holds")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    for data in args.data:
        compare(args.model, data, args.imgsz, args.resamples, args.block, args.threads)


if __name__ == "__main__":
    main()
