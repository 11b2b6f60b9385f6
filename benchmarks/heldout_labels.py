"""A KITTI label folder of the held-out recording drives only, for `monodist eval --gt-boxes`.

The shipped distance regressor was trained on every drive but a held-out fifth (its card,
models/distance_regressor.json, lists them: `holdout_drives`). This writes symlinks to the
label and calib files of the object frames (and tracking sequences) of those drives, so the
held-out figures come from the command users run:

    python benchmarks/heldout_labels.py --out /tmp/kitti_heldout
    monodist eval --data /tmp/kitti_heldout/object --gt-boxes --classes car --json heldout.json

KITTI labels: (c) KITTI Vision Benchmark Suite (Geiger, Lenz, Urtasun, CVPR 2012), CC BY-NC-SA.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from monodist.depth.dataset import TRACKING_DRIVES
from monodist.depth.learned import default_model_path

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not dst.exists():
        dst.symlink_to(src.resolve())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--object", type=Path, default=SHARED / "object" / "labels_only")
    parser.add_argument("--drives", type=Path, default=SHARED / "object" / "frame_to_drive.csv")
    parser.add_argument("--tracking", type=Path, default=SHARED / "tracking" / "training")
    parser.add_argument("--card", type=Path, default=default_model_path().with_suffix(".json"))
    args = parser.parse_args()

    held = set(json.loads(args.card.read_text())["holdout_drives"])
    with args.drives.open(newline="") as f:
        frames = [row["frame_id"] for row in csv.DictReader(f) if row["raw_drive"] in held]
    # frame_to_drive.csv covers all 7,481 KITTI frames; the labels at hand are half of them
    frames = [f for f in frames if (args.object / "label_2" / f"{f}.txt").is_file()]
    for frame in frames:
        for sub in ("label_2", "calib"):
            _link(args.object / sub / f"{frame}.txt", args.out / "object" / sub / f"{frame}.txt")
    seqs = [seq for seq, drive in TRACKING_DRIVES.items() if drive in held]
    for seq in seqs:
        for sub in ("label_02", "calib"):
            _link(args.tracking / sub / f"{seq}.txt", args.out / "tracking" / sub / f"{seq}.txt")
    print(f"{len(held)} held-out drives: {len(frames)} object frames, tracking sequences {seqs}")


if __name__ == "__main__":
    main()
