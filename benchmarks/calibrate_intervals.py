"""Calibrate every distance method's 90 % interval and measure it on drives it never saw.

The KITTI object labels at hand (labels_only, 3,755 frames) and the tracking labels are split
by recording drive. The drives the shipped regressor held out are halved by a second stable hash
(`monodist.depth.calibrate.calibration_drives`): the test half is used for nothing but the
figures below; the intervals are calibrated on every other drive (the regressor's training
drives and the calibration half). For learned and fused most calibration residuals are therefore
in-sample; a 2-fold cross-fit over the held-out halves showed they calibrate better than the
10 held-out drives alone (too few drives: drive-to-drive spread dominated), see
docs/distance-intervals.md. `--write` stores the tables in the package (`models/intervals.json`
for pinhole and ground, the regressor's ONNX metadata for learned and fused); without it the
script measures the tables already shipped.

Figures per method on the test drives: coverage90 and width90_rel (monodist.depth.metrics) for
Car overall and per depth bin, per class, the reliability (observed coverage at the nominal
50 / 68 / 80 / 90 / 95 %), and the point AbsRel beside them (unchanged by the intervals).
`--plot` writes the reliability figure.

KITTI labels: (c) KITTI Vision Benchmark Suite (Geiger, Lenz, Urtasun, CVPR 2012), CC BY-NC-SA.

Usage: python benchmarks/calibrate_intervals.py [--labels DIR] [--tracking DIR] [--write]
           [--json OUT] [--plot OUT.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from monodist.depth.calibrate import (
    box_outputs,
    calibration_drives,
    fit_methods,
    write_model_intervals,
)
from monodist.depth.dataset import LabelBoxes, is_holdout, load_kitti_boxes
from monodist.depth.features import CLASSES
from monodist.depth.fused import FusedDistance
from monodist.depth.ground import GroundDistance
from monodist.depth.interval import SHIPPED_FILE, gaussian
from monodist.depth.learned import LearnedDistance, default_model_path
from monodist.depth.metrics import binned_metrics, reliability
from monodist.distance import pinhole

LABELS = Path("/work/shared/data/kitti/object/labels_only")
TRACKING = Path("/work/shared/data/kitti/tracking/training")
MODELS = Path(__file__).resolve().parents[1] / "models"
BINS = ("0-10", "10-20", "20-40", "40-80")
MAX_DEPTH_M = 80.0


def methods(model: Path, fresh: bool) -> dict:
    """The four methods; `fresh`: Gaussian intervals (raw outputs for fitting), no notices."""
    raw = {"learned": gaussian(), "fused": gaussian()} if fresh else None
    learned = LearnedDistance(model, intervals=raw)
    return {
        "pinhole": pinhole,
        "ground": GroundDistance(),
        "learned": learned,
        "fused": FusedDistance(learned),
    }


def figures(boxes: LabelBoxes, outputs: dict) -> dict:
    """Per method: Car binned metrics with intervals, per-class coverage, reliability on Car."""
    report = {}
    truth = boxes.depth_m
    for name, o in outputs.items():
        per_class = {}
        for c, cls in enumerate(CLASSES):
            sel = boxes.cls == c
            if sel.sum() >= 20:
                per_class[cls] = binned_metrics(
                    o["depth"][sel], truth[sel], interval=(o["lo"][sel], o["hi"][sel])
                )["all"]
        car = (boxes.cls == 0) & (truth > 0) & (truth <= MAX_DEPTH_M)
        report[name] = {
            "car": binned_metrics(
                o["depth"][car], truth[car], interval=(o["lo"][car], o["hi"][car])
            ),
            "classes": per_class,
            "reliability_car": reliability(o["quantiles"][car], truth[car]),
        }
    return report


def markdown(report: dict) -> str:
    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:.3f}"

    head = "| method | Car n | AbsRel | coverage90 | width90_rel | " + " | ".join(
        f"cov / width {b}" for b in BINS
    )
    lines = [head + " |", "|" + "---|" * (5 + len(BINS))]
    for name, r in report.items():
        a = r["car"]["all"]
        bins = " | ".join(
            f"{f(r['car']['bins'][b]['coverage90'])} / {f(r['car']['bins'][b]['width90_rel'])}"
            for b in BINS
        )
        lines.append(
            f"| {name} | {a['n']} | {f(a['abs_rel'])} | {f(a['coverage90'])} | "
            f"{f(a['width90_rel'])} | {bins} |"
        )
    lines += ["", "| method | " + " | ".join(f"nominal {k}" for k in next(
        iter(report.values()))["reliability_car"]) + " |"]  # fmt: skip
    lines.append("|" + "---|" * (1 + len(next(iter(report.values()))["reliability_car"])))
    for name, r in report.items():
        cells = " | ".join(f(v) for v in r["reliability_car"].values())
        lines.append(f"| {name} | {cells} |")
    lines += ["", "| method | " + " | ".join(f"{c} cov / width" for c in CLASSES[:6]) + " |"]
    lines.append("|" + "---|" * 7)
    for name, r in report.items():
        cells = [
            f"{f(r['classes'][c]['coverage90'])} / {f(r['classes'][c]['width90_rel'])}"
            if c in r["classes"] else "-"
            for c in CLASSES[:6]
        ]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot([0.4, 1], [0.4, 1], color="grey", lw=1, ls="--", label="ideal")
    for name, r in report.items():
        levels = [float(k) for k in r["reliability_car"]]
        ax.plot(levels, list(r["reliability_car"].values()), marker="o", label=name)
    ax.set(xlabel="nominal coverage", ylabel="observed coverage (Car, test drives)")
    ax.set_title("Distance intervals: reliability", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", type=Path, default=LABELS)
    parser.add_argument("--tracking", type=Path, default=TRACKING)
    parser.add_argument("--write", action="store_true", help="store the fitted tables")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--plot", type=Path, default=None)
    args = parser.parse_args()

    model = default_model_path()
    card = json.loads(model.with_suffix(".json").read_text())
    holdout = card["metadata"]["holdout"]
    dirs = [args.labels] + ([args.tracking] if args.tracking.is_dir() else [])
    boxes = LabelBoxes.concat(load_kitti_boxes(d) for d in dirs)
    boxes = boxes[(boxes.depth_m > 0.5) & (boxes.depth_m <= 100)]
    held = is_holdout(boxes.drive, holdout["fraction"], holdout["seed"])
    half = calibration_drives(boxes.drive)
    calib = boxes[~held | half]
    test = boxes[held & ~half & boxes.in_object_layout]
    n_drives = {k: len(set(b.drive.tolist())) for k, b in (("calib", calib), ("test", test))}
    print(f"calibration: {len(calib)} boxes of {n_drives['calib']} drives; "
          f"test: {len(test)} boxes of {n_drives['test']} drives")  # fmt: skip

    if args.write:
        source = (
            f"KITTI labels of {n_drives['calib']} drives (the regressor's training drives and "
            f"the calibration half of its held-out ones), {len(calib)} boxes"
        )
        tables = fit_methods(calib, methods(model, fresh=True), source)
        shipped = {k: tables[k].to_json() for k in ("pinhole", "ground")}
        (MODELS / SHIPPED_FILE).write_text(json.dumps(shipped, indent=1) + "\n")
        write_model_intervals(model, {k: tables[k] for k in ("learned", "fused")})
        card["metadata"]["intervals"] = {k: tables[k].to_json() for k in ("learned", "fused")}
        print(f"wrote {MODELS / SHIPPED_FILE} and the intervals of {model} (and its card)")
        from monodist.depth.interval import shipped as shipped_cache

        shipped_cache.cache_clear()

    report = figures(test, box_outputs(test, methods(model, fresh=False)))
    print(markdown(report))
    if args.write:
        card["interval_test_drives"] = sorted(set(test.drive.tolist()))
        card["interval_car_metrics"] = report["fused"]["car"]
        model.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    if args.json:
        args.json.write_text(json.dumps({"drives": n_drives, "report": report}, indent=1) + "\n")
    if args.plot:
        plot(report, args.plot)


if __name__ == "__main__":
    main()
