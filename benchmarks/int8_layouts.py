"""int8 layouts beside fp32 on this CPU: accuracy on the validation drives and speed.

Quantises an fp32 model twice, with 8-bit weights (the earlier layout) and with 7-bit weights
(`reduce_range`, what is shipped: no 16-bit saturation on CPUs without VNNI), both calibrated on
the same training-pool frames, and prints for fp32 and each layout: vehicle and Car AP50 / AP70
on the by-drive validation frames (`monodist.evaluate`), the objectness correlation with fp32
on a validation frame, and the bare model time at 640x224 (KITTI) and 640x384 (16:9), 2
threads, median of interleaved runs, with the CPU and its flags and what `--precision auto`
picks on it.

Usage: python benchmarks/int8_layouts.py --model models/default.onnx
           --calib-images /work/cache/calib200 --val /work/cache/detector/val/object
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from monodist.cpu import choose_precision, cpu_features
from monodist.detector import OnnxDetector
from monodist.evaluate import AP_CONF, AP_NMS_IOU, EvalConfig, evaluate
from monodist.io.sources import read_image
from monodist.preprocess import letterbox
from monodist.runtime import import_onnxruntime
from monodist.train.export import _calibration_images, _median_ms, quantize_int8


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
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    cpu = cpu_features()
    print(f"CPU: {cpu.describe()}; --precision auto picks {choose_precision('auto', cpu).label()}")
    calib = _calibration_images(args.calib_images)
    with tempfile.TemporaryDirectory() as tmp:
        paths = {"fp32": args.model}
        for name, reduce in (("int8, 8-bit weights", False), ("int8, 7-bit weights", True)):
            out = Path(tmp) / f"{'7' if reduce else '8'}bit.onnx"
            quantize_int8(args.model, out, calib, timing_runs=1, reduce_range=reduce)
            paths[name] = out
        ms224 = bare_ms(list(paths.values()), (224, 640), args.threads)
        ms384 = bare_ms(list(paths.values()), (384, 640), args.threads)
        ort = import_onnxruntime()
        first = sorted((args.val / "image_2").iterdir())[0]
        x, _ = letterbox(read_image(first), 640)  # objectness on a real validation frame
        ref = ort.InferenceSession(str(args.model), providers=["CPUExecutionProvider"])
        ref_obj = ref.run(None, {"images": x})[0][0, :, 4]
        print("| model | vehicle AP50 | vehicle AP70 | Car AP50 | Car AP70 | objectness corr |"
              " ms 640x224 | ms 640x384 |")  # fmt: skip
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        for (name, path), t224, t384 in zip(paths.items(), ms224, ms384, strict=True):
            detector = OnnxDetector(path, conf=AP_CONF, iou=AP_NMS_IOU, threads=args.threads)
            result = evaluate(EvalConfig(data=args.val, model=path), detector=detector)
            ap = result.detection
            assert ap is not None
            session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
            obj = session.run(None, {"images": x})[0][0, :, 4]
            corr = float(np.corrcoef(ref_obj, obj)[0, 1])
            print(f"| {name} | {ap['vehicle']['ap50']:.3f} | {ap['vehicle']['ap70']:.3f} | "
                  f"{ap['Car']['ap50']:.3f} | {ap['Car']['ap70']:.3f} | {corr:.3f} | "
                  f"{t224:.1f} | {t384:.1f} |")  # fmt: skip


if __name__ == "__main__":
    main()
