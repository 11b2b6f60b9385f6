"""Ship a trained detector as the default: ONNX, its int8 copy and a fine-tunable checkpoint.

Writes into models/ (replacing what is there): `default.onnx` (fp32, verified against
PyTorch), `default-int8.onnx` (static int8, 7-bit weights, least-squares ranges from CALIB:
training-pool frames, never validation frames; the layout measured best for the shipped model,
models/README.md) and `default.pt` (the EMA
weights in fp16 with the model and training config, no optimizer state: what `monodist train
--init default` starts from).
Then scores both ONNX files on each --val folder (by-drive validation frames) and writes the
int8 model's loss to fp32, (AP50, AP70), the worst over the folders, into its metadata
(`int8_loss`): `--precision auto` picks int8 only where that loss is within tolerance.

Usage: python benchmarks/ship_default.py --weights /work/runs/default/best.pt
           --calib-images /work/cache/calib200 --val /work/cache/detector/val/object
           [--val /work/cache/detector/val/tracking] [--models models]
       python benchmarks/ship_default.py --int8-only --calib-images ... --val ...
           (re-quantise the shipped default.onnx, e.g. after a change of the quantiser)
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch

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
    "benchmarks/detector_data.py), fine-tuned from the previous default (4-teacher labels); "
    "validated on 5 other KITTI drives; non-commercial (KITTI CC BY-NC-SA 3.0 and others); "
    "see models/README.md"
)


def vehicle_ap(model: Path, data: Path) -> tuple[float, float]:
    ap = evaluate(EvalConfig(data=data, model=model, threads=2)).detection
    assert ap is not None
    return ap["vehicle"]["ap50"], ap["vehicle"]["ap70"]


def int8_loss(fp32: Path, int8: Path, folders: list[Path]) -> tuple[float, float]:
    """(AP50, AP70) of fp32 minus int8, the worst over the validation folders, rounded."""
    losses = []
    for data in folders:
        (f50, f70), (q50, q70) = vehicle_ap(fp32, data), vehicle_ap(int8, data)
        print(f"{data}: vehicle AP50 / AP70 fp32 {f50:.3f} / {f70:.3f}, int8 {q50:.3f} / {q70:.3f}")
        losses.append((f50 - q50, f70 - q70))
    return (round(max(a for a, _ in losses), 4), round(max(b for _, b in losses), 4))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    weights = parser.add_mutually_exclusive_group(required=True)
    weights.add_argument("--weights", type=Path, help="checkpoint to ship")
    weights.add_argument(
        "--int8-only", action="store_true", help="re-quantise the shipped default.onnx only"
    )
    parser.add_argument("--calib-images", type=Path, required=True)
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
    quantize = {"calibration": args.calibration, "bias_correction": args.bias_correction}
    fp32, int8 = args.models / "default.onnx", args.models / "default-int8.onnx"
    if not args.int8_only:
        report = export_from_checkpoint(args.weights, None, fp32, training_data=TRAINING_DATA)
        worst = max(p.max_rel_diff for p in report.parity)
        print(f"{report.path}: {report.file_bytes:,} bytes, max relative difference to PyTorch "
              f"{worst:.1e}")  # fmt: skip
    q = quantize_int8(fp32, int8, _calibration_images(args.calib_images), **quantize)
    print(f"{q.path}: {q.int8_ms:.1f} ms vs {q.fp32_ms:.1f} ms fp32 at {q.timing_hw}, "
          f"{q.num_calib_images} calibration images")  # fmt: skip
    loss = int8_loss(fp32, int8, args.val)
    write_props(int8, replace(OnnxDetector(int8).metadata, int8_loss=loss).to_props())
    print(f"{int8}: int8 loses {loss[0]:.3f} AP50 / {loss[1]:.3f} AP70 to fp32 (metadata)")
    if args.int8_only:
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
