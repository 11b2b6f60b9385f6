"""Turn per-box depths into filled distance fields, the same way for every method.

The box's bottom centre (u, v_bottom) is back-projected at depth Z: lateral X = (u - cx) Z / fx,
vertical Y = (v_bottom - cy) Z / fy, distance |(X, Y, Z)|, so methods differ only in how they
find Z and how sure they are of it (the std of log depth, which the method's interval
calibration, `monodist.depth.interval`, turns into a calibrated interval).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from monodist.depth.interval import IntervalCalibration, fields_for, person_boxes
from monodist.detections import Detections
from monodist.distance import border_truncated

if TYPE_CHECKING:
    from monodist.camera import Intrinsics


def with_depth(
    dets: Detections,
    intrinsics: Intrinsics,
    frame_wh: tuple[int, int],
    depth: np.ndarray,
    log_std: np.ndarray,
    method: str,
    calibration: IntervalCalibration,
) -> Detections:
    """A copy of `dets` with depth, lateral, distance, the interval, truncated and method filled.

    `log_std` (N,) is the method's std of log depth (inf: no idea, NaN: no answer); it is also
    kept in `data["depth_log_std"]` for methods that fuse cues, and the interval's quantiles at
    every stored level in `data["depth_quantiles"]` (N, K) for the reliability figures. Boxes
    from a detector carry `data["box_log_std"]`, which widens their interval
    (`monodist.depth.interval.BoxNoise`).
    """
    z = np.asarray(depth, dtype=np.float64)
    u = 0.5 * (dets.xyxy[:, 0] + dets.xyxy[:, 2])
    v = dets.xyxy[:, 3]
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    truncated = dets.truncated | border_truncated(dets.xyxy, frame_wh)
    person = person_boxes(dets.names, dets.class_id)
    sigma = np.asarray(log_std, np.float64)
    if "box_log_std" in dets.data:  # a detector's box: its own noise on top (BoxNoise)
        sigma = np.hypot(sigma, dets.data["box_log_std"])
    interval = fields_for(z, sigma, truncated, person, calibration)
    return dets.with_fields(
        distance_m=np.sqrt(x**2 + y**2 + z**2),
        depth_m=z,
        lateral_m=x,
        depth_lo_m=interval["depth_lo_m"],
        depth_hi_m=interval["depth_hi_m"],
        depth_std_m=interval["depth_std_m"],
        truncated=truncated,
        method=method,
    ).with_data(
        depth_log_std=np.asarray(log_std, np.float32),
        depth_quantiles=interval["quantiles"].astype(np.float32),
    )
