"""int8 layouts beside fp32 on this CPU: accuracy on the validation drives and speed.

Quantises an fp32 model in several layouts, all calibrated on the same training-pool frames:
8-bit weights with min-max ranges (the first layout), and 7-bit weights (`reduce_range`: no
16-bit saturation on CPUs without VNNI) with min-max, percentile and entropy ranges, and entropy
with bias correction (shipped). Prints for fp32 and each layout: vehicle AP50 / AP70 on the
by-drive validation object frames and on the validation tracking sequence
(`monodist.evaluate`), the objectness correlation with fp32 on a validation frame, and the bare
model time at the inputs of a KITTI frame (736x224) and a 16:9 frame (672x384), 2 threads,
median of interleaved runs, with the CPU and its flags and what `--precision auto` picks on it.

Usage: python benchmarks/int8_layouts.py --model models/default.onnx
           --calib-images /work/cache/calib200 --val /work/cache/detector/val/object
           [--tracking /work/cache/detector/val/tracking] [--layout 7-bit/entropy ...]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from monodist.cpu import choose_precision, cpu_features
from monodist.evaluate import EvalConfig, evaluate
from monodist.io.sources import read_image
from monodist.preprocess import letterbox, letterbox_shape
from monodist.runtime import import_onnxruntime
from monodist.train.export import _calibration_images, _median_ms, quantize_int8

# name: (reduce_range, calibration, bias_correction); every layout keeps the stem, CBAM, head
# convs and decoding in float (quantize_int8)
LAYOUTS = {
    "8-bit/minmax": (False, "minmax", False),
    "7-bit/minmax": (True, "minmax", False),
    "7-bit/percentile": (True, "percentile", False),
    "7-bit/entropy": (True, "entropy", False),
    "7-bit/mse": (True, "mse", False),
    "7-bit/entropy/bias-corrected": (True, "entropy", True),
}


def bare_ms(
    paths: list[Path], shape: tuple[int, int], threads: int, rounds: int = 15
) -> list[float]:
    """Median ms per call of each model on one random input, calls interleaved."""
    ort = import_onnxruntime()
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    sessions = [ort.InferenceSession(str(p), options, providers=["CPUExecutionProvider"])
                for p in paths]  # fmt: skip
    x = np.random.default_rng(0).random((1, 3, *shape), np.float32)
    return _median_ms(sessions, x, rounds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--calib-images", type=Path, required=True)
    parser.add_argument("--val", type=Path, required=True)
    parser.add_argument("--tracking", type=Path, default=None, help="a KITTI tracking folder")
    parser.add_argument(
        "--layout", action="append", choices=list(LAYOUTS), help="repeatable; default all"
    )
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    cpu = cpu_features()
    print(f"CPU: {cpu.describe()}; --precision auto picks {choose_precision('auto', cpu).label()}")
    calib = _calibration_images(args.calib_images)
    with tempfile.TemporaryDirectory() as tmp:
        paths = {"fp32": args.model}
        for name in args.layout or LAYOUTS:
            reduce, calibration, correct = LAYOUTS[name]
            out = Path(tmp) / f"{name.replace('/', '-')}.onnx"
            quantize_int8(
                args.model, out, calib, timing_runs=1, reduce_range=reduce,
                calibration=calibration, bias_correction=correct,
            )  # fmt: skip
            paths[f"int8 {name}"] = out
        kitti_hw, wide_hw = letterbox_shape((375, 1242), 640), letterbox_shape((720, 1280), 640)
        ms_kitti = bare_ms(list(paths.values()), kitti_hw, args.threads)
        ms_wide = bare_ms(list(paths.values()), wide_hw, args.threads)
        ort = import_onnxruntime()
        first = sorted((args.val / "image_2").iterdir())[0]
        x, _ = letterbox(read_image(first), 640)  # objectness on a real validation frame
        ref = ort.InferenceSession(str(args.model), providers=["CPUExecutionProvider"])
        ref_obj = ref.run(None, {"images": x})[0][0, :, 4]
        sets = {"object frames": args.val} | ({"sequence": args.tracking} if args.tracking else {})
        sizes = " | ".join(f"ms {w}x{h}" for h, w in (kitti_hw, wide_hw))
        print("| model | " + " | ".join(f"{s} vehicle AP50 | AP70" for s in sets) +
              f" | objectness corr | {sizes} |")  # fmt: skip
        print("|---|" + "---:|" * (2 * len(sets) + 3))
        for (name, path), t_kitti, t_wide in zip(paths.items(), ms_kitti, ms_wide, strict=True):
            cells = []
            for data in sets.values():
                ap = evaluate(EvalConfig(data=data, model=path, threads=args.threads)).detection
                assert ap is not None
                cells += [f"{ap['vehicle']['ap50']:.3f}", f"{ap['vehicle']['ap70']:.3f}"]
            session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
            obj = session.run(None, {"images": x})[0][0, :, 4]
            corr = float(np.corrcoef(ref_obj, obj)[0, 1])
            print(f"| {name} | {' | '.join(cells)} | {corr:.3f} | {t_kitti:.1f} | {t_wide:.1f} |")


if __name__ == "__main__":
    main()
