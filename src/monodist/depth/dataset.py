"""KITTI ground-truth boxes as flat arrays, for training and benchmarking distance methods.

Reads the two KITTI label layouts at hand: object (`label_2/<frame>.txt` + `calib/<frame>.txt`)
and tracking (`label_02/<seq>.txt` + `calib/<seq>.txt`, one line per object per frame). Every box
keeps the recording drive it came from, so that held-out parts are whole drives: neighbouring
frames of one drive show the same cars from almost the same place, and a split by object or by
frame would leak them into both sides.

The image size is not in KITTI label files, and border-cut flags need it. KITTI uses one camera
calibration (P2) per recording date and one image size per date, so the size is looked up from
P2's focal length (`KITTI_FRAME_SIZES`, read from the KITTI images and labels at hand); an
unknown calibration falls back to (2 cx, 2 cy) rounded, stated in the docs as a guess.

KITTI labels: Geiger, Lenz, Urtasun, CVPR 2012, CC BY-NC-SA 3.0.
"""

from __future__ import annotations

import csv
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from monodist.depth.features import class_index
from monodist.errors import MonodistError
from monodist.kitti import kitti_frame_size

# KITTI tracking training sequence -> raw recording drive, found by matching the 3D boxes of
# tracking frames to those of object frames (whose drives `frame_to_drive.csv` gives); every
# sequence matched one drive, with tracking frame k = raw frame k.
TRACKING_DRIVES: dict[str, str] = {
    "0000": "2011_09_26_drive_0005_sync",
    "0002": "2011_09_26_drive_0011_sync",
    "0003": "2011_09_26_drive_0013_sync",
    "0004": "2011_09_26_drive_0014_sync",
    "0005": "2011_09_26_drive_0015_sync",
    "0006": "2011_09_26_drive_0018_sync",
    "0007": "2011_09_26_drive_0022_sync",
    "0008": "2011_09_26_drive_0032_sync",
    "0009": "2011_09_26_drive_0036_sync",
}


@dataclass(frozen=True)
class Intrinsics4:
    """fx, fy, cx, cy as scalars or per-box arrays: what the feature code needs of a camera."""

    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray


