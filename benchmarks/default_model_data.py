"""Training view of the pseudo-labelled dataset for the default detector.

The pseudo-label recipe (docs/pseudolabels.md) writes one KITTI object folder with every frame
once. The default model is trained on a view of it, made of symlinks: the held-out clip's frames
(nuScenes) left out, and the 13 KITTI frames with real labels repeated, so that KITTI, the domain
`monodist eval` measures, is not outweighed ten to one by dashcam frames. Repeats are new ids
(`<id>_r<k>`) pointing at the same files; augmentation makes each pass differ.

Usage: python benchmarks/default_model_data.py --src /work/cache/pseudo_kitti
           --out /work/cache/pseudo_train_v2 --repeat-kitti 6 --exclude nuscenes
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

SUBDIRS = ("image_2", "label_2", "calib")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--src", type=Path, required=True, help="pseudolabel output folder")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--repeat-kitti", type=int, default=6, help="copies of each KITTI frame")
    parser.add_argument("--exclude", action="append", default=[], help="source path substring")
    args = parser.parse_args()

    with open(args.src / "frames.csv", newline="") as f:
        frames = list(csv.DictReader(f))
    counts = {"kitti": 0, "other": 0, "excluded": 0}
    for sub in SUBDIRS:
        (args.out / sub).mkdir(parents=True, exist_ok=True)
    for row in frames:
        if any(part in row["source"] for part in args.exclude):
            counts["excluded"] += 1
            continue
        is_kitti = row["kind"] == "kitti"
        copies = args.repeat_kitti if is_kitti else 1
        counts["kitti" if is_kitti else "other"] += copies
        for k in range(copies):
            new_id = row["id"] if k == 0 else f"{row['id']}_r{k}"
            for sub in SUBDIRS:
                # one file per id and folder; images are .png or .jpg
                (source,) = (args.src / sub).glob(f"{row['id']}.*")
                link = args.out / sub / f"{new_id}{source.suffix}"
                if not link.exists():
                    link.symlink_to(source.resolve())
    print(f"{args.out}: {counts}")


if __name__ == "__main__":
    main()
