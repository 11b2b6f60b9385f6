"""Is one detector better than another on the validation frames, or is it their noise?

The validation drives hold 148 vehicles on 42 object frames and 266 on sequence 0002: one car
found or missed moves AP50 by about 0.007, so a 0.02 difference between two checkpoints can be
chance. Each model runs once over each data set (at the AP thresholds of `monodist eval`); its
vehicle AP50 / AP70 is then recomputed on bootstrap resamples of the frames, the same resamples
for every model (`monodist.evaluate.frame_resamples`). The table gives each model's AP (on a
tracking sequence also the MOTA and IDF1 of its Car tracks, as `monodist eval` scores them)
with its 95 % interval and, paired, its difference from the first model (the reference) with
the interval of that difference and the shares of resamples in which it is ahead and behind
(ties, common for MOTA, are neither). IDF1's trajectory assignment is solved again on each
resample's counts (`MotAccumulator.resampled_idf1`). Object frames are resampled one by one; a
tracking sequence in circular blocks of `--block` consecutive frames of its own, since
neighbouring frames are near-copies. Frames of one raw drive are alike too (the 42 object
frames come from five drives), so read the intervals as a lower bound of the noise, not a test
that settles a close call.

Usage: python benchmarks/compare_detectors.py --data VAL/object --data VAL/tracking
           --model models/default.onnx --model OTHER.onnx [--imgsz 640] [--resamples 2000]
           [--block 10] [--threads 2]
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from monodist import kitti
from monodist.detections import Detections
from monodist.detector import OnnxDetector
from monodist.evaluate import (
    AP_CONF,
    AP_NMS_IOU,
    RESAMPLES,
    SEQUENCE_BLOCK,
    EvalConfig,
    EvalResult,
    evaluate,
    frame_resamples,
    interval95,
    resampled_detection_ap,
)

GROUP = "vehicle"


def interval(samples: np.ndarray, signed: bool = False) -> str:
    """'[lo, hi]': the central 95 % of the finite samples."""
    bounds = interval95(samples)
    if bounds is None:
        return "[-]"
    sign = "+" if signed else ""
    return f"[{bounds[0]:{sign}.3f}, {bounds[1]:{sign}.3f}]"


def shares(diff: np.ndarray) -> str:
    """'ahead 80 %, behind 15 %' of the resamples (ties are neither)."""
    diff = diff[np.isfinite(diff)]
    return f"ahead {np.mean(diff > 0):.0%}, behind {np.mean(diff < 0):.0%}" if len(diff) else "-"


def scored(
    model: Path, data: Path, imgsz: int | None, threads: int
) -> tuple[list[Detections], EvalResult]:
    """`monodist eval`'s own pass over `data` (its tracks too), keeping each frame's boxes."""
    detector = Recorded(OnnxDetector(model, imgsz=imgsz, conf=AP_CONF, threads=threads))
    config = EvalConfig(data, model=model, imgsz=imgsz, threads=threads)
    return detector.runs, evaluate(config, detector=detector)


class Recorded:
    """The model as `evaluate` runs it (AP's boxes, and detect's for the tracks, from one run),
    keeping each frame's AP boxes for the resamples."""

    def __init__(self, detector: OnnxDetector) -> None:
        self.detector, self.runs = detector, []

    def __call__(self, image: np.ndarray) -> Detections:
        return self.detect_at(image, (AP_NMS_IOU,))[0]

    def detect_at(self, image: np.ndarray, ious: Sequence[float]) -> list[Detections]:
        dets = self.detector.detect_at(image, ious)
        self.runs.append(dets[0])  # evaluate asks for AP's IoU first
        return dets


def compare(
    models: list[Path], data: Path, imgsz: int | None, resamples: int, block: int, threads: int
) -> None:
    """Print the table of one data set: every model on the same resamples of its frames."""
    frames = kitti.labelled_frames(data)
    objects = [f.objects for f in frames]
    layout = kitti.find_layout(data)
    tracking = layout == "tracking"
    indices = frame_resamples(frames, layout, resamples, block)
    if indices is None:
        raise SystemExit(f"{data}: too few frames for a bootstrap ({len(frames)})")
    point, boot = {}, {}
    for model in models:
        runs, result = scored(model, data, imgsz, threads)
        if len(runs) != len(frames) or result.detection is None:
            raise SystemExit(f"{model}: {len(runs)} frames scored of {len(frames)}")
        point[model] = dict(result.detection[GROUP])
        boot[model] = resampled_detection_ap(runs, objects, GROUP, indices)
        if tracking and result.tracking is not None:  # Car tracks, as `monodist eval`'s
            acc = result.tracking.acc["Car"]
            point[model]["mota"], point[model]["idf1"] = acc.summary()["mota"], acc.idf1()
            boot[model]["mota"] = acc.resampled_mota(indices)
            boot[model]["idf1"] = acc.resampled_idf1(indices)

    keys = ("ap50", "ap70", "mota", "idf1") if tracking else ("ap50", "ap70")
    titles = {"ap50": "AP50", "ap70": "AP70", "mota": "Car MOTA", "idf1": "Car IDF1"}
    n_gt = point[models[0]]["n_gt"]
    how = f"blocks of {block} frames" if tracking else "frames one by one"
    print(f"\n{data}: {len(frames)} frames, {n_gt} {GROUP} boxes; {resamples} resamples, {how}")
    header = [f"{titles[k]} [95 %]" for k in keys]
    header += [f"{titles[k]} - reference [95 %]" for k in keys]
    print("| model | " + " | ".join(header) + " |")
    print("|---|" + "---:|" * len(header))
    ref = models[0]
    for model in models:
        cells = [f"{point[model][k]:.3f} {interval(boot[model][k])}" for k in keys]
        for k in keys:
            if model == ref:
                cells.append("reference")
                continue
            diff = boot[model][k] - boot[ref][k]
            delta = point[model][k] - point[ref][k]
            cells.append(f"{delta:+.3f} {interval(diff, signed=True)}, {shares(diff)}")
        print(f"| {model} | " + " | ".join(cells) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, action="append", required=True,
                        help="a KITTI object or tracking folder; repeatable")  # fmt: skip
    parser.add_argument("--model", type=Path, action="append", required=True,
                        help="an ONNX detector; repeatable, the first the reference")  # fmt: skip
    parser.add_argument("--imgsz", type=int, default=None)
    parser.add_argument("--resamples", type=int, default=RESAMPLES)
    parser.add_argument(
        "--block", type=int, default=SEQUENCE_BLOCK, help="frames a tracking block holds"
    )
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    for data in args.data:
        compare(args.model, data, args.imgsz, args.resamples, args.block, args.threads)


if __name__ == "__main__":
    main()
