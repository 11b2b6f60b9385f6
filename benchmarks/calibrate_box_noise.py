"""Measure how much the shipped detector's boxes add to the depth error, for its intervals.

The distance intervals are calibrated on labelled boxes (benchmarks/calibrate_intervals.py);
the detector's boxes are a few pixels off, which matters most for small, far cars. On the Car
detections matched to a label (IoU >= 0.5) of a labelled KITTI folder, the log ratio of the
fused depth on the detection to the fused depth on its labelled box isolates that error; a
BoxNoise std hypot(floor, px / h), h the box height in network pixels, is fitted to it by
maximum likelihood on a grid and (with --write) stored in models/intervals.json, where
`OnnxDetector` reads it.

Fit on sequence 0002 (drive 0011), report on the object validation frames (five other drives):
both are validation drives of the detector, so the detector never trained on either; the
report frames are not used by the fit.

KITTI: (c) KITTI Vision Benchmark Suite (Geiger et al., CVPR 2012), CC BY-NC-SA 3.0.

Usage: python benchmarks/calibrate_box_noise.py --fit /work/cache/detector/val/tracking
           --report /work/cache/detector/val/object [--write]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from monodist import kitti
from monodist.camera import load_calib
from monodist.depth.interval import SHIPPED_FILE, BoxNoise, box_noise
from monodist.depth.metrics import binned_metrics
from monodist.detections import Detections
from monodist.detector import OnnxDetector, default_model_path
from monodist.distance import get_method
from monodist.evaluate import match_detections
from monodist.io.sources import read_image

MODELS = Path(__file__).resolve().parents[1] / "models"


def matched_cars(data: Path, detector: OnnxDetector) -> dict[str, np.ndarray]:
    """Per matched Car (0 < z <= 80 m): fused depth on the detection (with its interval), on the
    labelled box, the true depth and the detection's height in network pixels."""
    fused = get_method("fused")
    rows = []
    for frame in kitti.labelled_frames(data, need_images=True):
        cars = [o for o in frame.objects if o.type == "Car" and 0 < o.location[2] <= 80]
        if not cars:
            continue
        k = load_calib(frame.calib, "P2")
        image = read_image(frame.image)
        wh = (image.shape[1], image.shape[0])
        dets = detector(image)
        match = match_detections(dets, np.array([o.bbox for o in cars]))
        n = len(cars)
        labelled = Detections(np.array([o.bbox for o in cars]), np.ones(n), [0] * n, ("Car",))
        on_label = fused(labelled, k, wh)
        on_det = fused(dets, k, wh)
        gain = detector.fitted_size(image.shape[:2])[0] / wh[0]  # the letterbox scale
        for i, j in enumerate(match):
            if j >= 0:
                d = on_det
                row = (d.depth_m[j], d.depth_lo_m[j], d.depth_hi_m[j], on_label.depth_m[i])
                rows.append((*row, cars[i].location[2], dets.height[j] * gain))
    names = ("det", "lo", "hi", "label", "truth", "h_net")
    return dict(zip(names, np.array(rows, np.float64).T, strict=True))


def fit(cars: dict[str, np.ndarray]) -> BoxNoise:
    """Maximum-likelihood (floor, px) of e = log(det / label) ~ N(median e, s^2),
    s = hypot(floor, px / h)."""
    e = np.log(cars["det"] / cars["label"])
    e = e - np.median(e)
    best = (np.inf, 0.0, 0.0)
    for floor in np.arange(0.0, 0.201, 0.005):
        for px in np.arange(0.0, 4.01, 0.05):
            s = np.hypot(floor, px / np.maximum(cars["h_net"], 1.0))
            if (s <= 0).any():
                continue
            nll = float(np.sum(np.log(s) + 0.5 * (e / s) ** 2))
            best = min(best, (nll, floor, px))
    return BoxNoise(round(best[1], 3), round(best[2], 2))


def report(name: str, cars: dict[str, np.ndarray]) -> None:
    m = binned_metrics(cars["det"], cars["truth"], interval=(cars["lo"], cars["hi"]))
    cells = " ".join(f"{b} {v['coverage90']:.3f} (n {v['n']})" for b, v in m["bins"].items()
                     if v["n"] and b != ">20")  # fmt: skip
    a = m["all"]
    print(f"{name}: Car detections n {a['n']}, AbsRel {a['abs_rel']:.3f}, coverage90 "
          f"{a['coverage90']:.3f}, width90_rel {a['width90_rel']:.3f}; {cells}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fit", type=Path, required=True, help="labelled KITTI folder to fit on")
    parser.add_argument("--report", type=Path, required=True, help="labelled folder to report on")
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    detector = OnnxDetector(default_model_path("fp32"), threads=2)
    print(f"shipped box noise: {box_noise()}")
    report("report frames, shipped", matched_cars(args.report, detector))
    if not args.write:
        return
    cars = matched_cars(args.fit, detector)
    noise = fit(cars)
    source = (f"{len(cars['det'])} Car detections of {args.fit} by "
              f"{default_model_path('fp32').name} (benchmarks/calibrate_box_noise.py)")  # fmt: skip
    noise = BoxNoise(noise.floor, noise.px, source)
    path = MODELS / SHIPPED_FILE
    tables = json.loads(path.read_text())
    tables["detections"] = noise.to_json()
    path.write_text(json.dumps(tables, indent=1) + "\n")
    box_noise.cache_clear()
    print(f"fitted {noise}; wrote {path}")
    report("report frames, with it", matched_cars(args.report, detector))


if __name__ == "__main__":
    main()
