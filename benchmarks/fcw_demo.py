"""A simulated approach to the car ahead, to show the forward-collision warning on real pixels.

There is no labelled clip at hand in which the ego car closes in on a car ahead, so one is made
from a real KITTI frame (examples/kitti/image_2/000008.png: a car 14.4 m ahead, in the lane): a
camera moving forward by dZ sees the plane at depth Z0 magnified by Z0 / (Z0 - dZ) about the
principal point, so each frame is the original frame scaled that way and cropped back to its
size. The car ahead then approaches at `--speed` m/s, sampled at 10 Hz. Everything else in the
frame is magnified as if it lay at the car's depth, so only the car ahead is meaningful.

The frames go through `monodist detect` (shipped model, fused distance, tracking) as an image
sequence; the last frame with a `danger` warning (else the lowest TTC) is copied to `--image`.

Usage: python benchmarks/fcw_demo.py --out /tmp/fcw [--speed 5] [--image docs/images/fcw.jpg]
KITTI frame: (c) KITTI Vision Benchmark Suite (Geiger et al., CVPR 2012), CC BY-NC-SA 3.0.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from monodist.camera import load_calib

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "kitti"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--frame", default="000008")
    parser.add_argument("--depth", type=float, default=14.44, help="depth of the car ahead (m)")
    parser.add_argument("--speed", type=float, default=5.0, help="closing speed (m/s)")
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--image", type=Path, default=None, help="copy the warning frame here")
    args = parser.parse_args()

    image = cv2.imread(str(EXAMPLES / "image_2" / f"{args.frame}.png"))
    calib = EXAMPLES / "calib" / f"{args.frame}.txt"
    k = load_calib(calib)
    h, w = image.shape[:2]
    seq = args.out / "sequence"
    seq.mkdir(parents=True, exist_ok=True)
    for i in range(args.frames):
        z = args.depth - args.speed * i / 10
        s = args.depth / z
        # scale about the principal point: x' = s (x - cx) + cx
        m = [[s, 0, (1 - s) * k.cx], [0, s, (1 - s) * k.cy]]
        frame = cv2.warpAffine(image, np.array(m), (w, h), flags=cv2.INTER_LINEAR)
        cv2.imwrite(str(seq / f"{i:06d}.png"), frame)
    run = args.out / "run"
    subprocess.run(
        [sys.executable, "-m", "monodist", "detect", str(seq), "--calib", str(calib),
         "--out", str(run), "--fps", "10", "-q"],
        check=True,
    )  # fmt: skip
    with (run / "detections.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["in_path"] == "1"]
    for r in rows:
        print(
            f"frame {r['frame']}: {r['class']} depth {r['depth_m']} m, smoothed "
            f"{r['depth_smooth_m']} m, closing {r['closing_speed_mps']} m/s, TTC {r['ttc_s']} s, "
            f"{r['warning']}"
        )
    warned = [r for r in rows if r["ttc_s"]]
    if args.image is not None and warned:
        danger = [r for r in warned if r["warning"] == "danger"]
        worst = danger[-1] if danger else min(warned, key=lambda r: float(r["ttc_s"]))
        shutil.copy(run / "frames" / "sequence" / f"{int(worst['frame']):06d}.jpg", args.image)
        print(f"wrote {args.image} (frame {worst['frame']}, {worst['warning']})")


if __name__ == "__main__":
    main()
