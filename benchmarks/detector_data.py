"""Build the default detector's data: a by-drive validation set and a pseudo-labelled training pool.

Validation (never trained on, `monodist.train.holdout`): every labelled KITTI object frame of the
validation drives, as `OUT/val/object`, and tracking sequence 0002 (drive 0011) as
`OUT/val/tracking`; `OUT/val/clean_object` holds those of the drives that no ancestor of the shipped
model trained on either (`holdout.ANCESTOR_DRIVES` left out). Training: the other labelled object
frames with their real labels, plus every still and a stride-sampled share of every clip in
`shared/`, labelled by a teacher ensemble (`--teacher`; by default the three whose labels measured
best, docs/pseudolabels.md; the shipped model's pool used four), minus any source from a validation
drive. The pool is labelled in two processes (stills | clips + KITTI) into OUT/pseudo_stills and
OUT/pseudo_clips, then viewed as one KITTI folder `OUT/train` of symlinks (`write_training_view`).
`OUT/paste_positions.txt` holds the boxes of whole vehicles of the 3,755 labels-only KITTI frames
(not of validation drives) as frame fractions, where copy-paste puts vehicle crops.

Usage: python benchmarks/detector_data.py --shared ../shared --out /work/cache/detector
           [--frames-per-clip 30] [--teacher NAME ...] [--scales 1.5,1,0.5,0] [--repeat-wide 3]
           [--thin camvid=2] [--skip-labelling]
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing
import os
import shutil
import time
from pathlib import Path

import numpy as np

from monodist.camera import load_calib
from monodist.kitti import IMAGE_SUFFIXES, kitti_frame_size, read_labels
from monodist.train.data import WIDE_ASPECT
from monodist.train.holdout import (
    ANCESTOR_DRIVES,
    VAL_DRIVES,
    from_validation_drive,
    read_frame_drives,
    split_by_drive,
)
from monodist.train.pseudolabel import build_pseudo_dataset
from monodist.train.teachers import TilingConfig

SUBDIRS = ("image_2", "label_2", "calib")
# the ensemble whose written labels matched KITTI's best on the validation drives
# (benchmarks/label_quality.py; docs/pseudolabels.md): the two fast teachers pulled it down
BEST_TEACHERS = ("yolox-nano", "nanodet-m-416", "nanodet-m-320")
# the teachers' passes (monodist.train.teachers.TilingConfig): a pass at 1.5x the frame's size
# lifted the best three's fused vehicle AP50 / AP70 on the validation drives from 0.772 / 0.511
# to 0.808 / 0.604 for 2.4x their time (docs/pseudolabels.md); the shipped model's pool was
# labelled with 1,0.5,0
BEST_SCALES = "1.5,1,0.5,0"


def link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not dst.exists():
        dst.symlink_to(src.resolve())


def object_frames(folders: list[Path]) -> dict[str, Path]:
    """frame id -> its object folder (ids are unique across KITTI's training set)."""
    return {p.stem: root for root in folders for p in sorted((root / "label_2").glob("*.txt"))}


def link_object_frames(ids: list[str], where: dict[str, Path], out: Path) -> None:
    for frame_id in ids:
        root = where[frame_id]
        for sub in SUBDIRS:
            (src,) = (root / sub).glob(f"{frame_id}.*")
            link(src, out / sub / src.name)


def paste_positions(labels_only: Path, drives: dict[str, str]) -> np.ndarray:
    """Whole (untruncated, visible) vehicle boxes of KITTI labels as fractions of their frame."""
    rows = []
    for label in sorted((labels_only / "label_2").glob("*.txt")):
        if drives.get(label.stem) in VAL_DRIVES or label.stem not in drives:
            continue
        intr = load_calib(labels_only / "calib" / label.name)
        w, h = kitti_frame_size(intr.fx, intr.cx, intr.cy)
        rows += [
            [o.bbox[0] / w, o.bbox[1] / h, o.bbox[2] / w, o.bbox[3] / h]
            for o in read_labels(label)
            if o.type in ("Car", "Van", "Truck") and o.truncated < 0.1 and o.occluded == 0
        ]
    return np.clip(np.array(rows, np.float32), 0, 1)


def scales(text: str) -> tuple[float, ...]:
    """`--scales 1.5,1,0.5,0` -> (1.5, 1.0, 0.5, 0.0)."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not comma-separated numbers: {text!r}") from None
    if not values or any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"scales must be >= 0: {text!r}")
    return values


def label_part(kwargs: dict) -> str:
    os.environ["ORT_DISABLE_TELEMETRY"] = "1"
    manifest = build_pseudo_dataset(**kwargs, threads=1, progress=False)
    return f"{manifest.out}: {manifest.frames} frames, {manifest.seconds:.0f} s, {manifest.counts}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--frames-per-clip", type=int, default=30)
    parser.add_argument(
        "--teacher", action="append", default=None,
        help="a teacher of the labelling ensemble (repeatable; default: the three whose labels "
        f"measured best on the validation drives, {', '.join(BEST_TEACHERS)})",
    )  # fmt: skip
    parser.add_argument(
        "--scales", default=BEST_SCALES, type=scales,
        help="the teachers' passes: frame size factors, 0 = the whole frame in one square",
    )  # fmt: skip
    parser.add_argument("--skip-labelling", action="store_true", help="reuse OUT/pseudo_*")
    parser.add_argument("--repeat-wide", type=int, default=3, help="copies of KITTI-shaped frames")
    parser.add_argument(
        "--thin", action="append", default=["camvid=2"], metavar="NAME=N",
        help="keep every N-th frame of sources whose path contains NAME",
    )  # fmt: skip
    args = parser.parse_args()
    data = args.shared / "data"
    kitti = data / "kitti"

    # 1. the split of the labelled object frames, by raw drive
    where = object_frames([kitti / "object/training", kitti / "object/training_more"])
    drives = read_frame_drives(kitti / "object/frame_to_drive.csv")
    train_ids, val_ids = split_by_drive(where, drives)
    link_object_frames(val_ids, where, args.out / "val/object")
    clean_ids = [i for i in val_ids if drives[i] not in ANCESTOR_DRIVES]
    link_object_frames(clean_ids, where, args.out / "val/clean_object")
    link_object_frames(train_ids, where, args.out / "kitti_train")
    tracking = kitti / "tracking/training"
    link(tracking / "image_02/0002", args.out / "val/tracking/image_02/0002")
    # the labels cover 233 frames, the images the first 91: keep the labels of those frames
    have = {int(p.stem) for p in (tracking / "image_02/0002").iterdir()}
    lines = (tracking / "label_02/0002.txt").read_text().splitlines(keepends=True)
    (args.out / "val/tracking/label_02").mkdir(parents=True, exist_ok=True)
    (args.out / "val/tracking/label_02/0002.txt").write_text(
        "".join(line for line in lines if int(line.split()[0]) in have)
    )
    link(tracking / "calib/0002.txt", args.out / "val/tracking/calib/0002.txt")
    val_drives = sorted({drives[i] for i in val_ids})
    print(f"val: {len(val_ids)} object frames of {len(val_drives)} drives + sequence 0002 "
          f"({len(clean_ids)} in val/clean_object)")  # fmt: skip
    print(f"train: {len(train_ids)} labelled object frames of "
          f"{len({drives[i] for i in train_ids})} drives")  # fmt: skip

    positions = paste_positions(kitti / "object/labels_only", drives)
    np.savetxt(args.out / "paste_positions.txt", positions, fmt="%.5f")
    print(f"copy-paste: {len(positions)} vehicle boxes of labels-only frames")
    parts = {"s": args.out / "pseudo_stills", "v": args.out / "pseudo_clips"}
    if not args.skip_labelling:
        label_pool(args, parts)
    write_training_view(args, parts)


def label_pool(args: argparse.Namespace, parts: dict[str, Path]) -> None:
    """Pseudo-label every still and a share of every clip, in two processes."""
    data = args.shared / "data"
    # unlabelled sources, minus those of a validation drive
    still_dirs = [data / "unlabelled", *sorted(p for p in (data / "unlabelled_more").iterdir()
                                               if p.is_dir())]  # fmt: skip
    stills = [p for d in still_dirs for p in sorted(d.iterdir())
              if p.suffix.lower() in IMAGE_SUFFIXES and not from_validation_drive(p)]  # fmt: skip
    videos = sorted([*data.glob("video/*.mp4"), *data.glob("video/more/*.mp4")])
    videos = [v for v in videos if not from_validation_drive(v)]
    print(f"pool: {len(stills)} stills, {len(videos)} clips (about {args.frames_per_clip} each)")

    common = dict(
        teachers_dir=args.shared / "teachers",
        teacher_names=args.teacher or list(BEST_TEACHERS),
        tiling=TilingConfig(scales=args.scales),
        overwrite=True,
    )
    jobs = [
        dict(out=parts["s"], kitti_dirs=[], videos=[], stills=stills),
        dict(
            out=parts["v"], kitti_dirs=[args.out / "kitti_train"], videos=videos, stills=[],
            video_stride=1, frames_per_clip=args.frames_per_clip,
        ),
    ]  # fmt: skip
    started = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        for line in pool.map(label_part, [common | job for job in jobs]):
            print(line)
    print(f"labelled in {time.perf_counter() - started:.0f} s")


def write_training_view(args: argparse.Namespace, parts: dict[str, Path]) -> None:
    """OUT/train: symlinks with a prefix per part (ids s<id>, v<id>), weighted towards KITTI.

    KITTI's wide frames (the domain `monodist eval` measures, 16 % of the pool) appear
    `--repeat-wide` times (ids <id>_r<k>; augmentation makes each pass differ), and sources
    matching a `--thin NAME=N` keep every N-th frame (CamVid's 609 low-resolution stills are
    half the pool otherwise). `OUT/train/sources.csv` maps each id back to its input.
    """
    train = args.out / "train"
    if train.exists():
        shutil.rmtree(train)
    thin = dict(rule.split("=") for rule in args.thin)
    rows = []
    for prefix, folder in parts.items():
        with open(folder / "frames.csv", newline="") as f:
            for n, row in enumerate(csv.DictReader(f)):
                if any(name in row["source"] and n % int(k) for name, k in thin.items()):
                    continue
                wide = int(row["width"]) / int(row["height"]) > WIDE_ASPECT
                for copy in range(args.repeat_wide if wide else 1):
                    new_id = f"{prefix}{row['id']}" + (f"_r{copy}" if copy else "")
                    for sub in SUBDIRS:
                        (src,) = (folder / sub).glob(f"{row['id']}.*")
                        link(src, train / sub / f"{new_id}{src.suffix}")
                    rows.append({"id": new_id, **{k: row[k] for k in ("kind", "source", "index")}})
    with open(train / "sources.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"{train}: {len(rows)} frames ({len({r['source'] + r['index'] for r in rows})} distinct)")


if __name__ == "__main__":
    main()
