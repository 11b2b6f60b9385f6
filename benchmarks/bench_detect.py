"""Frames per second of the detector alone and of the whole detect path, in the same run.

For each model (fp32, int8) and input shape (the 736x224 rectangle a KITTI frame letterboxes to,
and the 640x640 square), on one real KITTI frame repeated:

  model              `OnnxDetector.infer` on a tensor letterboxed once (onnxruntime alone)
  path               frame in memory -> letterbox -> infer -> decode / NMS -> frame pixels
                     -> pinhole distance (`OnnxDetector.__call__` + `distance.pinhole`)
  path+png           the same, each frame first decoded from its PNG bytes (cv2.imdecode)
  path+png prefetch  the same, with a reader thread decoding frame i + 1 during frame i

The variants are timed in alternating blocks (model, path, ..., model, path, ...) so a change of
machine load from other processes hits neighbouring blocks alike: frames/s is the median block,
the ratio variant / model the median over rounds of the ratio within a round ("best" figures,
the fastest block, are in the JSON). The ratio path / model is what the detect path keeps of the
model's speed. Also the per-stage cost (ms, best of 5) of the work around the model: PNG decode,
letterbox, decode + NMS, pinhole.

Without --model, a random-init cbam-yolov7-tiny is exported (and quantised to int8 on the KITTI
frames at hand) with monodist.train.export, which needs torch; a random-init model finds no
boxes at conf 0.25, so --conf 0.01 shows the cost of NMS with many candidates.

With --clip, systems side by side on a video instead, each in its own process, in alternating
rounds: monodist (the shipped fp32 and int8 models, or --model / --int8-model, on the CPU
provider, each as `detect` runs it by default (two frames in the model at once,
`monodist.cpu.model_streams`) and one frame at once, fp32 also on OpenVINO where it loads (the
plugin, or the onnxruntime-openvino build this python runs); fused distance, tracking on, no
frames written) beside Ultralytics (`--ultralytics PYTHON`: an environment with `ultralytics`
installed, running `--ultralytics-model`, e.g. a dynamic yolov8n ONNX) and the official YOLOv7
`detect.py` (`--yolov7 REPO --yolov7-python PYTHON --yolov7-weights PT`, `--nosave`) where they
are given.
Per run: start-up (process start to first frame), steady-state frames/s (after the first 10
frames) and whole-process frames/s; the table has their medians and, per system, the median
over rounds of its steady frames/s over monodist fp32's in the same round.

KITTI frames: (c) KITTI Vision Benchmark Suite (Geiger et al., CVPR 2012), CC BY-NC-SA 3.0.

Usage: python benchmarks/bench_detect.py [--model M.onnx] [--int8-model M8.onnx] [--json OUT]
       python benchmarks/bench_detect.py --clip examples/video/udacity_highway_1280x720.mp4
           --calib examples/video/udacity_highway_1280x720.intrinsics.json [--rounds 3]
           [--ultralytics ~/venvs/ul/bin/python --ultralytics-model yolov8n.onnx]
           [--yolov7 ~/yolov7 --yolov7-python ~/venvs/y7/bin/python --yolov7-weights yolov7-tiny.pt]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from monodist.camera import load_calib
from monodist.cpu import cpu_features
from monodist.detector import OnnxDetector
from monodist.distance import pinhole
from monodist.postprocess import batched_nms, decode
from monodist.preprocess import letterbox

KITTI = Path("/work/shared/data/kitti/object/training")
SHAPES = {"rect": None, "square": (640, 640)}  # None: the stride-32 rectangle for the frame


def export_random_models(folder: Path, int8: bool) -> dict[str, Path]:
    """A random-init cbam-yolov7-tiny (5 KITTI classes) as fp32 ONNX, and an int8 copy."""
    import torch

    from monodist.train.export import export_onnx, quantize_int8
    from monodist.train.model import ModelConfig, build_model

    torch.manual_seed(0)
    model = build_model(ModelConfig(arch="cbam-yolov7-tiny", num_classes=5)).eval()
    names = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
    paths = {"fp32": export_onnx(model, folder / "fp32.onnx", names=names).path}
    if int8:
        calib = sorted((KITTI / "image_2").glob("*.png"))
        paths["int8"] = quantize_int8(paths["fp32"], folder / "int8.onnx", calib).path
    return paths


def per_call_ms(fn: Callable[[], object], n: int) -> float:
    """Mean ms of one call over n calls."""
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - start) / n * 1e3


def best_ms(fn: Callable[[], object], n: int, repeats: int = 5) -> float:
    """Like timeit: the best of a few means, the least disturbed by other load."""
    return min(per_call_ms(fn, n) for _ in range(repeats))


def prefetched_ms(
    decode_png: Callable[[], np.ndarray], detect: Callable[[np.ndarray], object], n: int
) -> float:
    """Mean ms per frame when a reader thread decodes frame i + 1 while frame i is detected."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        start = time.perf_counter()
        pending = pool.submit(decode_png)
        for _ in range(n):
            frame = pending.result()
            pending = pool.submit(decode_png)
            detect(frame)
        pending.result()
        return (time.perf_counter() - start) / n * 1e3


