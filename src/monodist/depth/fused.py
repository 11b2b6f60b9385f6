"""The fused method: pinhole, ground and learned cues combined by inverse-variance weighting.

Each cue gives a log depth and the std of that log depth:
- pinhole: log(fy * H / h), std = the class height prior's relative std; off when the box's top
  or bottom is cut by the frame border (the height h is then only part of the object);
- ground: log(fy * H_cam / (v_bottom - v_h)), std from `GroundDistance`; off at or above the
  horizon and when the bottom is cut;
- learned: the regressor's log depth and predicted std.
Each cue's systematic offset (the pinhole prior's mean, the ground cue's near-bumper bias) is
removed and its std scaled by a calibration fitted on the training drives by
`monodist.train.distance_regressor` and stored in the model's metadata ("fusion"). The learned
cue already sees the box height and bottom row, so the cues are far from independent: the
calibration searches the std scales for the lowest training abs_rel, which can switch a cue off
(scale inf) and never does worse there than the learned cue alone. The fused std is the
inverse-variance std times a calibrated factor (the cues' correlation makes the naive one too
small).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from monodist.depth.features import CLASSES, border_cuts, class_indices
from monodist.depth.ground import GroundDistance
from monodist.depth.learned import LearnedDistance, default_learned, learned_from
from monodist.depth.result import with_depth
from monodist.detections import Detections
from monodist.distance import KITTI_HEIGHTS

if TYPE_CHECKING:
    from pathlib import Path

    from monodist.camera import Intrinsics

CUES = ("pinhole", "ground", "learned")


@dataclass(frozen=True)
class CueCalibration:
    """bias: median of log(cue) - log(Z) on training boxes (subtracted). sigma_scale: multiplies
    the cue's std (inf switches the cue off)."""

    bias: float = 0.0
    sigma_scale: float = 1.0


@dataclass(frozen=True)
class FusionCalibration:
    """Per-cue calibrations and the factor applied to the fused std."""

    cues: dict[str, CueCalibration] = field(
        default_factory=lambda: {name: CueCalibration() for name in CUES}
    )
    output_scale: float = 1.0

    def to_json(self) -> dict:
        """JSON-safe dict (inf as the string "inf")."""

        def num(x: float) -> float | str:
            return "inf" if math.isinf(x) else x

        cues = {
            k: {"bias": num(c.bias), "sigma_scale": num(c.sigma_scale)}
            for k, c in self.cues.items()
        }
        return {"cues": cues, "output_scale": num(self.output_scale)}

    @classmethod
    def from_json(cls, data: Mapping) -> FusionCalibration:
        cues = {
            name: CueCalibration(float(c.get("bias", 0.0)), float(c.get("sigma_scale", 1.0)))
            for name, c in data.get("cues", {}).items()
        }
        return cls(
            {**{n: CueCalibration() for n in CUES}, **cues}, float(data.get("output_scale", 1.0))
        )


def _height_table() -> np.ndarray:
    """(len(CLASSES), 2) prior mean height and relative std per CLASSES index."""
    return np.array([(KITTI_HEIGHTS[c].mean_m, KITTI_HEIGHTS[c].rel_std) for c in CLASSES])


