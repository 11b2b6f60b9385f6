"""The bare model loop on each execution provider and precision, side by side in one run.

For the shipped fp32 and int8 models on the CPU provider and (where `monodist[openvino]` is
installed) the fp32 model on the OpenVINO plugin: `OnnxDetector.infer` on one KITTI frame
letterboxed once, timed in alternating blocks so machine load hits all alike; ms per frame is
the median block, the ratio to the CPU provider's fp32 the median of the per-round ratios. Also
the start-up (session creation) of OpenVINO without and with its compiled-model cache, and the
largest output difference from CPU fp32 (objectness, box coordinates in pixels). Prints the CPU
model and the flags that decide the result.

KITTI frame: (c) KITTI Vision Benchmark Suite (Geiger et al., CVPR 2012), CC BY-NC-SA 3.0.

Usage: python benchmarks/bench_providers.py [--threads 2] [--rounds 7] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from monodist.cpu import cpu_features
from monodist.detector import OnnxDetector, default_model_path
from monodist.preprocess import letterbox

FRAME = Path(__file__).resolve().parents[1] / "tests/data/kitti/image_2/000001.png"


def variants(threads: int) -> dict[str, OnnxDetector]:
    out = {
        "cpu fp32": OnnxDetector(default_model_path("fp32"), threads=threads),
        "cpu int8": OnnxDetector(default_model_path("int8"), threads=threads),
    }
    try:
        out["openvino fp32"] = OnnxDetector(
            default_model_path("fp32"), threads=threads, device="openvino"
        )
    except Exception as exc:  # the extra missing: measured where it is
        print(f"openvino: skipped ({exc})")
    return out


def startup(threads: int) -> dict[str, float]:
    """Seconds to open an OpenVINO session with an empty cache, then with the cache filled."""
    cache = Path(tempfile.mkdtemp())
    os.environ["MONODIST_CACHE"] = str(cache)
    times = {}
    for name in ("cold", "cached"):
        t = time.perf_counter()
        OnnxDetector(default_model_path("fp32"), threads=threads, device="openvino")
        times[name] = round(time.perf_counter() - t, 3)
    shutil.rmtree(cache, ignore_errors=True)
    del os.environ["MONODIST_CACHE"]
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--block", type=int, default=8)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    print(f"CPU: {cpu_features().describe()}, {args.threads} threads")
    dets = variants(args.threads)
    image = cv2.imread(str(FRAME))
    base = dets["cpu fp32"]
    tensor = letterbox(image, base.letterbox_hw or base.imgsz, base.stride)[0]
    outputs = {name: d.infer(tensor) for name, d in dets.items()}  # warm-up and outputs
    times: dict[str, list[float]] = {name: [] for name in dets}
    for _ in range(args.rounds):
        for name, d in dets.items():
            t = time.perf_counter()
            for _ in range(args.block):
                d.infer(tensor)
            times[name].append(1000 * (time.perf_counter() - t) / args.block)
    ref = outputs["cpu fp32"]
    report = {"cpu": cpu_features().describe(), "threads": args.threads, "variants": {}}
    for name in dets:
        ratio = statistics.median(
            b / t for b, t in zip(times["cpu fp32"], times[name], strict=True)
        )
        diff = np.abs(outputs[name] - ref)
        report["variants"][name] = {
            "ms": round(statistics.median(times[name]), 2),
            "speed_vs_cpu_fp32": round(ratio, 3),
            "max_obj_diff": round(float(diff[..., 4].max()), 4),
            "max_box_diff_px": round(float(diff[..., :4].max()), 3),
        }
        print(f"{name:15s} {report['variants'][name]}")
    if "openvino fp32" in dets:
        report["openvino_startup_s"] = startup(args.threads)
        print(f"openvino start-up s: {report['openvino_startup_s']}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