def bench_model(
    path: Path, shape: tuple[int, int] | None, png: bytes, args: argparse.Namespace
) -> dict[str, object]:
    """Timings for one model at one input shape."""
    det = OnnxDetector(path, imgsz=shape or 640, conf=args.conf, threads=args.threads)
    intr = load_calib(KITTI / "calib" / f"{args.frame}.txt")
    buffer = np.frombuffer(png, np.uint8)

    def decode_png() -> np.ndarray:
        return cv2.imdecode(buffer, cv2.IMREAD_COLOR)

    def detect(frame: np.ndarray) -> object:
        return pinhole(det(frame), intr, (frame.shape[1], frame.shape[0]))

    frame = decode_png()
    tensor, box = letterbox(frame, det.letterbox_hw or det.imgsz, det.stride)
    runs: dict[str, Callable[[int], float]] = {
        "model": lambda n: per_call_ms(lambda: det.infer(tensor), n),
        "path": lambda n: per_call_ms(lambda: detect(frame), n),
        "path+png": lambda n: per_call_ms(lambda: detect(decode_png()), n),
        "path+png prefetch": lambda n: prefetched_ms(decode_png, detect, n),
    }
    for run in runs.values():  # warm-up: first runs allocate and pick kernels
        run(args.warmup)
    # Alternating blocks: each round times every variant once, back to back, so a change of load
    # from other processes hits neighbouring blocks alike; ratios are taken within a round.
    # CPU time (all threads of this process) per frame is also kept: other processes slow the
    # wall clock but barely change the work done, so cpu ratios show the overhead under load.
    blocks: dict[str, list[float]] = {name: [] for name in runs}
    cpu: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.rounds):
        for name, run in runs.items():
            cpu_start = time.process_time()
            blocks[name].append(run(args.block))
            cpu[name].append((time.process_time() - cpu_start) / args.block * 1e3)
    result: dict[str, object] = {"input_hw": list(tensor.shape[2:])}
    for name, times in blocks.items():
        result[f"{name} fps"] = 1e3 / statistics.median(times)
        result[f"{name} best fps"] = 1e3 / min(times)
        result[f"{name} cpu ms"] = statistics.median(cpu[name])
        if name != "model":
            paired = [m / t for m, t in zip(blocks["model"], times, strict=True)]
            result[f"{name} / model"] = statistics.median(paired)
            result[f"{name} / model cpu"] = result["model cpu ms"] / result[f"{name} cpu ms"]

    # The work around the model, stage by stage.
    rows = det.infer(tensor)[0]
    dets = det(frame)

    def post() -> object:
        xyxy, score, cls = decode(rows, det.conf, len(det.names))
        return box.to_frame(xyxy[batched_nms(xyxy, score, cls, det.iou)])

    result |= {
        "boxes_per_frame": len(dets),
        "candidates_over_conf": int((rows[:, 4] > det.conf).sum()),
        "png_decode_ms": best_ms(decode_png, 5),
        "letterbox_ms": best_ms(lambda: letterbox(frame, det.letterbox_hw or det.imgsz), 50),
        "decode_nms_ms": best_ms(post, 50),
        "pinhole_ms": best_ms(lambda: pinhole(dets, intr, (frame.shape[1], frame.shape[0])), 50),
        "blocks_ms": blocks,
        "cpu_ms_per_frame": cpu,
    }
    return result


