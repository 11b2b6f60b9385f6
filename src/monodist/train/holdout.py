"""The default detector's validation split: whole KITTI raw drives that no training input touches.

Frames of one raw drive are near-copies of each other (the car moves a few metres between them),
so a validation frame is honest only when nothing from its drive was trained on: not its labels,
not a pseudo-labelled frame of the drive (the tracking sequence 0002 images are drive 0011, the
`unlabelled_more/kitti_raw_*` stills are drive 0052), and not a crop pasted from it. This module
holds that decision in one place, read by the data builder, the trainer's validation and the
benchmark that prints the validation table.

KITTI's `frame_to_drive.csv` (object frame id -> raw date, drive, frame) gives each labelled
object frame's drive; a path outside the object layout is checked by its name (the tracking
sequence and the raw stills carry their drive in their folder name).
"""

from __future__ import annotations

import csv
from collections.abc import Iterable
from pathlib import Path

from monodist.errors import MonodistError

# Five drives, 42 labelled object frames (32 of drive 0011, which is tracking sequence 0002 too).
VAL_DRIVES: frozenset[str] = frozenset({
    "2011_09_26_drive_0011_sync",
    "2011_09_26_drive_0052_sync",
    "2011_09_26_drive_0056_sync",
    "2011_09_26_drive_0101_sync",
    "2011_09_26_drive_0106_sync",
})  # fmt: skip
# Validation drives whose frames the first shipped default trained on (5 of the 13 frames of
# object/training: 000001, 000004, 000007, 000009, 000011). Every model since descends from its
# weights, so these drives' figures are not clean for them; the others' are (models/README.md).
ANCESTOR_DRIVES: frozenset[str] = frozenset({
    "2011_09_26_drive_0056_sync",
    "2011_09_26_drive_0101_sync",
    "2011_09_26_drive_0106_sync",
})  # fmt: skip
# Folders and clips known to come from a validation drive, matched against a source path.
VAL_SOURCE_MARKERS: tuple[str, ...] = (
    "tracking/training/image_02/0002",  # raw drive 2011_09_26_drive_0011
    "kitti_raw_udacitySFND",  # raw drive 2011_09_26_drive_0052
)


def read_frame_drives(path: str | Path) -> dict[str, str]:
    """frame_to_drive.csv -> {object frame id: raw drive name}."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as file:
            return {row["frame_id"]: row["raw_drive"] for row in csv.DictReader(file)}
    except (OSError, KeyError) as error:
        raise MonodistError(f"cannot read frame-to-drive table ({error})", path=path) from None


def split_by_drive(
    frame_ids: Iterable[str], drives: dict[str, str], val_drives: frozenset[str] = VAL_DRIVES
) -> tuple[list[str], list[str]]:
    """(train ids, val ids): a frame goes to val when its drive is a validation drive.

    A frame of unknown drive cannot be proven disjoint from validation, so it is an error rather
    than silently landing on either side.
    """
    train, val = [], []
    for frame_id in sorted(frame_ids):
        if frame_id not in drives:
            raise MonodistError(f"object frame {frame_id} has no drive in frame_to_drive.csv")
        (val if drives[frame_id] in val_drives else train).append(frame_id)
    return train, val


def from_validation_drive(source: str | Path) -> bool:
    """True for a non-object source (clip, still folder, sequence) recorded on a val drive."""
    text = Path(source).as_posix()
    return any(marker in text for marker in VAL_SOURCE_MARKERS)
