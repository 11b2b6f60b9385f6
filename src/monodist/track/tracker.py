"""ByteTrack-style multi-object tracking, with a depth filter and time-to-collision per track.

Per frame (Zhang et al., ByteTrack, ECCV 2022):

1. every track's box is predicted one frame ahead (BoxKalman);
2. high-score boxes (score >= high) are matched to confirmed and lost tracks by IoU of the
   predicted boxes, optimally (the largest total IoU over pairs above the gate,
   `monodist.track.assignment`);
3. the confirmed tracks left over are matched to the low-score boxes (low <= score < high):
   a car half hidden behind another scores low, and this keeps its track alive;
4. tentative tracks are matched to the high-score boxes left;
5. high-score boxes still left start tentative tracks; a tentative track is confirmed after
   `min_hits` consecutive hits (then it gets the next integer id, so ids count confirmed
   tracks), dropped at its first miss; a confirmed track is lost after a miss and removed after
   more than `max_misses` frames in a row without a box (it can still take a box after 30).

Boxes only match boxes of the same class group (vehicle, person, two-wheeler), so a pedestrian
walking past a car does not steal its track. Each matched box feeds the track's DepthKalman
with its distance estimate and the std of its calibrated interval (a border-cut box with a wide
interval moves the estimate little); the track's smoothed depth with its 90 % interval, closing
speed (positive when approaching) with its std, and TTC with its soonest plausible value
(`ttc_lo_s`: the interval's near end at the fastest closing speed within 90 %) go back onto
the box. TTC = depth / closing speed, only while closing
faster than `min_closing_mps`, with at least `min_depth_updates` measurements over at least
`min_span_s`, and when the closing speed's std is below `max_speed_rel_std` of its value: never
from a single frame, never negative.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from monodist.ap import box_iou
from monodist.depth.interval import Z90
from monodist.detections import Detections
from monodist.distance import kitti_class
from monodist.track.assignment import max_iou_matching
from monodist.track.kalman import MIN_DEPTH_M, BoxKalman, DepthKalman, xyah_to_xyxy

_log = logging.getLogger(__name__)

# Per-box fields the tracker adds to Detections.data (track_id first; NaN where not tracked).
# times closer than this are one time: k / fps sums carry float noise (0.7 - 0.2 < 0.5)
TIME_TOLERANCE_S = 1e-6
TRACK_FIELDS = (
    "track_id",
    "depth_smooth_m",
    "depth_smooth_lo_m",
    "depth_smooth_hi_m",
    "closing_speed_mps",
    "closing_speed_std_mps",
    "ttc_s",
    "ttc_lo_s",
)
_GROUP = {"Car": 0, "Van": 0, "Truck": 0, "Tram": 0, "Pedestrian": 1, "Person_sitting": 1}
_GROUP |= {"Cyclist": 2}


def class_groups(names: tuple[str, ...]) -> np.ndarray:
    """Group of each class name: 0 vehicle, 1 person, 2 two-wheeler, 3 + index otherwise."""
    return np.array(
        [_GROUP.get(kitti_class(name), 3 + i) for i, name in enumerate(names)], np.int64
    )


@dataclass(frozen=True)
class TrackerConfig:
    high: float = 0.5
    low: float = 0.1
    new_track: float = 0.5  # a box must score this to start a track
    match_iou: float = 0.2  # stage 2 (high boxes) gate
    low_match_iou: float = 0.5  # stage 3 (low boxes) gate: stricter, they are less certain
    tentative_iou: float = 0.3
    min_hits: int = 2
    max_misses: int = 30
    min_closing_mps: float = 0.5
    # TTC only from a settled filter: a young track's speed is mostly noise (a detector's depth
    # jumps by metres between frames), and a false "danger" is worse than a late one
    min_depth_updates: int = 5
    min_span_s: float = 0.5
    max_speed_rel_std: float = 0.3
    # m/s^2 of relative acceleration the depth filter expects: 0.5 smooths KITTI's per-frame
    # depths by 23 % (docs/tracking.md) but takes about 1.5 s to follow a hard brake
    accel_std: float = 0.5
    init_speed_std: float = 30.0  # m/s: an oncoming car closes at 20-30 m/s
    box_velocity_noise: float = 1 / 40  # see BoxKalman; 1/40 halved ID switches on KITTI


@dataclass
class Track:
    mean: np.ndarray  # (8,) BoxKalman state
    cov: np.ndarray  # (8, 8)
    group: int
    depth: DepthKalman
    hits: int = 1
    misses: int = 0
    track_id: int = -1  # -1 while tentative

    @property
    def confirmed(self) -> bool:
        return self.track_id >= 0


@dataclass
class Tracker:
    """Tracks one video or image sequence: call `step` once per frame, in time order."""

    config: TrackerConfig = field(default_factory=TrackerConfig)
    fps: float = 10.0  # the nominal rate, for frames whose time does not move forward
    tracks: list[Track] = field(default_factory=list)
    next_id: int = 1
    last_time: float = math.nan
    _warned_time: bool = False

    def __post_init__(self) -> None:
        self._kf = BoxKalman(self.config.box_velocity_noise)

    def _dt(self, time_s: float) -> float:
        """Seconds since the previous frame; 1 / fps where the time is missing or goes back."""
        nominal = 1.0 / self.fps
        if not math.isfinite(self.last_time):
            dt = nominal
            time_s = time_s if math.isfinite(time_s) else 0.0
        elif not math.isfinite(time_s) or time_s <= self.last_time:
            if not self._warned_time:
                _log.warning(
                    "frame times are missing or do not increase (%.3f s after %.3f s); "
                    "using 1 / %g s per frame", time_s, self.last_time, self.fps,
                )  # fmt: skip
                self._warned_time = True
            dt = nominal
            time_s = self.last_time + nominal
        else:
            dt = time_s - self.last_time
        self.last_time = time_s
        return dt

    def step(self, dets: Detections, time_s: float) -> Detections:
        """The frame's detections with the TRACK_FIELDS in `data`."""
        cfg = self.config
        dt = self._dt(time_s)
        time_s = self.last_time
        if self.tracks:
            mean, cov = self._kf.predict(
                np.stack([t.mean for t in self.tracks]), np.stack([t.cov for t in self.tracks])
            )
            for t, m, c in zip(self.tracks, mean, cov, strict=True):
                t.mean, t.cov = m, c
                t.depth.predict(dt)
        groups = class_groups(dets.names)[dets.class_id] if len(dets) else np.zeros(0, np.int64)
        score = dets.score
        high = np.flatnonzero(score >= cfg.high)
        low = np.flatnonzero((score >= cfg.low) & (score < cfg.high))
        owner: list[Track | None] = [None] * len(dets)  # the track each box went to

        def assign(pairs: np.ndarray) -> None:
            for k, d in pairs:
                owner[d] = self.tracks[k]

        active = [k for k, t in enumerate(self.tracks) if t.confirmed]
        pairs, active_left, high_left = self._match(active, high, dets, groups, cfg.match_iou)
        assign(pairs)
        still = [k for k in active_left if self.tracks[k].misses == 0]  # not lost last frame
        assign(self._match(still, low, dets, groups, cfg.low_match_iou)[0])
        tentative = [k for k, t in enumerate(self.tracks) if not t.confirmed]
        pairs, _, high_left = self._match(tentative, high_left, dets, groups, cfg.tentative_iou)
        assign(pairs)

        matched = [(d, t) for d, t in enumerate(owner) if t is not None]
        if matched:
            mean, cov = self._kf.update(
                np.stack([t.mean for _, t in matched]),
                np.stack([t.cov for _, t in matched]),
                dets.xyxy[[d for d, _ in matched]],
            )
            for (d, track), mk, ck in zip(matched, mean, cov, strict=True):
                track.mean, track.cov = mk, ck
                track.hits += 1
                track.misses = 0
                track.depth.update(_at(dets.depth_m, d), _at(dets.depth_std_m, d), time_s)
                if not track.confirmed and track.hits >= cfg.min_hits:
                    track.track_id, self.next_id = self.next_id, self.next_id + 1
        hit = {id(t) for _, t in matched}
        kept = []
        for track in self.tracks:
            if id(track) not in hit:
                track.misses += 1
                if not track.confirmed or track.misses > cfg.max_misses:
                    continue  # a tentative track dies at its first miss
            kept.append(track)
        self.tracks = kept
        new = [int(d) for d in high_left if score[d] >= cfg.new_track]
        if new:
            mean, cov = self._kf.initiate(dets.xyxy[new])
            for d, mk, ck in zip(new, mean, cov, strict=True):
                depth = DepthKalman(accel_std=cfg.accel_std, init_speed_std=cfg.init_speed_std)
                depth.update(_at(dets.depth_m, d), _at(dets.depth_std_m, d), time_s)
                track = Track(mk, ck, int(groups[d]), depth)
                if cfg.min_hits <= 1:
                    track.track_id, self.next_id = self.next_id, self.next_id + 1
                self.tracks.append(track)
                owner[d] = track
        return self._annotate(dets, owner)

    def _match(
        self,
        track_idx: list[int],
        det_idx: np.ndarray,
        dets: Detections,
        groups: np.ndarray,
        min_iou: float,
    ) -> tuple[np.ndarray, list[int], np.ndarray]:
        """Optimal matching: ((M, 2) [track, detection] pairs, tracks left, detections left)."""
        det_idx = np.asarray(det_idx, np.int64)
        if not track_idx or not len(det_idx):
            return np.zeros((0, 2), np.int64), list(track_idx), det_idx
        boxes = xyah_to_xyxy(np.stack([self.tracks[k].mean[:4] for k in track_idx]))
        iou = box_iou(boxes, dets.xyxy[det_idx])  # (T, D)
        same = np.array([self.tracks[k].group for k in track_idx])[:, None] == groups[det_idx]
        rows, cols = max_iou_matching(np.where(same, iou, 0.0), min_iou)
        pairs = np.stack([np.array(track_idx)[rows], det_idx[cols]], axis=1).astype(np.int64)
        matched = set(rows.tolist())
        left_t = [k for i, k in enumerate(track_idx) if i not in matched]
        left_d = np.delete(det_idx, cols)
        return pairs, left_t, left_d

    def _annotate(self, dets: Detections, owner: list[Track | None]) -> Detections:
        n = len(dets)
        track_id = np.full(n, -1, np.int64)
        fields = {name: np.full(n, np.nan, np.float32) for name in TRACK_FIELDS[1:]}
        for d, track in enumerate(owner):
            if track is None or not track.confirmed:
                continue  # tentative tracks are not shown: one frame is not a track
            track_id[d] = track.track_id
            f = track.depth
            if not math.isfinite(f.z):
                continue
            # 90 % intervals of the filter's Gaussian state; the depth's lower end stops at the
            # filter's floor, like the state itself
            half = Z90 * math.sqrt(max(f.p00, 0.0))
            near = min(max(f.z - half, MIN_DEPTH_M), f.z)  # never above the depth itself
            closing = -f.v
            ttc = self._ttc(f)
            values = {
                "depth_smooth_m": f.z,
                "depth_smooth_lo_m": near,
                "depth_smooth_hi_m": f.z + half,
                "closing_speed_mps": closing,
                "closing_speed_std_mps": f.speed_std,
                "ttc_s": ttc,
                # the soonest the intervals allow: the near end at the fastest closing speed,
                # only from a settled filter, as ttc_s
                "ttc_lo_s": near / (closing + Z90 * f.speed_std) if math.isfinite(ttc) else ttc,
            }
            for name, value in values.items():
                fields[name][d] = value
        return dets.with_data(track_id=track_id, **fields)

    def _ttc(self, f: DepthKalman) -> float:
        cfg = self.config
        closing = -f.v
        if (
            f.updates < cfg.min_depth_updates
            # NaN: not settled
            or not f.last_time - f.first_time >= cfg.min_span_s - TIME_TOLERANCE_S
            or closing < cfg.min_closing_mps
            or f.speed_std > cfg.max_speed_rel_std * closing
        ):
            return math.nan
        return f.z / closing


def _at(values: np.ndarray | None, i: int) -> float:
    return math.nan if values is None else float(values[i])
