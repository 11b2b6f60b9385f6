"""Train the default detector: the recipe of models/README.md in one command, resumable.

Trains cbam-yolov7-tiny on the pseudo-labelled pool that `benchmarks/detector_data.py` built
(OUT/train) and picks the checkpoint by vehicle AP on the by-drive validation frames
(OUT/val/object): mosaic, HSV, flips, scale/translate jitter and copy-paste of vehicle crops at
KITTI's real vehicle positions (OUT/paste_positions.txt); each batch at the size `detect` runs
its frames at (736x224 for KITTI, 672x384 for 16:9, ...). A session that stops mid-run goes on
with `--resume`.

Usage: python benchmarks/train_default.py --data /work/cache/detector --out /work/runs/default
           [--init models/default.pt] [--epochs 10] [--lr0 0.01] [--no-mosaic] [--zoom P]
           [--occlude P]
           [--seed N] [--resume]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from monodist.train.trainer import FREEZABLE, TrainConfig, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="detector_data.py's --out")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--init", type=Path, default=None, help="checkpoint to start from")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--lr0", type=float, default=0.01, help="peak learning rate")
    parser.add_argument("--warmup-epochs", type=float, default=1.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0, help="loader order and augmentation draws")
    parser.add_argument(
        "--imgsz", type=int, default=640,
        help="input size as `detect --imgsz` takes it (640: KITTI at 736x224, 16:9 at 672x384)",
    )  # fmt: skip
    parser.add_argument("--resume", action="store_true")
    parser.add_argument(
        "--no-mosaic", action="store_true",
        help="whole frames only: a closing stage at the validation's frame layout",
    )  # fmt: skip
    parser.add_argument(
        "--zoom", type=float, default=0.0,
        help="probability of a near-vehicle close-up instead of a mosaic (augment.zoom_placement)",
    )  # fmt: skip
    parser.add_argument(
        "--occlude", type=float, default=0.0,
        help="probability of a vehicle crop pasted in front of a vehicle (augment.occluding_box)",
    )  # fmt: skip
    parser.add_argument(
        "--freeze", action="append", default=[], choices=FREEZABLE,
        help="keep this part of the --init model as it is (repeatable)",
    )  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = TrainConfig(
        data=args.data / "train",
        val_data=args.data / "val/object",
        paste_positions=args.data / "paste_positions.txt",
        out=args.out,
        arch="cbam-yolov7-tiny",
        epochs=args.epochs,
        batch=8,
        imgsz=args.imgsz,
        init=args.init,
        resume=args.resume,
        mosaic=not args.no_mosaic,
        zoom=args.zoom,
        occlude=args.occlude,
        seed=args.seed,
        workers=1,
        lr0=args.lr0,
        warmup_epochs=args.warmup_epochs,
        freeze=tuple(args.freeze),
    )
    train(config, progress=False)


if __name__ == "__main__":
    main()
