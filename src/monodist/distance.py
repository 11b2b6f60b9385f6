"""Distance of each detected box from the camera: the paper's pinhole rule, as a replaceable method.

A distance method is a pure function `(detections, intrinsics, (frame_w, frame_h)) -> detections`
that fills `distance_m`, `depth_m`, `lateral_m`, the calibrated 90 % interval (`depth_lo_m`,
`depth_hi_m`, and `depth_std_m` derived from it), `truncated` and `method`, with the intrinsics
already scaled to the frame. `get_method(name)` picks one by name; "pinhole" is the
paper's (Z = fy * H / h with a per-class real height H); "ground", "learned" and "fused" are in
monodist.depth (docs/distance-methods.md).

Camera axes are OpenCV's: X right, Y down, Z forward (depth). See docs/distance.md for the priors,
the uncertainty model and the baseline figures on KITTI ground-truth boxes.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from monodist.detections import Detections
from monodist.errors import MonodistError

if TYPE_CHECKING:
    from pathlib import Path

    from monodist.camera import Intrinsics

DistanceMethod = Callable[[Detections, "Intrinsics", tuple[int, int]], Detections]


@dataclass(frozen=True)
class HeightPrior:
    """Real height of a class: mean and std (metres) over `n` labelled objects."""

    mean_m: float
    std_m: float
    n: int

    @property
    def rel_std(self) -> float:
        return self.std_m / self.mean_m


# 3D height h of every labelled object of the KITTI object labels at hand (3,755 frames of
# labels_only/label_2), population std; computed by benchmarks/class_heights.py, table in
# docs/distance.md. KITTI labels: Geiger et al., CVPR 2012, CC BY-NC-SA 3.0.
KITTI_HEIGHTS: dict[str, HeightPrior] = {
    "Car": HeightPrior(1.527, 0.138, 14417),
    "Van": HeightPrior(2.221, 0.335, 1503),
    "Truck": HeightPrior(3.228, 0.437, 540),
    "Pedestrian": HeightPrior(1.761, 0.111, 2236),
    "Person_sitting": HeightPrior(1.274, 0.108, 126),
    "Cyclist": HeightPrior(1.738, 0.092, 758),
    "Tram": HeightPrior(3.531, 0.176, 258),
    "Misc": HeightPrior(1.887, 0.824, 509),
}

# Detector class names (lower-cased) -> KITTI class. COCO has no van / cyclist / tram; "bus" takes
# the Truck prior (KITTI labels buses as Truck or Misc); "bicycle" and "motorcycle" take the
# Cyclist prior, which includes the rider (a COCO bicycle box without its rider is lower).
ALIASES: dict[str, str] = {
    "car": "Car",
    "van": "Van",
    "truck": "Truck",
    "bus": "Truck",
    "pedestrian": "Pedestrian",
    "person": "Pedestrian",
    "person_sitting": "Person_sitting",
    "cyclist": "Cyclist",
    "bicycle": "Cyclist",
    "motorcycle": "Cyclist",
    "motorbike": "Cyclist",
    "tram": "Tram",
    "misc": "Misc",
}

# A box whose edge lies within this many pixels of the frame border is marked truncated: its height
# may be cut, so the pinhole depth is too large.
BORDER_MARGIN_PX = 2.0
# Extra relative depth std of a border-truncated box, added in quadrature to the prior's relative
# std. On KITTI ground-truth Car boxes (docs/distance.md) whole boxes err by 0.09 (std of the
# relative error, matching the Car prior's 0.09) and border-truncated ones by abs_rel 0.43 (68th
# percentile 0.25, heavy tail): 0.4 puts their reported std near that abs_rel.
TRUNCATED_REL_STD = 0.4


def kitti_class(name: str) -> str | None:
    """The KITTI class of a detector class name (case-insensitive, COCO aliases mapped), or None."""
    return ALIASES.get(name.strip().lower().replace(" ", "_"))


def height_prior(name: str) -> HeightPrior | None:
    """The height prior of a detector class name (case-insensitive, aliases mapped), or None."""
    kitti = kitti_class(name)
    return None if kitti is None else KITTI_HEIGHTS[kitti]


def border_truncated(xyxy: np.ndarray, frame_wh: tuple[int, int]) -> np.ndarray:
    """(N,) bool: the box comes within the margin of the frame border.

    Measured from 0 and W - 1, so both box conventions count: detector boxes reach W (pixel
    edges), KITTI labels W - 1 (pixel centres).
    """
    w, h = frame_wh
    m = BORDER_MARGIN_PX
    x1, y1, x2, y2 = xyxy.T
    return (x1 <= m) | (y1 <= m) | (x2 >= w - 1 - m) | (y2 >= h - 1 - m)


def _class_priors(dets: Detections) -> tuple[np.ndarray, np.ndarray]:
    """Per-box prior mean height and relative std, NaN for classes without a prior."""
    table = np.full((len(dets.names), 2), np.nan, np.float32)
    for i, name in enumerate(dets.names):
        prior = height_prior(name)
        if prior is not None:
            table[i] = (prior.mean_m, prior.rel_std)
    per_box = table[dets.class_id]  # (N, 2)
    return per_box[:, 0], per_box[:, 1]


def pinhole(dets: Detections, intrinsics: Intrinsics, frame_wh: tuple[int, int]) -> Detections:
    """The paper's rule: depth Z = fy * H / h from the box height h (px) and class height H (m).

    The box's bottom centre (u, v_bottom) is back-projected at that depth for the lateral offset
    X = (u - cx) Z / fx and the vertical offset Y = (v_bottom - cy) Z / fy; the distance is
    |(X, Y, Z)|. The std of log depth is sqrt(rel_std(H)^2 + TRUNCATED_REL_STD^2 if truncated),
    since Z is proportional to H and a border-cut box underestimates h; the shipped interval
    calibration turns it into the 90 % interval. Classes without a prior get NaN.
    """
    # monodist.depth.result imports this module: import it when the method first runs
    from monodist.depth.interval import shipped
    from monodist.depth.result import with_depth

    truncated = dets.truncated | border_truncated(dets.xyxy, frame_wh)
    mean_h, rel_std = _class_priors(dets)
    box_h = dets.height
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(box_h > 0, intrinsics.fy * mean_h / box_h, np.nan)
    log_std = np.sqrt(rel_std**2 + np.where(truncated, TRUNCATED_REL_STD**2, 0.0))
    return with_depth(dets, intrinsics, frame_wh, z, log_std, "pinhole", shipped("pinhole"))


# name -> "module:function". The methods beyond the baseline live in monodist.depth, which
# imports this module, so they are imported when first asked for (also keeps start-up cheap).
_METHODS: dict[str, str] = {
    "pinhole": "monodist.distance:pinhole",
    "ground": "monodist.depth.ground:ground",
    "learned": "monodist.depth.learned:learned",
    "fused": "monodist.depth.fused:fused",
}


def available_methods() -> tuple[str, ...]:
    return tuple(_METHODS)


def get_method(
    name: str, camera_height_m: float | None = None, model_path: Path | None = None
) -> DistanceMethod:
    """The distance method called `name`; MonodistError listing the known ones otherwise.

    `camera_height_m` (the camera above the road) reaches the methods that use it, ground and
    fused; None keeps KITTI's 1.65 m. `model_path`, a regressor written by `monodist
    train-distance`, replaces the shipped one in learned and fused; it is opened and checked
    here, so a bad file fails before any frame is read. pinhole and learned do not depend on the
    camera height (learned was trained at KITTI's: see docs/distance-methods.md for what another
    height does).
    """
    if name not in _METHODS:
        known = ", ".join(_METHODS)
        raise MonodistError(f"unknown distance method {name!r}; known: {known}")
    if camera_height_m is not None and not (np.isfinite(camera_height_m) and camera_height_m > 0):
        raise MonodistError(f"camera height must be a positive number of metres: {camera_height_m}")
    module_name, _, function = _METHODS[name].partition(":")
    module = importlib.import_module(module_name)
    if (camera_height_m is not None or model_path is not None) and hasattr(module, "configured"):
        return module.configured(camera_height_m, model_path)
    return getattr(module, function)
