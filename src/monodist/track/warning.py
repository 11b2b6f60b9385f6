"""Forward-collision warning: which tracked vehicle is in the ego path, and how urgent it is.

A vehicle is in the ego path when its lateral offset from the camera axis (the box's bottom
centre, back-projected at its depth) is within `lane_half_width_m` (1.8 m: half a 3.6 m
motorway lane, about where a car ahead still overlaps the ego car's width).

Levels, for in-path vehicles (cars, vans, trucks, buses) with a track:
- `danger`: TTC <= `ttc_danger_s` (2.0 s);
- `caution`: TTC <= `ttc_caution_s` (4.0 s), or nearer than `min_distance_m` (5 m) while not
  moving away (closing speed >= 0: tailgating, or creeping up in a jam);
- `none` otherwise.

Each level is judged on the conservative side of the tracker's 90 % intervals (the soonest
TTC, the nearest depth), so an uncertain estimate warns earlier rather than later; a warning
that the point estimates alone would not raise is flagged `warning_uncertain`.

Why these numbers: NHTSA's FCW test procedure expects a warning at a TTC of 2.0-2.4 s (the
driver needs about 1.5 s to react and brake); Euro NCAP's AEB tests put autonomous braking
at 1-1.5 s and earlier warnings around 2-3 s. 4 s is an early "watch out" a driver can still
ignore; 2 s is the last moment an alert driver comfortably avoids a crash. Both are options.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from monodist.detections import Detections

LEVELS = ("none", "caution", "danger")
_VEHICLES = frozenset({"car", "van", "truck", "bus", "tram"})


@dataclass(frozen=True)
class WarningConfig:
    lane_half_width_m: float = 1.8
    ttc_caution_s: float = 4.0
    ttc_danger_s: float = 2.0
    min_distance_m: float = 5.0

    def __post_init__(self) -> None:
        from monodist.errors import MonodistError

        if not 0 < self.ttc_danger_s <= self.ttc_caution_s:
            raise MonodistError(
                f"need 0 < --ttc-danger <= --ttc-caution, got {self.ttc_danger_s:g} and "
                f"{self.ttc_caution_s:g}"
            )
        if not self.lane_half_width_m > 0 or self.min_distance_m < 0:
            raise MonodistError("--lane-half-width must be > 0 and the minimum distance >= 0")


def _levels(
    in_path: np.ndarray, ttc: np.ndarray, depth: np.ndarray, closing: np.ndarray, c: WarningConfig
) -> np.ndarray:
    level = np.zeros(len(in_path), np.int64)
    with np.errstate(invalid="ignore"):
        caution = (ttc <= c.ttc_caution_s) | ((depth < c.min_distance_m) & (closing >= 0))
        level[in_path & caution] = 1
        level[in_path & (ttc <= c.ttc_danger_s)] = 2
    return level


def assess(dets: Detections, config: WarningConfig) -> Detections:
    """Detections with `in_path` (bool), `warning` (int index into LEVELS) and
    `warning_uncertain` (bool) in `data`.

    The level is taken on the conservative side of the tracker's intervals: the soonest TTC
    (`ttc_lo_s`) and the near end of the smoothed depth (`depth_smooth_lo_m`). Where the point
    values alone (`ttc_s`, `depth_smooth_m`) give a lower level, the warning is raised only
    because the estimate is uncertain, and `warning_uncertain` says so. Needs the tracker's
    fields; boxes without a track are never in a warning."""
    n = len(dets)
    names = np.array([name.lower() for name in dets.names], dtype=object)
    vehicle = np.isin(names[dets.class_id], list(_VEHICLES)) if n else np.zeros(0, bool)
    tracked = dets.data.get("track_id", np.full(n, -1)) >= 0
    lateral = dets.lateral_m if dets.lateral_m is not None else np.full(n, np.nan)
    with np.errstate(invalid="ignore"):
        in_path = vehicle & tracked & (np.abs(lateral) <= config.lane_half_width_m)
    nan = np.full(n, np.nan)
    ttc = dets.data.get("ttc_s", nan)
    depth = dets.data.get("depth_smooth_m", nan)
    closing = dets.data.get("closing_speed_mps", nan)
    point = _levels(in_path, ttc, depth, closing, config)
    level = _levels(
        in_path,
        np.fmin(dets.data.get("ttc_lo_s", ttc), ttc),
        np.fmin(dets.data.get("depth_smooth_lo_m", depth), depth),
        closing,
        config,
    )
    return dets.with_data(in_path=in_path, warning=level, warning_uncertain=level > point)
