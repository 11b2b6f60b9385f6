"""Box-geometry features for the learned distance regressor, normalised by the intrinsics.

Every feature is a ratio of pixels to focal lengths (or a flag), so the same model serves any
camera and any frame size whose intrinsics are known: a box of h pixels under focal length fy is
described by fy / h, whatever the resolution. The layout is versioned (`FEATURE_VERSION`) and the
version plus the class list travel in the ONNX metadata, so a model and the code computing its
inputs cannot silently disagree.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from monodist.distance import kitti_class

if TYPE_CHECKING:
    from monodist.camera import Intrinsics

FEATURE_VERSION = 1

# The KITTI object classes, in the order of the one-hot block. Detector names map onto them through
# `monodist.distance.ALIASES` (case-insensitive, COCO names included); anything else is "Misc".
CLASSES: tuple[str, ...] = (
    "Car",
    "Van",
    "Truck",
    "Pedestrian",
    "Person_sitting",
    "Cyclist",
    "Tram",
    "Misc",
)

# A box edge within this many pixels of the frame border counts as cut by the border. Object labels
# clip at W-1 / H-1 and tracking labels at W / H, so two pixels catches both.
BORDER_MARGIN_PX = 2.0

GEOMETRY_NAMES: tuple[str, ...] = (
    "log_fy_over_h",  # log(fy / h): log of depth over real height for an uncut box
    "log_fx_over_w",  # log(fx / w)
    "bottom_rel",  # (v_bottom - cy) / fy: ground-contact ray angle, ~ cam_height / Z
    "top_rel",  # (v_top - cy) / fy
    "centre_rel",  # (u_centre - cx) / fx: lateral ray angle
    "left_rel",  # (u_left - cx) / fx
    "right_rel",  # (u_right - cx) / fx
    "log_aspect",  # log(w / h): orientation and cut-off hints
    "cut_left",  # 1 if the box touches the left border, else 0
    "cut_top",
    "cut_right",
    "cut_bottom",
)
FEATURE_NAMES: tuple[str, ...] = GEOMETRY_NAMES + tuple(f"is_{c.lower()}" for c in CLASSES)
N_FEATURES = len(FEATURE_NAMES)


def class_index(name: str) -> int:
    """Index into CLASSES of a detector or KITTI class name; unknown names are "Misc"."""
    kitti = kitti_class(name) or "Misc"
    return CLASSES.index(kitti) if kitti in CLASSES else CLASSES.index("Misc")


def class_indices(names: Sequence[str], class_id: np.ndarray) -> np.ndarray:
    """(N,) CLASSES indices for detections with `class_id` into `names`."""
    table = np.array([class_index(n) for n in names], dtype=np.int64)
    return table[np.asarray(class_id, dtype=np.int64)] if len(table) else np.zeros(0, np.int64)


def border_cuts(xyxy: np.ndarray, frame_wh: tuple[float, float]) -> np.ndarray:
    """(N, 4) bool: the box's left, top, right, bottom edge lies on the frame border."""
    w, h = frame_wh
    m = BORDER_MARGIN_PX
    x1, y1, x2, y2 = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4).T
    return np.stack([x1 <= m, y1 <= m, x2 >= w - 1 - m, y2 >= h - 1 - m], axis=1)


def box_features(
    xyxy: np.ndarray,
    cls: np.ndarray,
    intrinsics: Intrinsics,
    frame_wh: tuple[float, float],
    cuts: np.ndarray | None = None,
) -> np.ndarray:
    """(N, N_FEATURES) float32 features of boxes `xyxy` (frame pixels) of CLASSES indices `cls`.

    `cuts` (N, 4) overrides the border flags (training clips boxes to a virtual border and knows
    which edges it cut); by default they come from `border_cuts(xyxy, frame_wh)`.
    """
    xyxy = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    x1, y1, x2, y2 = xyxy.T
    # One pixel is the smallest meaningful extent; it keeps the logs finite for degenerate boxes.
    w = np.maximum(x2 - x1, 1.0)
    h = np.maximum(y2 - y1, 1.0)
    if cuts is None:
        cuts = border_cuts(xyxy, frame_wh)
    geometry = np.stack(
        [
            np.log(fy / h),
            np.log(fx / w),
            (y2 - cy) / fy,
            (y1 - cy) / fy,
            (0.5 * (x1 + x2) - cx) / fx,
            (x1 - cx) / fx,
            (x2 - cx) / fx,
            np.log(w / h),
        ],
        axis=1,
    )
    onehot = np.eye(len(CLASSES))[np.asarray(cls, dtype=np.int64).reshape(-1)]
    return np.concatenate([geometry, np.asarray(cuts, np.float64), onehot], axis=1).astype(
        np.float32
    )