@dataclass(frozen=True)
class LabelBoxes:
    """N labelled boxes (DontCare dropped), flat arrays of length N.

    xyxy (N, 4) frame pixels; cls (N,) CLASSES index; depth_m / lateral_m / bottom_m: camera Z,
    X and Y (down) of the 3D box's bottom centre; height_m / width_m / length_m: 3D size; yaw:
    rotation about the camera Y axis (KITTI ry); truncated (KITTI's 0..1) and occluded (0..3) as
    labelled; p2 (N, 3, 4) the projection matrix (labels are in the rectified reference
    camera's frame, P2 adds a few cm of baseline); fx, fy, cx, cy (N,) of P2; frame_w, frame_h
    (N,); drive and frame (N,) str.
    """

    xyxy: np.ndarray
    cls: np.ndarray
    depth_m: np.ndarray
    lateral_m: np.ndarray
    bottom_m: np.ndarray
    height_m: np.ndarray
    width_m: np.ndarray
    length_m: np.ndarray
    yaw: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    p2: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    frame_w: np.ndarray
    frame_h: np.ndarray
    drive: np.ndarray
    frame: np.ndarray

    def __len__(self) -> int:
        return len(self.cls)

    def __getitem__(self, index: np.ndarray | slice) -> LabelBoxes:
        return LabelBoxes(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @property
    def intrinsics(self) -> Intrinsics4:
        return Intrinsics4(self.fx, self.fy, self.cx, self.cy)

    @property
    def frame_wh(self) -> tuple[np.ndarray, np.ndarray]:
        return self.frame_w, self.frame_h

    @property
    def in_object_layout(self) -> np.ndarray:
        """(N,) bool: the box is a label of an object-layout frame (frame "object/<id>"), not
        one of a tracking sequence's frames, which repeat each car many times."""
        return np.char.startswith(self.frame.astype(str), "object/")

    @classmethod
    def concat(cls, parts: Iterable[LabelBoxes]) -> LabelBoxes:
        parts = list(parts)
        return LabelBoxes(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        )


# Corners of a KITTI 3D box in its own frame (x along the length, z along the width, y down from
# the bottom face) and the 12 edges between them: used to project boxes that were moved.
_EDGES = np.array(
    [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
)
# Edges are clipped at this depth before projection: the 2D boxes of KITTI objects partly behind
# the camera match their labels best with a near plane of about 1 m.
_NEAR_PLANE_M = 1.0


def _corners(b: LabelBoxes) -> np.ndarray:
    """(N, 8, 3) camera-frame corners of the 3D boxes (KITTI convention, y down, yaw about y)."""
    half_l, half_w = b.length_m[:, None] / 2, b.width_m[:, None] / 2
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * half_l
    sz = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * half_w
    sy = np.array([0, 0, 0, 0, 1, 1, 1, 1]) * -b.height_m[:, None]
    c, s = np.cos(b.yaw)[:, None], np.sin(b.yaw)[:, None]
    x = c * sx + s * sz + b.lateral_m[:, None]
    z = -s * sx + c * sz + b.depth_m[:, None]
    y = sy + b.bottom_m[:, None]
    return np.stack([x, y, z], axis=-1)


def project_boxes(b: LabelBoxes) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) image boxes of the 3D boxes of `b` through its P2 (unclipped) and (N,) validity.

    Edges are clipped at the near plane first, so boxes reaching behind the camera project the
    way KITTI labels them; a box wholly behind the near plane is invalid.
    """
    corners = _corners(b)  # (N, 8, 3)
    pa, pb = corners[:, _EDGES[:, 0]], corners[:, _EDGES[:, 1]]  # (N, 12, 3) edge end points
    za, zb = pa[..., 2:], pb[..., 2:]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip((_NEAR_PLANE_M - za) / (zb - za), 0.0, 1.0)  # move a towards b if a is near
        s = np.clip((_NEAR_PLANE_M - zb) / (za - zb), 0.0, 1.0)
    a2 = np.where(za < _NEAR_PLANE_M, pa + (pb - pa) * np.nan_to_num(t), pa)
    b2 = np.where(zb < _NEAR_PLANE_M, pb + (pa - pb) * np.nan_to_num(s), pb)
    keep = ~((za < _NEAR_PLANE_M) & (zb < _NEAR_PLANE_M))[..., 0]  # (N, 12) edge visible
    pts = np.concatenate([a2, b2], axis=1)  # (N, 24, 3)
    keep = np.concatenate([keep, keep], axis=1)
    hom = np.concatenate([pts, np.ones_like(pts[..., :1])], axis=-1)
    uvw = np.einsum("nij,nkj->nki", b.p2, hom)  # (N, 24, 3)
    w = np.maximum(uvw[..., 2], 1e-6)
    u, v = uvw[..., 0] / w, uvw[..., 1] / w
    big = 1e9
    xyxy = np.stack(
        [
            np.where(keep, u, big).min(1),
            np.where(keep, v, big).min(1),
            np.where(keep, u, -big).max(1),
            np.where(keep, v, -big).max(1),
        ],
        axis=1,
    )
    return xyxy, keep.any(1)


def replace_boxes(b: LabelBoxes, **changes: np.ndarray) -> LabelBoxes:
    """A copy of `b` with some fields replaced (e.g. moved 3D boxes before `project_boxes`)."""
    return LabelBoxes(**({f.name: getattr(b, f.name) for f in fields(b)} | changes))


def read_p2(path: Path) -> np.ndarray:
    """(3, 4) P2 matrix of a KITTI object or tracking calib file (`P2:` or `P2` key)."""
    for line in path.read_text().splitlines():
        key, *values = line.split() or [""]
        if key.rstrip(":") == "P2" and len(values) == 12:
            return np.array([float(v) for v in values]).reshape(3, 4)
    raise MonodistError("no P2 line with 12 numbers", path=path)


def _boxes(rows: list[list[str]], calib: Path, drive: str, frames: list[str]) -> LabelBoxes:
    """LabelBoxes of label rows in object-label column order (type first), one calib file."""
    p2 = read_p2(calib)
    fx, fy, cx, cy = p2[0, 0], p2[1, 1], p2[0, 2], p2[1, 2]
    w, h = kitti_frame_size(fx, cx, cy)
    keep = [i for i, r in enumerate(rows) if r[0] != "DontCare"]
    rows = [rows[i] for i in keep]
    n = len(rows)
    num = np.array([[float(v) for v in r[1:15]] for r in rows], np.float64).reshape(n, 14)
    return LabelBoxes(
        xyxy=num[:, 3:7],
        cls=np.array([class_index(r[0]) for r in rows], np.int64),
        depth_m=num[:, 12],
        lateral_m=num[:, 10],
        bottom_m=num[:, 11],
        height_m=num[:, 7],
        width_m=num[:, 8],
        length_m=num[:, 9],
        yaw=num[:, 13],
        truncated=num[:, 0],
        occluded=num[:, 1].astype(np.int64),
        p2=np.broadcast_to(p2, (n, 3, 4)).copy(),
        fx=np.full(n, fx),
        fy=np.full(n, fy),
        cx=np.full(n, cx),
        cy=np.full(n, cy),
        frame_w=np.full(n, float(w)),
        frame_h=np.full(n, float(h)),
        drive=np.full(n, drive, dtype=object),
        frame=np.array([frames[i] for i in keep], dtype=object),
    )


def _frame_drives(data_dir: Path) -> dict[str, str]:
    """frame id -> raw drive from a `frame_to_drive.csv` in data_dir or one of its two parents."""
    for folder in (data_dir, data_dir.parent, data_dir.parent.parent):
        path = folder / "frame_to_drive.csv"
        if path.is_file():
            with path.open(newline="") as f:
                return {row["frame_id"]: row["raw_drive"] for row in csv.DictReader(f)}
    return {}


def _read_rows(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines() if line.strip()]


def _object_boxes(data_dir: Path) -> Iterator[LabelBoxes]:
    drives = _frame_drives(data_dir)
    for label in sorted((data_dir / "label_2").glob("*.txt")):
        frame = label.stem
        rows = _read_rows(label)
        # Without a drive table every frame is its own group (documented: splits then leak).
        drive = drives.get(frame, f"object/{frame}")
        yield _boxes(rows, data_dir / "calib" / label.name, drive, [f"object/{frame}"] * len(rows))


def _tracking_boxes(data_dir: Path) -> Iterator[LabelBoxes]:
    for label in sorted((data_dir / "label_02").glob("*.txt")):
        seq = label.stem
        rows = _read_rows(label)
        # Tracking columns: frame track_id type ...; drop the first two to get object order.
        frames = [f"tracking/{seq}/{int(r[0]):06d}" for r in rows]
        drive = TRACKING_DRIVES.get(seq, f"tracking/{seq}")
        yield _boxes([r[2:] for r in rows], data_dir / "calib" / label.name, drive, frames)


def load_kitti_boxes(data_dir: Path) -> LabelBoxes:
    """Every labelled box under a KITTI object (label_2) or tracking (label_02) folder."""
    data_dir = Path(data_dir)
    if (data_dir / "label_2").is_dir():
        parts = list(_object_boxes(data_dir))
    elif (data_dir / "label_02").is_dir():
        parts = list(_tracking_boxes(data_dir))
    else:
        raise MonodistError("no label_2/ or label_02/ folder (KITTI object or tracking)", data_dir)
    if not (data_dir / "calib").is_dir():
        raise MonodistError("no calib/ folder next to the labels", path=data_dir)
    if not parts:
        raise MonodistError("no label files", path=data_dir)
    return LabelBoxes.concat(parts)


def drive_hash(drives: np.ndarray, seed: int = 0) -> np.ndarray:
    """(N,) stable uniform numbers in [0, 1), one per drive name (crc32 of "seed:drive"), so a
    drive lands on the same side of a split whichever folders are loaded."""
    unique, inverse = np.unique(np.asarray(drives, dtype=str), return_inverse=True)
    u = np.array([zlib.crc32(f"{seed}:{d}".encode()) / 2**32 for d in unique])
    return u[inverse.reshape(-1)] if len(unique) else np.zeros(0)


def is_holdout(drives: np.ndarray, fraction: float = 0.2, seed: int = 0) -> np.ndarray:
    """(N,) bool: the box's drive is in the held-out part (drive_hash < fraction)."""
    return drive_hash(drives, seed) < fraction


def drive_folds(drives: np.ndarray, n_folds: int = 5, seed: int = 0) -> np.ndarray:
    """(N,) int fold index 0..n_folds-1 by drive; fold 0 of 5 is `is_holdout(drives, 0.2, seed)`."""
    return np.minimum((drive_hash(drives, seed) * n_folds).astype(np.int64), n_folds - 1)