def pinhole_cue(
    xyxy: np.ndarray, cls: np.ndarray, intrinsics: Intrinsics, cuts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(log Z, std) of Z = fy * H / h with the class height prior; std inf if top/bottom cut."""
    prior = _height_table()[np.asarray(cls, dtype=np.int64)]  # (N, 2)
    h = np.maximum(xyxy[:, 3] - xyxy[:, 1], 1.0)
    log_z = np.log(intrinsics.fy * prior[:, 0] / h)
    return log_z, np.where(cuts[:, 1] | cuts[:, 3], np.inf, prior[:, 1])


def ground_cue(
    xyxy: np.ndarray, intrinsics: Intrinsics, cuts: np.ndarray, ground: GroundDistance
) -> tuple[np.ndarray, np.ndarray]:
    """(log Z, std) of the flat-ground depth of the bottom edge; std inf where it has none."""
    z, std = ground.depth(xyxy[:, 3], intrinsics)
    std = np.where(cuts[:, 3], np.inf, std)
    return np.log(np.where(np.isfinite(std), z, 1.0)), std


def fuse_log(
    cues: Mapping[str, tuple[np.ndarray, np.ndarray]], calibration: FusionCalibration
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-variance mean of calibrated log depths; (log Z, std of log Z), each (N,).

    Cues with infinite (or NaN) std get zero weight; a box with no usable cue gets NaN, inf.
    """
    num, den = 0.0, 0.0
    for name, (log_z, std) in cues.items():
        cal = calibration.cues.get(name, CueCalibration())
        sigma = np.asarray(std, dtype=np.float64) * cal.sigma_scale
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(np.isfinite(sigma) & (sigma > 0), 1.0 / sigma**2, 0.0)
        num = num + w * np.where(w > 0, log_z - cal.bias, 0.0)
        den = den + w
    den = np.asarray(den, dtype=np.float64)
    ok = den > 0
    safe = np.where(ok, den, 1.0)
    log_z = np.where(ok, num / safe, np.nan)
    std = np.where(ok, calibration.output_scale / np.sqrt(safe), np.inf)
    return log_z, std


class FusedDistance:
    """DistanceMethod fusing pinhole, ground and learned cues (see the module docstring).

    learned: the regressor (its metadata carry the calibration unless `calibration` is given).
    ground: the flat-ground model (camera height, pitch, error model) for this camera.
    """

    name = "fused"

    def __init__(
        self,
        learned: LearnedDistance | None = None,
        ground: GroundDistance | None = None,
        calibration: FusionCalibration | None = None,
    ) -> None:
        self.learned = learned if learned is not None else LearnedDistance()
        self.ground = ground if ground is not None else GroundDistance()
        self._calibration = calibration

    @property
    def calibration(self) -> FusionCalibration:
        if self._calibration is None:
            self.learned._load()
            data = self.learned.metadata.get("fusion")
            self._calibration = FusionCalibration.from_json(data) if data else FusionCalibration()
        return self._calibration

    def cues(
        self,
        xyxy: np.ndarray,
        cls: np.ndarray,
        intrinsics: Intrinsics,
        frame_wh: tuple[int, int],
    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Each cue's raw (log Z, std of log Z) for boxes `xyxy` of CLASSES indices `cls`."""
        cuts = border_cuts(xyxy, frame_wh)
        return {
            "pinhole": pinhole_cue(xyxy, cls, intrinsics, cuts),
            "ground": ground_cue(xyxy, intrinsics, cuts, self.ground),
            "learned": self.learned.predict(xyxy, cls, intrinsics, frame_wh, cuts=cuts),
        }

    def __call__(
        self, dets: Detections, intrinsics: Intrinsics, frame_wh: tuple[int, int]
    ) -> Detections:
        cls = class_indices(dets.names, dets.class_id)
        cues = self.cues(dets.xyxy.astype(np.float64), cls, intrinsics, frame_wh)
        log_z, log_std = fuse_log(cues, self.calibration)
        intervals = self.learned.intervals(self.name)
        return with_depth(dets, intrinsics, frame_wh, np.exp(log_z), log_std, self.name, intervals)


@functools.cache
def default_fused() -> FusedDistance:
    """The FusedDistance with the shipped model and KITTI camera height, made on first use."""
    return FusedDistance()


def fused(dets: Detections, intrinsics: Intrinsics, frame_wh: tuple[int, int]) -> Detections:
    """DistanceMethod: `default_fused()(dets, intrinsics, frame_wh)`."""
    return default_fused()(dets, intrinsics, frame_wh)


def configured(camera_height_m: float | None, model_path: Path | None) -> FusedDistance:
    """The fusion with the regressor at `model_path` (None: the shipped one, whose metadata
    carry the calibration) and a flat-ground cue for a camera `camera_height_m` above the road
    (None: KITTI's 1.65 m)."""
    learned = default_learned() if model_path is None else learned_from(model_path)
    if camera_height_m is None:
        return FusedDistance(learned, GroundDistance())
    return FusedDistance(learned, GroundDistance(camera_height_m=camera_height_m))
