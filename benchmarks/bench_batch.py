"""Throughput of `monodist batch`: 1 and 2 local workers and the Ray engine, same inputs.

The archive is the shared dashcam clips (Udacity highway 1280x720, Udacity lanes 960x540,
nuScenes 800x450; 299 frames), linked `--copies` times into a temporary folder so that there are
enough inputs to share between workers. Every run uses the shipped default model, the fused
distance and the Udacity chessboard calibration for all clips (all three are 16:9; intrinsics are
rescaled to each frame size), no annotated video. workers x threads = cores in every run.

Usage: python benchmarks/bench_batch.py [--copies 4] [--videos ../shared/data/video]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from monodist.cpu import cpu_features

SHARED_VIDEO = Path(__file__).resolve().parents[2] / "shared" / "data" / "video"


def run(root: Path, out: Path, calib: Path, *args: str) -> tuple[float, int, int]:
    command = [sys.executable, "-m", "monodist", "batch", str(root), "--out", str(out)]
    command += ["--calib", str(calib), "-q", *args]
    start = time.perf_counter()
    subprocess.run(command, check=True, env=os.environ | {"RAY_USAGE_STATS_ENABLED": "0"})
    seconds = time.perf_counter() - start
    entries = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    assert all(e["status"] == "done" for e in entries), entries
    return seconds, sum(e["frames"] for e in entries), len(entries)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--videos", type=Path, default=SHARED_VIDEO)
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument("--ray", action=argparse.BooleanOptionalAction, default=True)
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0))
    calib = args.videos / "udacity_highway_1280x720.intrinsics.json"
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "archive"
        for k in range(args.copies):
            for video in sorted(args.videos.glob("*.mp4")):
                (root / f"copy{k}").mkdir(parents=True, exist_ok=True)
                (root / f"copy{k}" / video.name).symlink_to(video)
        configs = [("local, 1 worker", ["--workers", "1", "--threads", str(cores)])]
        if cores > 1:
            configs.append((f"local, {cores} workers", ["--workers", str(cores), "--threads", "1"]))
        if args.ray:
            configs.append((f"ray, {cores} workers", ["--engine", "ray", "--workers", str(cores),
                                                       "--threads", "1"]))  # fmt: skip
        print(f"CPU {cpu_features().describe()}, {cores} cores; {args.copies} x 3 clips")
        print("| engine | inputs | frames | seconds | frames/s | inputs/min |")
        print("|---|---:|---:|---:|---:|---:|")
        for name, extra in configs:
            out = Path(tmp) / name.replace(" ", "_").replace(",", "")
            seconds, frames, inputs = run(root, out, calib, *extra)
            shutil.rmtree(out)
            print(
                f"| {name} | {inputs} | {frames} | {seconds:.1f} | {frames / seconds:.1f} | "
                f"{60 * inputs / seconds:.1f} |"
            )


if __name__ == "__main__":
    main()