VARIANTS = ("model", "path", "path+png", "path+png prefetch")


def print_tables(results: dict[str, dict[str, object]]) -> None:
    """Frames/s (median block, best block in brackets) with ratios; then CPU ratios and stages."""
    print(f"{'':<13}{'HxW':>8}" + "".join(f"{v:>24}" for v in VARIANTS))
    for name, r in results.items():
        cells = [f"{r[f'{v} fps']:.2f} ({r[f'{v} best fps']:.2f})" for v in VARIANTS]
        cells = [cells[0]] + [
            f"{c} {r[f'{v} / model']:.0%}" for c, v in zip(cells[1:], VARIANTS[1:], strict=True)
        ]
        hw = "x".join(map(str, r["input_hw"]))
        print(f"{name:<13}{hw:>8}" + "".join(f"{c:>24}" for c in cells))
    print(
        f"\n{'':<13}{'cpu ms/frame model':>19}{'path/model':>11}{'+png/model':>11}"
        f"{'letterbox':>10}{'dec+nms':>9}{'pinhole':>9}{'png':>7}{'boxes':>7}  (cpu ratios, ms)"
    )
    for name, r in results.items():
        print(
            f"{name:<13}{r['model cpu ms']:>19.1f}{r['path / model cpu']:>11.1%}"
            f"{r['path+png / model cpu']:>11.1%}{r['letterbox_ms']:>10.2f}"
            f"{r['decode_nms_ms']:>9.2f}{r['pinhole_ms']:>9.2f}{r['png_decode_ms']:>7.1f}"
            f"{r['boxes_per_frame']:>7}"
        )


# --- systems side by side on a clip (--clip) ------------------------------------------------

WARM_FRAMES = 10  # frames before the steady-state clock starts

# Each driver prints FRAME once per finished frame; the parent timestamps the lines as they come.
MONODIST_DRIVER = """
import sys
from pathlib import Path
from monodist.camera import CalibrationSource
from monodist.cpu import model_streams
from monodist.detector import OnnxDetector
from monodist.distance import get_method
from monodist.io.sinks import Sink
from monodist.pipeline import run
from monodist.track.stage import TrackingOptions

class Tick(Sink):
    def write(self, result):
        print("FRAME", flush=True)

clip, calib, model, device, conf, streams = sys.argv[1:7]
# as `detect` runs it: its default frames at once and threads per frame, or one frame
streams, threads = model_streams(None if streams == "auto" else int(streams), None, device)
detector = OnnxDetector(Path(model), conf=float(conf), device=device, threads=threads)
run([clip], detector, CalibrationSource.from_options(Path(calib)), get_method("fused"), [Tick()],
    progress=False, tracking=TrackingOptions(), streams=streams)
"""
ULTRALYTICS_DRIVER = """
import sys
from ultralytics import YOLO
clip, model, conf, imgsz = sys.argv[1:5]
for _ in YOLO(model, task="detect").predict(
    clip, stream=True, conf=float(conf), imgsz=int(imgsz), device="cpu", verbose=False
):
    print("FRAME", flush=True)
"""
# detect.py prints one "... Done. (x ms) Inference, (y ms) NMS" line a frame
YOLOV7_FRAME = re.compile(r"Done\. \(")


