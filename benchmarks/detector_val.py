"""The default detector's validation table: the model beside the teachers, on held-out drives.

Every detector is scored by `monodist.evaluate` (the code of `monodist eval`: all-point AP,
DontCare ignored, the `vehicle` group of Car, Van and Truck labels against any vehicle class) on
the by-drive validation frames of `benchmarks/detector_data.py` (OUT/val/object, drives that no
training input came from), and gets the distances of the default method on its matched boxes
(IoU >= 0.5, score >= 0.25). The teachers run as in the pseudo-label recipe (native resolution,
tiles) and their ensemble is the weighted boxes fusion that wrote the training labels;
`--scales 0.593` runs them on the model's own pixels instead (KITTI at 736x224). With
`--tracking`, the models also run end to end on tracking sequence 0002 (OUT/val/tracking): Car
IDF1 with their own boxes, beside the labelled boxes'. `--intervals` adds each AP's 95 %
bootstrap interval over the frames, and the sequence's Car IDF1 and MOTA intervals (`monodist
eval --intervals`). Times are per frame, on this machine.

Usage: python benchmarks/detector_val.py --data /work/cache/detector --teachers ../shared/teachers
           [--model models/default.onnx --model models/default-int8.onnx] [--no-teachers]
           [--teacher NAME ...] [--scales 1,0.5,0]
           [--ensemble yolox-nano,nanodet-m-416,nanodet-m-320 --ensemble fastestdet,...]
           [--tracking] [--intervals] [--threads 2] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from detector_data import scales  # benchmarks/, beside this script

from monodist.cpu import cpu_features
from monodist.detections import Detections
from monodist.detector import OnnxDetector, default_model_path
from monodist.evaluate import AP_CONF, AP_NMS_IOU, EvalConfig, EvalResult, evaluate
from monodist.train.pseudolabel import KIND_TYPES, LabelConfig, fuse_teachers
from monodist.train.teachers import Teacher, TilingConfig, load_teachers

CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
GROUPS = ("vehicle", "Car", "Pedestrian", "Cyclist")


class Timed:
    """The model as `evaluate` runs it (AP's boxes and detect's from one run), adding up its
    time per frame."""

    def __init__(self, model: OnnxDetector) -> None:
        self.model, self.seconds, self.calls = model, 0.0, 0

    def __call__(self, image: np.ndarray) -> Detections:
        return self.detect_at(image, (AP_NMS_IOU,))[0]

    def detect_at(self, image: np.ndarray, ious: Sequence[float]) -> list[Detections]:
        start = time.perf_counter()
        out = self.model.detect_at(image, ious)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out

    @property
    def ms(self) -> float:
        return 1000 * self.seconds / max(self.calls, 1)


class TeacherRuns:
    """Each teacher once per frame; the ensemble fuses the cached outputs (and is charged the
    teachers' time, as the recipe pays it)."""

    def __init__(self, teachers: list[Teacher], tiling: TilingConfig) -> None:
        self.teachers, self.tiling, self.config = teachers, tiling, LabelConfig()
        self.cache: dict[tuple[str, int], Detections] = {}
        self.seconds: dict[str, float] = dict.fromkeys([t.name for t in teachers], 0.0)

    def _run(self, teacher: Teacher, image: np.ndarray) -> Detections:
        key = (teacher.name, hash(image.tobytes()))
        if key not in self.cache:
            start = time.perf_counter()
            self.cache[key] = teacher(image, self.tiling)
            self.seconds[teacher.name] += time.perf_counter() - start
        return self.cache[key]

    def single(self, teacher: Teacher) -> Callable[[np.ndarray], Detections]:
        return lambda image: self._run(teacher, image)

    def ensemble(self, image: np.ndarray, names: list[str] | None = None) -> Detections:
        members = [t for t in self.teachers if names is None or t.name in names]
        outputs = [self._run(t, image) for t in members]
        weights = [self.config.weights.get(t.name, 1.0) for t in members]
        fused = fuse_teachers(outputs, weights, self.config.wbf_iou, self.config.truck_share)
        return Detections(fused.xyxy, fused.score, fused.kind, KIND_TYPES)


def row(name: str, result: EvalResult, ms: float) -> dict:
    """The table row of one detector: AP per group and Car distances on matched boxes."""
    assert result.detection is not None
    out: dict = {"detector": name, "ms": ms}
    for group in GROUPS:
        ap = result.detection.get(group, {})
        out[f"{group} AP50"], out[f"{group} AP70"] = ap.get("ap50"), ap.get("ap70")
        out[f"{group} AP50 95 %"] = ap.get("ap50_interval")
        out[f"{group} AP70 95 %"] = ap.get("ap70_interval")
        out[f"{group} n_gt"] = ap.get("n_gt")
    car = result.distance(result.config.distance).get("Car", {}).get("all", {})
    out |= {k: car.get(k) for k in ("n", "abs_rel", "rmse", "delta1")}
    return out


def print_table(title: str, rows: list[dict]) -> None:
    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    def ap(r: dict, key: str) -> str:  # "0.615" or, with --intervals, "0.615 [0.54, 0.70]"
        return f(r[key]) + _bounds(r.get(f"{key} 95 %"))

    print(f"\n{title}\n")
    head = [f"{g} AP50 (AP70)" for g in GROUPS] + ["Car AbsRel (n)", "Car RMSE m", "ms/frame"]
    print("| detector | " + " | ".join(head) + " |")
    print("|---|" + "---:|" * len(head))
    for r in rows:
        cells = [f"{ap(r, f'{g} AP50')} ({ap(r, f'{g} AP70')})" for g in GROUPS]
        cells += [f"{f(r['abs_rel'])} ({r['n'] or 0})", f(r["rmse"]), f"{r['ms']:.0f}"]
        print(f"| {r['detector']} | " + " | ".join(cells) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="detector_data.py's --out")
    parser.add_argument("--teachers", type=Path, default=None)
    parser.add_argument("--model", type=Path, action="append", default=None)
    parser.add_argument("--no-teachers", action="store_true")
    parser.add_argument(
        "--teacher", action="append", default=None, help="load only these (repeatable)"
    )
    parser.add_argument(
        "--scales", type=scales, default=TilingConfig.scales,
        help="the teachers' passes (detector_data.py --scales; default: the shipped pool's)",
    )  # fmt: skip
    parser.add_argument(
        "--ensemble", action="append", default=None, metavar="A,B,...",
        help="the teachers of one ensemble row (repeatable; default: one row of all teachers)",
    )  # fmt: skip
    parser.add_argument("--tracking", action="store_true", help="also sequence 0002, end to end")
    parser.add_argument("--intervals", action="store_true", help="95 %% bootstrap intervals of AP")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--frames", default="val/object",
        help="KITTI folder under --data to score (val/clean_object: the drives no ancestor of "
        "the shipped model saw; kitti_train: the labelled training frames, figures to be shown "
        "only as training-frame figures)",
    )  # fmt: skip
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    models = args.model or [default_model_path("fp32"), default_model_path("int8")]
    val = args.data / args.frames
    print(f"CPU: {cpu_features().describe()}; {args.threads} threads")

    def score(data: Path, name: str, run: Callable[[np.ndarray], Detections]) -> EvalResult:
        config = EvalConfig(
            data=data, model=Path(name), classes=CLASSES, track=True, intervals=args.intervals
        )
        return evaluate(config, detector=run)

    runs = None
    if not args.no_teachers:  # teachers loaded and --ensemble checked before anything runs
        runs = TeacherRuns(load_teachers(args.teachers, args.teacher), TilingConfig(args.scales))
        ensembles = [e.split(",") for e in args.ensemble or [",".join(runs.seconds)]]
        unknown = {n for names in ensembles for n in names} - set(runs.seconds)
        if unknown:
            parser.error(f"--ensemble: no teacher named {', '.join(sorted(unknown))}")
    rows = []
    for path in models:
        model = Timed(OnnxDetector(path, conf=AP_CONF, threads=args.threads))
        rows.append(row(path.name, score(val, path.name, model), model.ms))
    if runs is not None:
        for teacher in runs.teachers:
            result = score(val, teacher.name, runs.single(teacher))
            ms = 1000 * runs.seconds[teacher.name] / result.frames
            rows.append(row(teacher.name, result, ms))
        for names in ensembles:
            result = score(val, "ensemble", lambda image, n=names: runs.ensemble(image, n))
            ms = 1000 * sum(runs.seconds[n] for n in names) / result.frames
            rows.append(row(f"ensemble (WBF) of {', '.join(names)}", result, ms))
    n_frames = len(list((val / "label_2").glob("*.txt")))
    kind = "held-out drives" if args.frames.startswith("val") else "TRAINING frames (optimistic)"
    print_table(f"{val}: {n_frames} frames of {kind}", rows)

    tracking = []
    if args.tracking:
        seq = args.data / "val/tracking"
        labelled = evaluate(EvalConfig(data=seq, gt_boxes=True, classes=CLASSES, track=True))
        tracking.append({"boxes": "labelled", **_idf1(labelled)})
        for path in models:
            model = OnnxDetector(path, conf=AP_CONF, threads=args.threads)
            tracking.append({"boxes": path.name, **_idf1(score(seq, path.name, model))})
        print(f"\n{seq} (sequence 0002, 91 frames), tracker on each detector's boxes\n")
        print("| boxes | Car IDF1 | Car MOTA | ID switches | vehicle AP50 (AP70) |")
        print("|---|---:|---:|---:|---:|")
        for t in tracking:
            ap = f"{t['ap50']:.3f} ({t['ap70']:.3f})" if "ap50" in t else "-"
            idf1, mota = (f"{t[k]:.3f}" + _bounds(t.get(f"{k}_interval")) for k in ("idf1", "mota"))
            print(f"| {t['boxes']} | {idf1} | {mota} | {t['id_switches']} | {ap} |")
    if args.json is not None:
        payload = {"cpu": cpu_features().describe(), "rows": rows, "tracking": tracking}
        args.json.write_text(json.dumps(payload, indent=1) + "\n")


def _bounds(interval: list[float] | None) -> str:
    return "" if interval is None else f" [{interval[0]:.2f}, {interval[1]:.2f}]"


def _idf1(result: EvalResult) -> dict:
    assert result.tracking is not None
    car = result.tracking.to_json()["tracking"]["Car"]
    keys = ("idf1", "mota", "id_switches", "idf1_interval", "mota_interval")
    out = {k: car[k] for k in keys if k in car}  # the intervals with --intervals
    if result.detection is not None:  # a detector's boxes: its AP on the sequence too
        out |= {k: result.detection["vehicle"][k] for k in ("ap50", "ap70")}
    return out


if __name__ == "__main__":
    main()
