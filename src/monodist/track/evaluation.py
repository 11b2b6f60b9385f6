"""Tracking quality on KITTI tracking labels, for `monodist eval` on a tracking layout.

Frames arrive in order, sequence by sequence; each sequence gets a fresh tracker, fed the
frame's detections (or its labelled boxes with `--gt-boxes`) at frame / fps seconds. Scored:

- `tracking`: MOTA, IDF1 and ID switches per class and for the vehicle group (monodist.track.
  metrics, IoU 0.5), labelled tracks against the confirmed tracks of that class; a track's box
  on a DontCare region or on a neighbouring class's label (a Van for Car) is not scored, as
  in the KITTI devkit and in the detection AP;
- `distance_smoothed`: the tracks' smoothed depth on the boxes matched to a labelled object
  (IoU >= 0.5) that belong to a confirmed track, against the label's z, in the shape of
  `distance`; the per-frame depth of the same boxes is kept for comparison;
- `closing_speed`: the tracks' closing speed against the labelled one, -(z_t - z_t-1) * fps
  from the same labelled track in consecutive frames (positive approaching), RMSE per class,
  overall and within 30 m.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from monodist import kitti
from monodist.depth.metrics import binned_metrics
from monodist.detections import Detections
from monodist.distance import kitti_class
from monodist.evaluate import ground_truth, group_members, interval95
from monodist.track.metrics import MotAccumulator
from monodist.track.stage import TrackingOptions, TrackingStage

NEAR_M = 30.0


class TrackingEvaluation:
    def __init__(
        self,
        groups: Sequence[str],
        fps: float = 10.0,
        max_depth_m: float = 80.0,
        options: TrackingOptions | None = None,
        classes: Sequence[str] = kitti.VEHICLES,
    ) -> None:
        self.groups = tuple(groups)
        self.classes = tuple(classes)  # those evaluated: the vehicle group is made of them
        self.fps = fps
        self.max_depth_m = max_depth_m
        self.options = options or TrackingOptions()
        self.acc = {g: MotAccumulator() for g in self.groups}
        # add_intervals: class -> {"mota": [lo, hi] or None, "idf1": ...}
        self.intervals: dict[str, dict[str, list[float] | None]] = {}
        self.rows: list[tuple[str, float, float, float]] = []  # class, z, per-frame, smoothed
        self.speeds: list[tuple[str, float, float, float]] = []  # class, true, predicted, z
        self._seq: str | None = None
        self._stage: TrackingStage | None = None
        self._previous: dict[int, tuple[int, float]] = {}  # track id -> (frame, z)

    def add(
        self,
        key: str,
        labelled: Sequence[kitti.KittiObject],
        track_ids: Sequence[int],
        dets: Detections,
        matched: np.ndarray,
        objects: Sequence[kitti.KittiObject] = (),
    ) -> Detections:
        """One frame: its labelled objects (with their track ids), the detections with distances,
        and matched[i], the detection of labelled object i (-1: none); objects: all the
        frame's labels, DontCare included (what excuses a track's box). Returns the tracked
        detections."""
        seq, number = key.rsplit("/", 1)
        frame = int(number)
        if seq != self._seq:
            self._seq = seq
            self._stage = TrackingStage(self.options, self.fps)
            self._previous = {}
        out = self._stage(dets, frame / self.fps)  # type: ignore[misc]
        tid = out.data["track_id"]
        det_class = [kitti_class(n) for n in out.names]
        for group in self.groups:
            members = group_members(group, self.classes)
            gt = [i for i, o in enumerate(labelled) if o.type in members]
            hyp = [
                j for j in range(len(out)) if tid[j] >= 0 and det_class[out.class_id[j]] in members
            ]
            self.acc[group].update(
                [(seq, track_ids[i]) for i in gt],
                np.array([labelled[i].bbox for i in gt]).reshape(-1, 4),
                [(seq, int(tid[j])) for j in hyp],
                out.xyxy[hyp],
                *_ignored(objects, group, self.classes),
            )
        smooth = out.data["depth_smooth_m"]
        closing = out.data["closing_speed_mps"]
        for i, obj in enumerate(labelled):
            j, z = int(matched[i]), obj.location[2]
            if j < 0 or not 0 < z <= self.max_depth_m or tid[j] < 0:
                continue
            if math.isfinite(smooth[j]):
                self.rows.append((obj.type, z, float(out.depth_m[j]), float(smooth[j])))
            before = self._previous.get(track_ids[i])
            if before is not None and before[0] == frame - 1 and math.isfinite(closing[j]):
                true_speed = -(z - before[1]) * self.fps
                self.speeds.append((obj.type, true_speed, float(closing[j]), z))
        self._previous = {
            t: (frame, o.location[2]) for t, o in zip(track_ids, labelled, strict=True)
        }
        return out

    def add_tracks(
        self,
        key: str,
        labelled: Sequence[kitti.KittiObject],
        track_ids: Sequence[int],
        hyp_ids: np.ndarray,
        hyp_xyxy: np.ndarray,
        objects: Sequence[kitti.KittiObject] = (),
    ) -> None:
        """One frame of a tracker's own output (a MOT file: ids and boxes, no class and no
        distance): MOTA / IDF1 for every group, each scored against all the boxes; objects
        as in `add`."""
        seq = key.rsplit("/", 1)[0]
        for group in self.groups:
            members = group_members(group, self.classes)
            gt = [i for i, o in enumerate(labelled) if o.type in members]
            self.acc[group].update(
                [(seq, track_ids[i]) for i in gt],
                np.array([labelled[i].bbox for i in gt]).reshape(-1, 4),
                [(seq, int(t)) for t in hyp_ids],
                hyp_xyxy,
                *_ignored(objects, group, self.classes),
            )

    def _select(self, group: str, table: list) -> np.ndarray:
        members = group_members(group, self.classes)
        rows = [r[1:] for r in table if r[0] in members]
        return np.array(rows, np.float64).reshape(-1, 3)

    def depth_metrics(self, group: str, smoothed: bool = True) -> dict:
        """binned metrics of the smoothed (or the per-frame) depth on the tracked boxes."""
        rows = self._select(group, self.rows)
        return binned_metrics(rows[:, 2 if smoothed else 1], rows[:, 0], max_depth=self.max_depth_m)

    def speed_metrics(self, group: str) -> dict:
        rows = self._select(group, self.speeds)
        err = rows[:, 1] - rows[:, 0]
        near = rows[:, 2] <= NEAR_M
        return {
            "rmse_mps": float(np.sqrt(np.mean(err**2))) if len(err) else None,
            "n": len(err),
            "rmse_mps_within_30m": float(np.sqrt(np.mean(err[near] ** 2))) if near.any() else None,
            "n_within_30m": int(near.sum()),
        }

    def add_intervals(self, indices: np.ndarray | None) -> None:
        """Each class's MOTA and IDF1 intervals on these frame resamples (`eval --intervals`;
        None: too few frames for one)."""
        for group, acc in self.acc.items():
            self.intervals[group] = {
                "mota": None if indices is None else interval95(acc.resampled_mota(indices)),
                "idf1": None if indices is None else interval95(acc.resampled_idf1(indices)),
            }

    def to_json(self) -> dict:
        tracking = {}
        for group in self.groups:
            s = self.acc[group].summary()
            tracking[group] = {
                "mota": None if math.isnan(s["mota"]) else s["mota"],
                "idf1": None if math.isnan(s["idf1"]) else s["idf1"],
                "id_switches": s["id_switches"],
                "n_gt": s["n_gt"],
            }
            for key, bounds in self.intervals.get(group, {}).items():
                tracking[group][f"{key}_interval"] = bounds
        return {
            "tracking": tracking,
            "distance_smoothed": {g: self.depth_metrics(g) for g in self.groups},
            "closing_speed": {g: self.speed_metrics(g) for g in self.groups},
        }


def _ignored(
    objects: Sequence[kitti.KittiObject], group: str, classes: Sequence[str]
) -> tuple[np.ndarray, np.ndarray]:
    """(neighbouring-class label boxes, DontCare boxes) of a frame: what the group's AP ignores
    (`monodist.evaluate.ground_truth`), so tracks and boxes are excused alike."""
    truth = ground_truth(objects, group, classes)
    return truth.xyxy[truth.ignore], truth.ignore_regions
