"""Ship a trained detector as the default: ONNX, its int8 copy and a fine-tunable checkpoint.

Writes into models/ (replacing what is there): `default.onnx` (fp32, verified against
PyTorch), `default-int8.onnx` (static int8, 7-bit weights, least-squares ranges from CALIB:
training-pool frames, never validation frames; the layout measured best for the shipped model,
models/README.md) and `default.pt` (the EMA
weights in fp16 with the model and training config, no optimizer state: what `monodist train
--init default` starts from).
Then scores both ONNX files on each --val folder (by-drive validation frames) and writes the
int8 model's loss to fp32, (AP50, AP70), the worst over the folders, into its metadata
(`int8_loss`; with Car IDF1 where a --val folder is a labelled sequence): `--precision auto`
picks int8 only where that loss is within tolerance.

Usage: python benchmarks/ship_default.py --weights /work/runs/default/best.pt
           --calib-images /work/cache/calib200 --val /work/cache/detector/val/object
           [--val /work/cache/detector/val/tracking] [--models models]
       python benchmarks/ship_default.py --int8-only --calib-images ... --val ...
           (re-quantise the shipped default.onnx, e.g. after a change of the quantiser)
       python benchmarks/ship_default.py --loss-only --val ... [--val ...]
           (re-measure the shipped int8 copy's loss into its metadata, e.g. after a change of
           how eval scores, or on a CPU with VNNI, the kind `auto` runs int8 on)
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch

from monodist.cpu import cpu_features
from monodist.detector import OnnxDetector
from monodist.evaluate import EvalConfig, evaluate
from monodist.metadata import write_props
from monodist.train.checkpoint import read_checkpoint, save_checkpoint
from monodist.train.export import (
    CALIBRATIONS,
    _calibration_images,
    export_from_checkpoint,
    quantize_int8,
)

TRAINING_DATA = (
    "12 labelled KITTI object frames (11 raw drives) + 1,363 frames pseudo-labelled by a "
    "COCO teacher ensemble (YOLOX-nano, NanoDet-m 416 and 320; monodist.train.pseudolabel; "
    "benchmarks/detector_data.py), the 16:9 and 4:3 ones cut to KITTI-shaped strips "
    "(benchmarks/kitti_strips.py); fine-tuned from the previous default with near-vehicle "
    "close-ups (train_default.py --zoom 0.3); validated on 5 other KITTI drives; "
    "non-commercial (KITTI CC BY-NC-SA 3.0 and others); see models/README.md"
)


def scores(model: Path, data: Path) -> tuple[float, ...]:
    """Vehicle (AP50, AP70) on a validation folder, and Car IDF1 where it is a tracking one."""
    result = evaluate(EvalConfig(data=data, model=model, threads=2))
    assert result.detection is not None
    ap = result.detection["vehicle"]
    if result.tracking is None:
        return ap["ap50"], ap["ap70"]
    return ap["ap50"], ap["ap70"], result.tracking.acc["Car"].idf1()


LOSS_NAMES = ("AP50", "AP70", "Car IDF1")


def int8_loss(fp32: Path, int8: Path, folders: list[Path]) -> tuple[float, ...]:
    """(AP50, AP70[, Car IDF1]) of fp32 minus int8, the worst over the validation folders,
    rounded; IDF1 where a folder is a labelled sequence (tracks count for `auto` too)."""
    losses: list[tuple[float, ...]] = []
    for data in folders:
        f, q = scores(fp32, data), scores(int8, data)
        pairs = zip(LOSS_NAMES, f, q, strict=False)
        print(f"{data}: " + ", ".join(f"{n} fp32 {a:.3f} int8 {b:.3f}" for n, a, b in pairs))
        losses.append(tuple(a - b for a, b in zip(f, q, strict=True)))
    width = max(map(len, losses))
    return tuple(round(max(loss[i] for loss in losses if len(loss) > i), 4) for i in range(width))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    weights = parser.add_mutually_exclusive_group(required=True)
    weights.add_argument("--weights", type=Path, help="checkpoint to ship")
    weights.add_argument(
        "--int8-only", action="store_true", help="re-quantise the shipped default.onnx only"
    )
    weights.add_argument(
        "--loss-only", action="store_true", help="re-measure the shipped int8 copy's loss only"
    )
    parser.add_argument("--calib-images", type=Path)
    parser.add_argument("--val", type=Path, action="append", required=True)
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument(
        "--calibration", choices=CALIBRATIONS, default="mse",
        help="activation ranges of the int8 copy (int8_layouts.py compares them)",
    )  # fmt: skip
    parser.add_argument(
        "--bias-correction", action="store_true",
        help="correct the int8 copy's biases for the mean shift quantisation causes",
    )  # fmt: skip
    args = parser.parse_args()
    if args.calib_images is None and not args.loss_only:
        parser.error("--calib-images is required to quantise")
    quantize = {"calibration": args.calibration, "bias_correction": args.bias_correction}
    fp32, int8 = args.models / "default.onnx", args.models / "default-int8.onnx"
    if args.weights is not None:
        report = export_from_checkpoint(args.weights, None, fp32, training_data=TRAINING_DATA)
        worst = max(p.max_rel_diff for p in report.parity)
        print(f"{report.path}: {report.file_bytes:,} bytes, max relative difference to PyTorch "
              f"{worst:.1e}")  # fmt: skip
    if not args.loss_only:
        q = quantize_int8(fp32, int8, _calibration_images(args.calib_images), **quantize)
        print(f"{q.path}: {q.int8_ms:.1f} ms vs {q.fp32_ms:.1f} ms fp32 at {q.timing_hw}, "
              f"{q.num_calib_images} calibration images")  # fmt: skip
    print(f"CPU: {cpu_features().describe()}")
    loss = int8_loss(fp32, int8, args.val)
    write_props(int8, replace(OnnxDetector(int8).metadata, int8_loss=loss).to_props())
    named = ", ".join(f"{v:.3f} {n}" for n, v in zip(LOSS_NAMES, loss, strict=False))
    print(f"{int8}: int8 loses {named} to fp32 (metadata)")
    if args.weights is None:
        return
    ckpt = read_checkpoint(args.weights)
    slim = {k: v for k, v in ckpt.items() if k != "train_state"}
    slim["state_dict"] = {
        k: v.half() if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()
    }
    slim["training_data"] = TRAINING_DATA
    save_checkpoint(args.models / "default.pt", slim)
    size = (args.models / "default.pt").stat().st_size
    print(f"{args.models / 'default.pt'}: {size / 1e6:.1f} MB (fp16 weights + config)")
    torch.load(args.models / "default.pt", weights_only=True)  # loads as --init will


if __name__ == "__main__":
    main()
