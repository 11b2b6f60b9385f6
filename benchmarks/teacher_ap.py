"""Vehicle AP of the default detector beside each pseudo-label teacher and their ensemble.

Every detector runs on the same frames and is scored by the same code as `monodist eval`
(`monodist.evaluate.detection_ap`: all-point AP, DontCare ignored, the `vehicle` group of Car,
Van and Truck labels against any vehicle class, COCO names mapped). The teachers run at native
resolution with the pseudo-label recipe's tiling (monodist.train.teachers); the ensemble is their
weighted boxes fusion, scored at every fused score. Times are per frame on this machine.

Usage: python benchmarks/teacher_ap.py --data DIR --teachers ../shared/teachers
           [--model models/default.onnx] [--threads 2]
DIR is a KITTI object folder (image_2/, label_2/, calib/): the labelled KITTI frames, or a
pseudo-labelled folder (then AP is agreement with the ensemble that wrote the labels).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2

from monodist import kitti
from monodist.detections import Detections
from monodist.detector import OnnxDetector, default_model_path
from monodist.evaluate import AP_CONF, AP_NMS_IOU, detection_ap
from monodist.train.pseudolabel import KIND_TYPES, LabelConfig, fuse_teachers
from monodist.train.teachers import TilingConfig, load_teachers

GROUPS = ("vehicle",)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--teachers", type=Path, required=True)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--imgsz", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    frames = kitti.labelled_frames(args.data, need_images=True)
    images = [cv2.imread(str(f.image)) for f in frames]
    objects = [f.objects for f in frames]
    model = OnnxDetector(
        args.model or default_model_path(),
        imgsz=args.imgsz,
        conf=AP_CONF,
        iou=AP_NMS_IOU,
        threads=args.threads,
    )
    teachers = load_teachers(args.teachers)
    tiling, config = TilingConfig(), LabelConfig()
    weights = [config.weights.get(t.name, 1.0) for t in teachers]

    names = ["default model", *(t.name for t in teachers), "ensemble (WBF)"]
    runs: dict[str, list[Detections]] = {name: [] for name in names}
    seconds = dict.fromkeys(names, 0.0)
    for image in images:
        start = time.perf_counter()
        runs["default model"].append(model(image))
        seconds["default model"] += time.perf_counter() - start
        per_teacher = []
        for teacher in teachers:
            start = time.perf_counter()
            per_teacher.append(teacher(image, tiling))
            seconds[teacher.name] += time.perf_counter() - start
            runs[teacher.name].append(per_teacher[-1])
        start = time.perf_counter()
        fused = fuse_teachers(per_teacher, weights, config.wbf_iou, config.truck_share)
        seconds["ensemble (WBF)"] += time.perf_counter() - start
        runs["ensemble (WBF)"].append(Detections(fused.xyxy, fused.score, fused.kind, KIND_TYPES))
    seconds["ensemble (WBF)"] += sum(seconds[t.name] for t in teachers)

    n_gt = detection_ap(runs["default model"], objects, GROUPS)["vehicle"]["n_gt"]
    print(f"{args.data}: {len(frames)} frames, {n_gt} vehicle boxes")
    print("| detector | vehicle AP50 | vehicle AP70 | ms per frame |")
    print("|---|---:|---:|---:|")
    for name, dets in runs.items():
        ap = detection_ap(dets, objects, GROUPS)["vehicle"]
        ms = 1000 * seconds[name] / len(frames)
        print(f"| {name} | {ap['ap50']:.3f} | {ap['ap70']:.3f} | {ms:.0f} |")


if __name__ == "__main__":
    main()
