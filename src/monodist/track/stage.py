"""The tracking stage of the detect pipeline: one tracker per video or image sequence."""

from __future__ import annotations

from dataclasses import dataclass, field

from monodist.detections import Detections
from monodist.track.tracker import Tracker, TrackerConfig
from monodist.track.warning import WarningConfig, assess


@dataclass(frozen=True)
class TrackingOptions:
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    warning: WarningConfig = field(default_factory=WarningConfig)


class TrackingStage:
    """Tracks one source: `stage(detections, time_s)` adds the track and warning fields."""

    def __init__(self, options: TrackingOptions, fps: float) -> None:
        self.tracker = Tracker(options.tracker, fps=fps)
        self.warning = options.warning

    def __call__(self, detections: Detections, time_s: float) -> Detections:
        return assess(self.tracker.step(detections, time_s), self.warning)
