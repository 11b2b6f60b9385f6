"""The ground method: depth from where a box meets a flat road, seen from a known camera height.

A point on flat ground at depth Z, a camera at height H_cam above it with its optical axis
parallel to the road, projects to row v = v_h + fy * H_cam / Z, with the horizon row v_h = cy
for a level camera. So the box's bottom edge gives Z = fy * H_cam / (v_bottom - v_h).

It needs no class prior and holds up where object heights vary, but it is the depth of the
nearest ground contact (a car's near bumper, about half its length in front of its centre), and
it degrades fast towards the horizon: one pixel of error on a 10 px gap is 10 % of depth. The
uncertainty propagates a pixel error and a pitch error (camera pitch, road slope) through
dZ = Z * dv / (v_bottom - v_h), plus the camera-height error; at or above the horizon there is
no answer (NaN depth, infinite std) and a box cut by the frame's bottom edge has no visible
ground contact (its depth is only the bound at the bottom row; std infinite).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from monodist.depth.features import border_cuts
from monodist.depth.interval import shipped
from monodist.depth.result import with_depth
from monodist.detections import Detections

if TYPE_CHECKING:
    from pathlib import Path

    from monodist.camera import Intrinsics

# KITTI's colour cameras sit 1.65 m above the road (Geiger et al., IJRR 2013, sensor setup).
KITTI_CAMERA_HEIGHT_M = 1.65


@dataclass(frozen=True)
class GroundDistance:
    """DistanceMethod for flat-ground geometry; the fields are the camera and its error model.

    camera_height_m: camera above the road. pitch_rad: camera pitch, positive looking down
    (moves the horizon up to cy - fy tan(pitch)). pixel_sigma: error of the bottom row (px).
    pitch_sigma_rad: unknown pitch plus road slope, as an angle (0.01 rad = 0.57 deg is the
    spread seen on KITTI labels). height_sigma_m: camera-height error (load, suspension).
    """

    camera_height_m: float = KITTI_CAMERA_HEIGHT_M
    pitch_rad: float = 0.0
    pixel_sigma: float = 1.5
    pitch_sigma_rad: float = 0.01
    height_sigma_m: float = 0.1
    name: str = "ground"

    def horizon_row(self, intrinsics: Intrinsics) -> float | np.ndarray:
        """Image row of the horizon (per box when the intrinsics hold per-box arrays)."""
        return intrinsics.cy - intrinsics.fy * np.tan(self.pitch_rad)

    def depth(self, v_bottom: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """(Z, std of log Z) of ground points on rows `v_bottom`; NaN and inf at/above horizon.

        The log-depth std is the relative std of Z to first order: sqrt((sigma_v / gap)^2 +
        (sigma_H / H)^2), sigma_v combining the pixel and the pitch error (fy * sigma_pitch px).
        """
        gap = np.asarray(v_bottom, dtype=np.float64) - self.horizon_row(intrinsics)
        sigma_v = np.hypot(self.pixel_sigma, intrinsics.fy * self.pitch_sigma_rad)
        below = gap > 0
        safe = np.where(below, gap, 1.0)
        z = np.where(below, intrinsics.fy * self.camera_height_m / safe, np.nan)
        rel = np.hypot(sigma_v / safe, self.height_sigma_m / self.camera_height_m)
        return z, np.where(below, rel, np.inf)

    def __call__(
        self, dets: Detections, intrinsics: Intrinsics, frame_wh: tuple[int, int]
    ) -> Detections:
        z, log_std = self.depth(dets.xyxy[:, 3], intrinsics)
        cut_bottom = border_cuts(dets.xyxy, frame_wh)[:, 3]
        log_std = np.where(cut_bottom, np.inf, log_std)
        return with_depth(dets, intrinsics, frame_wh, z, log_std, self.name, shipped("ground"))


def ground(dets: Detections, intrinsics: Intrinsics, frame_wh: tuple[int, int]) -> Detections:
    """GroundDistance with KITTI defaults (camera 1.65 m above a flat road, level)."""
    return GroundDistance()(dets, intrinsics, frame_wh)


def configured(camera_height_m: float | None, model_path: Path | None) -> GroundDistance:
    """The ground method for a camera `camera_height_m` above the road (None: KITTI's); it uses
    no regressor, so `model_path` is not its concern."""
    if camera_height_m is None:
        return GroundDistance()
    return GroundDistance(camera_height_m=camera_height_m)