def systems(args: argparse.Namespace) -> dict[str, tuple[list[str], Path | None, re.Pattern]]:
    """name -> (command, working folder, pattern of a per-frame output line)."""
    from monodist.detector import default_model_path

    tick = re.compile(r"^FRAME$")
    clip, calib, conf = str(args.clip.resolve()), str(args.calib.resolve()), str(args.clip_conf)
    runs = {  # (precision, device, frames in the model at once: detect's default or one)
        "monodist fp32": ("fp32", "cpu", "auto"),
        "monodist int8": ("int8", "cpu", "auto"),
        "monodist fp32, one frame at once": ("fp32", "cpu", "1"),
        "monodist int8, one frame at once": ("int8", "cpu", "1"),
    }
    if _openvino_loads():
        runs["monodist fp32, OpenVINO"] = ("fp32", "openvino", "auto")
    given = {"fp32": args.model, "int8": args.int8_model}
    out = {}
    for name, (precision, device, streams) in runs.items():
        model = str(given[precision] or default_model_path(precision))
        command = [sys.executable, "-c", MONODIST_DRIVER, clip, calib, model, device, conf, streams]
        out[name] = (command, None, tick)
    if args.ultralytics:
        model, python = str(args.ultralytics_model.resolve()), os.path.abspath(args.ultralytics)
        command = [python, "-c", ULTRALYTICS_DRIVER, clip, model, conf, "640"]
        out["Ultralytics"] = (command, None, tick)
    if args.yolov7:
        command = [
            # abspath, not resolve: a venv's python is a symlink that must stay one
            os.path.abspath(args.yolov7_python), "-u", "detect.py", "--weights",
            str(args.yolov7_weights.resolve()), "--source", clip, "--conf-thres", conf,
            "--device", "cpu", "--nosave", "--no-trace",
        ]  # fmt: skip
        out["YOLOv7 detect.py"] = (command, args.yolov7, YOLOV7_FRAME)
    return out


def _openvino_loads() -> bool:
    """Whether `--device openvino` can run here (the plugin installed and loading, or the
    provider built into this onnxruntime), the same check the detector makes: one that fails
    to load is skipped, not run."""
    from monodist import openvino
    from monodist.runtime import import_onnxruntime

    try:
        openvino.load(import_onnxruntime())
    except openvino.OpenVinoUnavailable:
        return False
    return True


def time_process(command: list[str], cwd: Path | None, frame_line: re.Pattern) -> dict:
    """Start-up, steady-state and whole-process figures of one run of a system."""
    env = dict(os.environ, ORT_DISABLE_TELEMETRY="1", PYTHONUNBUFFERED="1")
    with tempfile.TemporaryFile("w+") as errors:
        start = time.perf_counter()
        proc = subprocess.Popen(
            command, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=errors, text=True
        )
        assert proc.stdout is not None
        ticks = [time.perf_counter() - start for line in proc.stdout if frame_line.search(line)]
        code = proc.wait()
        whole = time.perf_counter() - start
        if code or len(ticks) <= WARM_FRAMES + 1:
            errors.seek(0)
            last = (errors.read().strip().splitlines() or ["no output"])[-1]
            raise SystemExit(f"{command[0]} exited {code} after {len(ticks)} frames: {last}")
    steady = (len(ticks) - 1 - WARM_FRAMES) / (ticks[-1] - ticks[WARM_FRAMES])
    return {"frames": len(ticks), "startup_s": ticks[0], "steady_fps": steady,
            "whole_fps": len(ticks) / whole}  # fmt: skip


