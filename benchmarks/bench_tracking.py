"""The tracker on KITTI tracking labels with controlled noise: IDF1, smoothed depth, closing
speed, and the time tracking adds per frame.

Every labelled Car box of the 9 shared sequences (0000, 0002-0009; 10 Hz) goes through
`monodist.track.simulate.noisy_detections` (box jitter 5 % of its size, 10 % dropped, 5 % false
positives at random places and classes; seed 0), then the distance method (fused by default)
with the sequence's calibration, then the tracker, exactly as `monodist detect` runs it.

- tracking: MOTA, IDF1, ID switches of Car tracks (monodist.track.metrics, IoU 0.5);
- depth: per-frame and smoothed depth of the same tracked boxes against the label's z;
- closing speed: the track's against -(z_t - z_t-1) * 10 of the same labelled car in
  consecutive frames, for cars within 30 m;
- time: `Tracker.step` per frame, measured on these sequences and on a synthetic 30-object frame.

Usage: python benchmarks/bench_tracking.py [--labels DIR] [--method fused] [--seed 0]
       [--distance-model FILE]
KITTI labels: (c) KITTI Vision Benchmark Suite (Geiger et al., CVPR 2012), CC BY-NC-SA 3.0.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from monodist import kitti
from monodist.camera import load_calib
from monodist.cpu import cpu_features
from monodist.depth.metrics import depth_metrics
from monodist.detections import Detections
from monodist.distance import get_method
from monodist.track.metrics import MotAccumulator
from monodist.track.simulate import Noise, noisy_detections
from monodist.track.tracker import Tracker

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "tracking" / "training"
NAMES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", type=Path, default=SHARED)
    parser.add_argument("--method", default="fused")
    parser.add_argument(
        "--distance-model", type=Path, help="a train-distance regressor instead of the shipped one"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    method = get_method(args.method, model_path=args.distance_model)
    rng = np.random.default_rng(args.seed)
    by_seq: dict[str, list[kitti.LabelledFrame]] = {}
    for frame in kitti.labelled_frames(args.labels):
        by_seq.setdefault(frame.key.split("/")[0], []).append(frame)
    acc = MotAccumulator()
    depth_rows, speed_rows = [], []
    seconds, steps = 0.0, 0
    for seq, frames in by_seq.items():
        intrinsics = load_calib(frames[0].calib)
        wh = kitti.kitti_frame_size(intrinsics.fx, intrinsics.cx, intrinsics.cy)
        tracker = Tracker(fps=10.0)
        previous: dict[int, float] = {}
        for frame in frames:
            number = int(frame.key.split("/")[1])
            labelled = zip(frame.track_ids, frame.objects, strict=True)
            cars = [(t, o) for t, o in labelled if o.type == "Car"]
            xyxy = np.array([o.bbox for _, o in cars]).reshape(-1, 4)
            dets, source = noisy_detections(
                xyxy, np.zeros(len(cars), np.int64), NAMES, wh, Noise(), rng
            )
            dets = method(dets, intrinsics, wh)
            start = time.perf_counter()
            out = tracker.step(dets, number / 10.0)
            seconds += time.perf_counter() - start
            steps += 1
            tid = out.data["track_id"]
            hyp = (tid >= 0) & (out.class_id == 0)
            acc.update(
                [(seq, t) for t, _ in cars], xyxy, [(seq, int(h)) for h in tid[hyp]], out.xyxy[hyp]
            )
            for k in np.flatnonzero((source >= 0) & (tid >= 0)):
                track, obj = cars[source[k]]
                z = obj.location[2]
                if not 0 < z <= 80:
                    continue
                depth_rows.append((z, out.depth_m[k], out.data["depth_smooth_m"][k]))
                closing = out.data["closing_speed_mps"][k]
                if track in previous and z <= 30 and np.isfinite(closing):
                    speed_rows.append((-(z - previous[track]) * 10.0, closing))
            previous = {t: o.location[2] for t, o in cars}

    s = acc.summary()
    z, per_frame, smoothed = np.array(depth_rows).T
    m_frame, m_smooth = depth_metrics(per_frame, z), depth_metrics(smoothed, z)
    true_v, pred_v = np.array(speed_rows).T
    print(f"{len(by_seq)} sequences, {steps} frames, {s['n_gt']} Car boxes; noise {Noise()}")
    print("| Car tracks | MOTA | IDF1 | ID switches |")
    print("|---|---:|---:|---:|")
    print(f"| noisy labelled boxes | {s['mota']:.3f} | {s['idf1']:.3f} | {s['id_switches']} |")
    print()
    print("| depth of tracked Car boxes | n | AbsRel | RMSE m | d<1.25 |")
    print("|---|---:|---:|---:|---:|")
    for name, m in (("per frame", m_frame), ("smoothed", m_smooth)):
        print(f"| {name} | {m['n']} | {m['abs_rel']:.4f} | {m['rmse']:.3f} | {m['delta1']:.3f} |")
    gain = 1 - m_smooth["abs_rel"] / m_frame["abs_rel"]
    print(f"\nsmoothing lowers AbsRel by {100 * gain:.1f} %")
    rmse = np.sqrt(np.mean((pred_v - true_v) ** 2))
    print(
        f"closing speed, Cars within 30 m: RMSE {rmse:.2f} m/s over {len(true_v)} boxes "
        f"(labelled speeds: std {true_v.std():.2f} m/s)"
    )
    print(f"CPU {cpu_features().describe()}:")
    print(f"tracking time on these frames: {1000 * seconds / steps:.3f} ms per frame")
    print(f"tracking time, 30 objects: {1000 * time_30_objects():.3f} ms per frame")


def time_30_objects(frames: int = 300) -> float:
    """Seconds per Tracker.step with 30 cars moving across a frame (after warm-up)."""
    rng = np.random.default_rng(1)
    start_xy = rng.uniform([50, 150], [1150, 300], (30, 2))
    speed = rng.normal(0, 3, (30, 2))
    tracker = Tracker(fps=10.0)
    total = 0.0
    for f in range(frames):
        xy = start_xy + f * speed
        xyxy = np.concatenate([xy - 20, xy + 20], axis=1)
        dets = Detections(
            xyxy, np.full(30, 0.9), np.zeros(30, np.int64), NAMES,
            depth_m=np.full(30, 20.0), depth_std_m=np.full(30, 1.0),
        )  # fmt: skip
        start = time.perf_counter()
        tracker.step(dets, f / 10.0)
        if f >= 20:
            total += time.perf_counter() - start
    return total / (frames - 20)


if __name__ == "__main__":
    main()