def compare_systems(args: argparse.Namespace) -> dict:
    """Alternating rounds of every system; medians and paired ratios to monodist fp32."""
    found = systems(args)
    runs: dict[str, list[dict]] = {name: [] for name in found}
    for _ in range(args.rounds):
        for name, (command, cwd, pattern) in found.items():
            runs[name].append(time_process(command, cwd, pattern))
    base = [r["steady_fps"] for r in runs["monodist fp32"]]
    print(f"CPU {cpu_features().describe()}; {args.clip.name}, conf {args.clip_conf}, "
          f"{args.rounds} alternating rounds (medians)")  # fmt: skip
    print("| system | steady frames/s | / monodist fp32 | whole-process frames/s | start-up s |")
    print("|---|---:|---:|---:|---:|")
    table = {}
    for name, rows in runs.items():
        ratio = statistics.median(r["steady_fps"] / b for r, b in zip(rows, base, strict=True))
        row = {k: statistics.median(r[k] for r in rows) for k in rows[0]} | {"ratio": ratio}
        table[name] = row
        print(f"| {name} | {row['steady_fps']:.1f} | {ratio:.2f} | {row['whole_fps']:.1f} "
              f"| {row['startup_s']:.1f} |")  # fmt: skip
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, help="fp32 ONNX (default: export a random-init one)")
    parser.add_argument("--int8-model", type=Path, help="int8 ONNX of the same model")
    parser.add_argument("--no-int8", action="store_true", help="skip int8 when exporting")
    parser.add_argument("--frame", default="000001", help="KITTI object frame id")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    parser.add_argument("--conf", type=float, default=0.25)
    parser.add_argument(
        "--rounds", type=int, default=5, help="timed blocks per measurement (--clip: rounds)"
    )
    parser.add_argument("--block", type=int, default=8, help="frames per timed block")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    clip = parser.add_argument_group("systems side by side on a video")
    clip.add_argument("--clip", type=Path, help="video to run every system on")
    clip.add_argument("--calib", type=Path, help="the clip's intrinsics (monodist)")
    clip.add_argument("--clip-conf", type=float, default=0.5, help="score threshold for all")
    clip.add_argument("--ultralytics", type=Path, help="python of an environment with ultralytics")
    clip.add_argument("--ultralytics-model", type=Path, help="model for Ultralytics (.onnx/.pt)")
    clip.add_argument("--yolov7", type=Path, help="clone of the official YOLOv7 repository")
    clip.add_argument("--yolov7-python", type=Path, help="python of an environment for it")
    clip.add_argument("--yolov7-weights", type=Path, help="e.g. yolov7-tiny.pt")
    args = parser.parse_args()
    if args.clip:
        if args.calib is None:
            parser.error("--clip needs --calib (the clip's intrinsics)")
        if args.ultralytics and not args.ultralytics_model:
            parser.error("--ultralytics needs --ultralytics-model")
        if args.yolov7 and not (args.yolov7_python and args.yolov7_weights):
            parser.error("--yolov7 needs --yolov7-python and --yolov7-weights")
        table = compare_systems(args)
        if args.json:
            args.json.write_text(json.dumps({"clip": str(args.clip), "systems": table}, indent=2))
        return

    png = (KITTI / "image_2" / f"{args.frame}.png").read_bytes()
    with tempfile.TemporaryDirectory(prefix="monodist-bench-") as tmp:
        if args.model:
            models = {"fp32": args.model}
            if args.int8_model:
                models["int8"] = args.int8_model
        else:
            models = export_random_models(Path(tmp), int8=not args.no_int8)
        results = {
            f"{precision}/{shape_name}": bench_model(path, shape, png, args)
            for precision, path in models.items()
            for shape_name, shape in SHAPES.items()
        }

    print(
        f"CPU {cpu_features().describe()}; frame {args.frame}.png, threads "
        f"{args.threads or 'default'}, conf {args.conf}: frames/s, median block (best block); "
        "% = median of paired ratios to the model"
    )
    print_tables(results)
    if args.json:
        meta = {"frame": args.frame, "threads": args.threads, "conf": args.conf}
        meta["cpu"] = cpu_features().describe()
        args.json.write_text(json.dumps({"settings": meta, "results": results}, indent=2))


if __name__ == "__main__":
    main()
