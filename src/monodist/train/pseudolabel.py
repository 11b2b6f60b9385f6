"""A reproducible pseudo-labelled dataset, in KITTI object layout, for monodist's default detector.

Full KITTI cannot be downloaded here, so the default model learns from what is at hand: the few
labelled KITTI frames (their real labels) and unlabelled driving frames (video clips, stills)
labelled by an ensemble of small COCO-trained ONNX teachers (`monodist.train.teachers`). The recipe:

1. each teacher reads each frame at native resolution (overlapping tiles, plus coarser passes);
2. weighted boxes fusion (`monodist.wbf`) merges the teachers within each class group
   (vehicle, person, two-wheeler); a fused vehicle's class is the score-weighted vote of its
   members (car -> Car, bus/truck -> Truck);
3. a person standing on a bicycle or motorbike box becomes one Cyclist box (the union);
4. a fused box is a label when its score >= `high` and at least `min_teachers` teachers found it;
   a box below that but >= `low` (or one teacher only, or too small, or a riderless two-wheeler)
   is written as `DontCare`, so training neither rewards nor punishes a detection there;
   anything below `low` is background.

The output (`image_2/`, `label_2/`, `calib/` with a KITTI P2, plus `scores/`, `frames.csv`,
`ImageSets/train.txt` and `manifest.json`) is read by `monodist train --data DIR` unchanged. The
teachers are a data-preparation tool only; nothing here is used by `monodist detect`.

    python -m monodist.train.pseudolabel --out /work/cache/pseudo_kitti ...   (docs/pseudolabels.md)
"""

from __future__ import annotations

import argparse
import csv
import fnmatch
import json
import shutil
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from monodist import __version__
from monodist.ap import GroundTruth, box_iou, evaluate_ap
from monodist.camera import Intrinsics, load_calib
from monodist.detections import Detections
from monodist.errors import MonodistError
from monodist.kitti import (
    IMAGE_SUFFIXES,
    VEHICLES,
    KittiObject,
    calib_path,
    find_object_frames,
    image_path,
    read_labels,
    write_labels,
)
from monodist.runtime import import_onnxruntime
from monodist.train.teachers import (
    GROUP_PERSON,
    GROUP_TWO_WHEELER,
    GROUP_VEHICLE,
    Teacher,
    TilingConfig,
    coco_group,
    load_teachers,
    sha256_of,
)
from monodist.wbf import weighted_boxes_fusion

FORMAT = "monodist-pseudo-kitti/1"
PSEUDO_CLASSES: tuple[str, ...] = ("Car", "Truck", "Pedestrian", "Cyclist")
DONTCARE = "DontCare"
NOMINAL_HFOV_DEG = 60.0  # for frames of unknown camera; between Udacity's 58 and nuScenes' 64

# What a fused box is, before thresholds. Order matters only for the vote arrays.
KIND_CAR, KIND_TRUCK, KIND_PERSON, KIND_TWO_WHEELER, KIND_CYCLIST = range(5)
KIND_TYPES: tuple[str, ...] = ("Car", "Truck", "Pedestrian", DONTCARE, "Cyclist")
# a two-wheeler without a rider (parked bike) is no KITTI class but looks like a Cyclist: ignore
_COCO_KIND = {2: KIND_CAR, 5: KIND_TRUCK, 7: KIND_TRUCK, 0: KIND_PERSON}
_COCO_KIND |= {1: KIND_TWO_WHEELER, 3: KIND_TWO_WHEELER}
_KITTI_IGNORE = ("DontCare", "Misc", "Tram")  # ignore regions for the vehicle AP


@dataclass(frozen=True)
class LabelConfig:
    """Thresholds that turn fused teacher boxes into labels and ignore regions.

    Scores are WBF scores: sum over teachers of weight * score / sum of weights, so a box that
    3 of 5 equal teachers found at 0.8 scores 0.48.
    """

    high: float = 0.4  # fused score from which a box is a label ...
    min_teachers: int = 2  # ... if at least this many teachers found it
    low: float = 0.15  # fused score from which a box is at least DontCare
    min_height_px: float = 10.0  # smaller confident boxes become DontCare (too small to learn)
    wbf_iou: float = 0.55
    rider_overlap: float = 0.3  # intersection / smaller box area for person + two-wheeler
    dontcare_inside: float = 0.7  # drop a DontCare lying this much inside a label box
    max_ignore_area: float = 0.15  # drop a DontCare larger than this share of the frame
    truck_share: float = 0.65  # share of the vehicle vote that makes a Truck (else Car)
    weights: dict[str, float] = field(default_factory=dict)  # teacher name -> weight (default 1)


@dataclass(frozen=True)
class FusedObjects:
    """Fused boxes of one frame: xyxy (N, 4) frame pixels, score, n_teachers and kind (N,)."""

    xyxy: np.ndarray
    score: np.ndarray
    n_teachers: np.ndarray
    kind: np.ndarray

    def __len__(self) -> int:
        return len(self.xyxy)

    def take(self, index: np.ndarray) -> FusedObjects:
        return FusedObjects(
            self.xyxy[index], self.score[index], self.n_teachers[index], self.kind[index]
        )

    @staticmethod
    def concat(parts: Sequence[FusedObjects]) -> FusedObjects:
        return FusedObjects(
            np.concatenate([p.xyxy for p in parts]).reshape(-1, 4).astype(np.float32),
            np.concatenate([p.score for p in parts]).astype(np.float32),
            np.concatenate([p.n_teachers for p in parts]).astype(np.int64),
            np.concatenate([p.kind for p in parts]).astype(np.int64),
        )


@dataclass(frozen=True)
class FrameLabels:
    """What is written for one frame: KITTI type per box (a PSEUDO_CLASSES name or DontCare)."""

    xyxy: np.ndarray
    types: tuple[str, ...]
    score: np.ndarray
    n_teachers: np.ndarray

    def __len__(self) -> int:
        return len(self.types)

    def to_objects(self) -> list[KittiObject]:
        """KITTI objects with the unknown 3D fields at KITTI's DontCare defaults."""
        return [kitti_object(t, box) for t, box in zip(self.types, self.xyxy, strict=True)]


def kitti_object(kind: str, xyxy: Sequence[float]) -> KittiObject:
    """A 2D-only KITTI label: truncation/occlusion -1, alpha/rotation -10, size -1, place -1000."""
    x1, y1, x2, y2 = (float(v) for v in xyxy)
    return KittiObject(
        type=kind,
        truncated=-1.0,
        occluded=-1,
        alpha=-10.0,
        bbox=(x1, y1, x2, y2),
        dimensions=(-1.0, -1.0, -1.0),
        location=(-1000.0, -1000.0, -1000.0),
        rotation_y=-10.0,
    )


# --- fusion and labelling (pure functions on arrays) --------------------------------------------


def coco_kind(class_id: np.ndarray) -> np.ndarray:
    """KIND_* of COCO class ids (only the road classes have one; others raise KeyError)."""
    return np.array([_COCO_KIND[int(c)] for c in class_id], dtype=np.int64)


def fuse_teachers(
    detections: Sequence[Detections],
    weights: Sequence[float] | None = None,
    iou_thr: float = 0.55,
    truck_share: float = 0.65,
) -> FusedObjects:
    """WBF of the teachers' road-class boxes within each class group, with a class vote.

    Car, bus and truck are one group, so a vehicle that two teachers call "car" and one "truck"
    is one box. Its votes are the sums of weight * score per class; it is a Truck when bus +
    truck hold at least `truck_share` of the vehicle votes, else a Car. More than a majority,
    because COCO's "truck" covers pickups and SUVs that KITTI calls Car, and because cars
    outnumber trucks 29 to 1 in KITTI's labels: a near-tie goes to the common class.
    """
    road = (GROUP_VEHICLE, GROUP_PERSON, GROUP_TWO_WHEELER)
    dets = [d[np.isin(coco_group(d.class_id), road)] for d in detections]
    w = np.ones(len(dets)) if weights is None else np.asarray(weights, np.float64)
    fused = weighted_boxes_fusion(
        [d.xyxy for d in dets],
        [d.score for d in dets],
        [coco_group(d.class_id) for d in dets],
        w,
        iou_thr=iou_thr,
    )
    member_kind = np.concatenate([coco_kind(d.class_id) for d in dets] + [np.zeros(0, np.int64)])
    member_vote = np.concatenate([d.score * w[m] for m, d in enumerate(dets)] + [np.zeros(0)])
    kinds = np.zeros(len(fused), np.int64)
    for k, members in enumerate(fused.members):
        votes = np.bincount(member_kind[members], weights=member_vote[members], minlength=5)
        kinds[k] = int(votes.argmax())
        if kinds[k] in (KIND_CAR, KIND_TRUCK):
            share = votes[KIND_TRUCK] / max(votes[KIND_CAR] + votes[KIND_TRUCK], 1e-12)
            kinds[k] = KIND_TRUCK if share >= truck_share else KIND_CAR
    return FusedObjects(fused.xyxy, fused.score, fused.n_models, kinds)


def pair_riders(
    objects: FusedObjects, min_overlap: float = 0.3, min_score: float = 0.0
) -> FusedObjects:
    """Merge each person riding a two-wheeler into one Cyclist box (the rule, documented).

    A person p and a bicycle/motorbike b (both scoring >= min_score) form a rider when all hold:

    - their intersection covers >= `min_overlap` of the smaller box;
    - their centres are aligned: |cx_p - cx_b| <= 0.3 * the wider box's width;
    - the person's head is well above the bike: y1_p <= y1_b - 0.2 h_b (a person box that a
      teacher also called "bicycle" fails);
    - the person's lower edge lies in the bike's lower three quarters: y1_b + 0.25 h_b < y2_p <=
      y2_b + 0.15 h_b (a pedestrian walking in front of a parked bike fails);
    - the person is 0.8 to 3.5 times as tall as the bike (a distant person seen through a near
      bike fails).

    Pairs are taken greedily by the product of the two scores (a confident person wins over a
    fragment of one), each box in at most one pair. The Cyclist box is the union of the two
    (KITTI's Cyclist boxes hold rider and bike); its score and teacher count are the larger of
    the two.
    """
    persons = np.flatnonzero((objects.kind == KIND_PERSON) & (objects.score >= min_score))
    bikes = np.flatnonzero((objects.kind == KIND_TWO_WHEELER) & (objects.score >= min_score))
    if not len(persons) or not len(bikes):
        return objects
    p, b = objects.xyxy[persons][:, None, :], objects.xyxy[bikes][None, :, :]  # (P,1,4), (1,B,4)
    wh = (np.minimum(p[..., 2:], b[..., 2:]) - np.maximum(p[..., :2], b[..., :2])).clip(0)
    p_w, p_h = p[..., 2] - p[..., 0], p[..., 3] - p[..., 1]
    b_w, b_h = b[..., 2] - b[..., 0], b[..., 3] - b[..., 1]
    overlap = wh.prod(-1) / np.maximum(np.minimum(p_w * p_h, b_w * b_h), 1e-9)  # (P, B)
    centre_gap = np.abs((p[..., 0] + p[..., 2]) - (b[..., 0] + b[..., 2])) / 2
    candidate = (
        (overlap >= min_overlap)
        & (centre_gap <= 0.3 * np.maximum(p_w, b_w))
        & (b[..., 1] - p[..., 1] >= 0.2 * b_h)
        & (p[..., 3] > b[..., 1] + 0.25 * b_h)
        & (p[..., 3] <= b[..., 3] + 0.15 * b_h)
        & (p_h >= 0.8 * b_h)
        & (p_h <= 3.5 * b_h)
    )
    used_p: set[int] = set()
    used_b: set[int] = set()
    riders: list[tuple[int, int]] = []
    strength = objects.score[persons][:, None] * objects.score[bikes][None, :]
    for flat in np.argsort(-np.where(candidate, strength, -1.0).ravel(), kind="stable"):
        i, j = divmod(int(flat), len(bikes))
        if not candidate[i, j]:
            break
        if i in used_p or j in used_b:
            continue
        used_p.add(i)
        used_b.add(j)
        riders.append((int(persons[i]), int(bikes[j])))
    if not riders:
        return objects
    pi, bi = np.array(riders).T
    union = np.concatenate(
        [np.minimum(objects.xyxy[pi, :2], objects.xyxy[bi, :2]),
         np.maximum(objects.xyxy[pi, 2:], objects.xyxy[bi, 2:])], axis=1
    )  # fmt: skip
    cyclists = FusedObjects(
        union,
        np.maximum(objects.score[pi], objects.score[bi]),
        np.maximum(objects.n_teachers[pi], objects.n_teachers[bi]),
        np.full(len(riders), KIND_CYCLIST),
    )
    rest = np.setdiff1d(np.arange(len(objects)), np.concatenate([pi, bi]))
    return FusedObjects.concat([objects.take(rest), cyclists])


def assign_labels(
    objects: FusedObjects, config: LabelConfig, frame_size: tuple[int, int] | None = None
) -> FrameLabels:
    """Thresholds: labels, DontCare (ignore) regions, and background (dropped).

    frame_size (width, height), when given, drops ignore boxes larger than `max_ignore_area` of
    the frame: a huge unconfident box is the ego car's bonnet or a wall, and ignoring it would
    switch off the background signal of a large part of the frame.
    """
    height = objects.xyxy[:, 3] - objects.xyxy[:, 1]
    is_label = (
        (objects.score >= config.high)
        & (objects.n_teachers >= config.min_teachers)
        & (height >= config.min_height_px)
        & (objects.kind != KIND_TWO_WHEELER)
    )
    is_ignore = ~is_label & (objects.score >= config.low)
    if frame_size is not None:
        area = (objects.xyxy[:, 2:] - objects.xyxy[:, :2]).prod(1)
        is_ignore &= area <= config.max_ignore_area * frame_size[0] * frame_size[1]
    labels, ignores = np.flatnonzero(is_label), np.flatnonzero(is_ignore)
    if len(labels) and len(ignores):
        # a low box lying inside a confident one is a part or a duplicate of it: ignoring it
        # would blur the confident label, so drop it
        a, b = objects.xyxy[ignores], objects.xyxy[labels]
        wh = np.minimum(a[:, None, 2:], b[None, :, 2:]) - np.maximum(a[:, None, :2], b[None, :, :2])
        inside = wh.clip(0).prod(-1) / np.maximum((a[:, 2:] - a[:, :2]).prod(1), 1e-9)[:, None]
        ignores = ignores[inside.max(axis=1) < config.dontcare_inside]
    labels = labels[np.argsort(-objects.score[labels], kind="stable")]
    ignores = ignores[np.argsort(-objects.score[ignores], kind="stable")]
    order = np.concatenate([labels, ignores]).astype(np.int64)
    types = [KIND_TYPES[k] for k in objects.kind[labels]] + [DONTCARE] * len(ignores)
    return FrameLabels(
        objects.xyxy[order], tuple(types), objects.score[order], objects.n_teachers[order]
    )


def label_frame(
    frame: np.ndarray,
    teachers: Sequence[Teacher],
    tiling: TilingConfig,
    config: LabelConfig,
) -> tuple[FrameLabels, list[Detections], FusedObjects, list[float]]:
    """Run every teacher on a BGR frame and fuse: (labels, per-teacher, fused, seconds each)."""
    per_teacher, seconds = [], []
    for teacher in teachers:
        start = time.perf_counter()
        per_teacher.append(teacher(frame, tiling))
        seconds.append(time.perf_counter() - start)
    start = time.perf_counter()
    weights = [config.weights.get(t.name, 1.0) for t in teachers]
    fused = fuse_teachers(per_teacher, weights, config.wbf_iou, config.truck_share)
    riders = pair_riders(fused, config.rider_overlap, config.low)
    labels = assign_labels(riders, config, (frame.shape[1], frame.shape[0]))
    seconds.append(time.perf_counter() - start)
    return labels, per_teacher, fused, seconds


def temporal_consistency(
    frames: Sequence[FrameLabels], iou: float = 0.3, bridge_iou: float = 0.5, window: int = 2
) -> list[FrameLabels]:
    """Labels of consecutive frames of one clip, checked against their neighbours.

    - a label that no box (label or DontCare) of the `window` frames before or after overlaps
      by `iou` is a one-frame blip (two frames each side, so one missed frame next to a true
      object does not make it a blip): it becomes DontCare (neither taught as an object nor
      as background, since a teacher miss in all neighbours is as likely as a false box);
    - a gap is bridged: where the frames before and after both have a label of one type that
      overlap by `bridge_iou` and this frame has no box over their mean, the mean is added as a
      label (a one-frame teacher miss of an object seen on both sides);
    - the first and last frames have neighbours on one side; one frame is returned as is.
    Boxes are (N, 4) frame pixels, so this is for frames of one camera at one size.
    """
    if len(frames) < 2:
        return list(frames)
    out = []
    for t, current in enumerate(frames):
        near = [frames[k] for k in range(t - window, t + window + 1)
                if 0 <= k < len(frames) and k != t]  # fmt: skip
        types, xyxy = list(current.types), current.xyxy.copy()
        score, n_teachers = current.score.copy(), current.n_teachers.copy()
        others = np.concatenate([f.xyxy for f in near]).reshape(-1, 4)
        for i, kind in enumerate(current.types):
            seen = len(others) and box_iou(xyxy[i : i + 1], others).max() >= iou
            if kind != DONTCARE and not seen:
                types[i] = DONTCARE
        if t > 0 and t + 1 < len(frames):
            before, after = frames[t - 1], frames[t + 1]
            pairs = box_iou(before.xyxy, after.xyxy) if len(before) and len(after) else []
            added = []
            for i, j in zip(*np.nonzero(np.asarray(pairs) >= bridge_iou), strict=True):
                if before.types[i] == DONTCARE or before.types[i] != after.types[j]:
                    continue
                mean = (before.xyxy[i] + after.xyxy[j]) / 2
                if len(xyxy) and box_iou(mean[None], xyxy).max() >= iou:
                    continue
                added.append((mean, before.types[i], min(before.score[i], after.score[j]),
                              min(before.n_teachers[i], after.n_teachers[j])))  # fmt: skip
            if added:
                xyxy = np.concatenate([xyxy, np.array([a[0] for a in added], np.float32)])
                types += [a[1] for a in added]
                score = np.concatenate([score, np.array([a[2] for a in added], np.float32)])
                n_teachers = np.concatenate([n_teachers, np.array([a[3] for a in added])])
        out.append(FrameLabels(xyxy.astype(np.float32), tuple(types), score, n_teachers))
    return out


# --- calibration --------------------------------------------------------------------------------


def calib_text(intr: Intrinsics) -> str:
    """A KITTI object calib file for a single camera: P0..P3 = [K | 0], identity extrinsics."""
    p = np.hstack([intr.K, np.zeros((3, 1))]).ravel()
    identity34 = np.hstack([np.eye(3), np.zeros((3, 1))]).ravel()

    def row(key: str, values: np.ndarray) -> str:
        return f"{key}: " + " ".join(f"{v:.12e}" for v in values) + "\n"

    text = "".join(row(f"P{i}", p) for i in range(4))
    text += row("R0_rect", np.eye(3).ravel())
    return text + row("Tr_velo_to_cam", identity34) + row("Tr_imu_to_velo", identity34)


def _intrinsics_for(path: Path, width: int, height: int) -> Intrinsics:
    """Intrinsics from a calibration file, checked against the frame size."""
    intr = load_calib(path)
    if intr.image_size is not None and intr.image_size != (width, height):
        w0, h0 = intr.image_size
        if abs(w0 / h0 - width / height) > 0.01:
            raise MonodistError(
                f"intrinsics are for {w0}x{h0} images, the frames are {width}x{height}", path=path
            )
        intr = intr.scaled_to(width, height)
    return intr


# --- frame sources ------------------------------------------------------------------------------


@dataclass(frozen=True)
class SourceFrame:
    """One input frame. image is decoded BGR; file is the original (copied for kitti/stills)."""

    kind: str  # "kitti" | "video" | "still"
    source: Path  # the KITTI folder, the video or the still itself
    index: str  # KITTI id, video frame number or still name
    image: np.ndarray
    file: Path | None
    intrinsics: Intrinsics | None  # None for KITTI (its calib file is copied)
    intrinsics_kind: str  # "kitti-calib" | "file:<name>" | "nominal-hfov-60"
    gt_label: Path | None = None


def _still_paths(stills: Sequence[Path]) -> list[Path]:
    paths: list[Path] = []
    for p in map(Path, stills):
        if p.is_dir():
            paths += sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        elif p.is_file():
            paths.append(p)
        else:
            raise MonodistError("still image or folder not found", path=p)
    return paths


def _camera(
    name: str, width: int, height: int, patterns: Sequence[tuple[str, Path]], default: Path | None
) -> tuple[Intrinsics, str]:
    for pattern, calib in patterns:
        if fnmatch.fnmatch(name, pattern):
            return _intrinsics_for(Path(calib), width, height), f"file:{Path(calib).name}"
    if default is not None and default.is_file():
        return _intrinsics_for(default, width, height), f"file:{default.name}"
    nominal = Intrinsics.from_hfov(NOMINAL_HFOV_DEG, width, height)
    return nominal, f"nominal-hfov-{NOMINAL_HFOV_DEG:g}"


def iter_frames(
    kitti_dirs: Sequence[Path],
    videos: Sequence[Path],
    stills: Sequence[Path],
    video_stride: int,
    still_intrinsics: Sequence[tuple[str, Path]] = (),
    frames_per_clip: int | None = None,
) -> Iterator[SourceFrame]:
    """Every input frame in a fixed order: KITTI folders, videos (every `video_stride`-th), stills.

    With `frames_per_clip`, a clip's stride grows to keep about that many of its frames
    (a 1,000-frame clip at 30 fps and a 40-frame one then weigh alike: neighbouring frames are
    near-copies, so a long clip's extra frames add little). A video's intrinsics come from
    `<stem>.intrinsics.json` beside it when present; a still's from
    the first matching (glob on the file name, calib file) pair; else a nominal camera.
    """
    for root in map(Path, kitti_dirs):
        has_labels = (root / "label_2").is_dir()
        for frame_id in find_object_frames(root, labels=has_labels):
            path = image_path(root, frame_id)
            image = _read_image(path)
            label = root / "label_2" / f"{frame_id}.txt"
            calib = calib_path(root, frame_id)
            h, w = image.shape[:2]
            intr, kind = (None, "kitti-calib") if calib else _camera(frame_id, w, h, (), None)
            gt = label if label.is_file() else None
            yield SourceFrame("kitti", root, frame_id, image, path, intr, kind, gt)
    for video in map(Path, videos):
        capture = cv2.VideoCapture(str(video))
        if not capture.isOpened():
            raise MonodistError("cannot open video", path=video)
        stride = clip_stride(
            int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), video_stride, frames_per_clip
        )
        try:
            number = 0
            while True:
                ok, image = capture.read()
                if not ok:
                    break
                if number % stride == 0:
                    h, w = image.shape[:2]
                    default = video.with_suffix(".intrinsics.json")
                    intr, kind = _camera(video.name, w, h, (), default)
                    yield SourceFrame("video", video, f"{number:05d}", image, None, intr, kind)
                number += 1
        finally:
            capture.release()
        if number == 0:
            raise MonodistError("video has no readable frames", path=video)
    for path in _still_paths(stills):
        image = _read_image(path)
        h, w = image.shape[:2]
        intr, kind = _camera(path.name, w, h, still_intrinsics, None)
        yield SourceFrame("still", path, path.name, image, path, intr, kind)


def clip_stride(n_frames: int, video_stride: int, frames_per_clip: int | None) -> int:
    """The stride that keeps about `frames_per_clip` of a clip's frames, never below
    `video_stride` (a clip of unknown length, n_frames <= 0, keeps `video_stride`)."""
    if frames_per_clip is None or n_frames <= 0:
        return video_stride
    return max(video_stride, round(n_frames / frames_per_clip))


def _read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise MonodistError("cannot decode image", path=path)
    return image


# --- evaluation on labelled frames --------------------------------------------------------------


def vehicle_truth(objects: Sequence[KittiObject]) -> tuple[GroundTruth, GroundTruth]:
    """KITTI ground truth as one "vehicle" class: (all boxes, boxes >= 25 px; smaller ignored)."""
    boxes = np.array([o.bbox for o in objects if o.type in VEHICLES], np.float32)
    boxes = boxes.reshape(-1, 4)
    regions = np.array([o.bbox for o in objects if o.type in _KITTI_IGNORE], np.float32)
    zeros = np.zeros(len(boxes), np.int64)
    small = (boxes[:, 3] - boxes[:, 1]) < 25
    return (
        GroundTruth(boxes, zeros, ignore_regions=regions),
        GroundTruth(boxes, zeros, ignore=small, ignore_regions=regions),
    )


def _as_vehicle(xyxy: np.ndarray, score: np.ndarray) -> Detections:
    return Detections(xyxy, score, np.zeros(len(xyxy), np.int64), ("vehicle",))


@dataclass
class _Evaluation:
    """Vehicle detections per frame of each method, against KITTI ground truth."""

    names: list[str]
    preds: dict[str, list[Detections]] = field(default_factory=dict)
    truth_all: list[GroundTruth] = field(default_factory=list)
    truth_25: list[GroundTruth] = field(default_factory=list)
    seconds: dict[str, list[float]] = field(default_factory=dict)

    def add(
        self,
        gt: Sequence[KittiObject],
        per_teacher: Sequence[Detections],
        fused: FusedObjects,
        labels: FrameLabels,
        seconds: Sequence[float],
    ) -> None:
        truth_all, truth_25 = vehicle_truth(gt)
        self.truth_all.append(truth_all)
        self.truth_25.append(truth_25)
        for name, det, sec in zip(self.names, per_teacher, seconds, strict=False):
            vehicle = det[coco_group(det.class_id) == GROUP_VEHICLE]
            self.preds.setdefault(name, []).append(_as_vehicle(vehicle.xyxy, vehicle.score))
            self.seconds.setdefault(name, []).append(sec)
        is_vehicle = np.isin(fused.kind, (KIND_CAR, KIND_TRUCK))
        self.preds.setdefault("ensemble (WBF)", []).append(
            _as_vehicle(fused.xyxy[is_vehicle], fused.score[is_vehicle])
        )
        self.seconds.setdefault("ensemble (WBF)", []).append(sum(seconds))
        written = np.isin(np.array(labels.types, dtype=object), ("Car", "Truck"))
        self.preds.setdefault("written labels", []).append(
            _as_vehicle(labels.xyxy[written], labels.score[written])
        )

    def summary(self) -> dict[str, dict[str, float]]:
        out: dict[str, dict[str, float]] = {}
        n_gt = sum(len(t.xyxy) for t in self.truth_all)
        for name, preds in self.preds.items():
            res_all = evaluate_ap(preds, self.truth_all, ("vehicle",))
            res_25 = evaluate_ap(preds, self.truth_25, ("vehicle",))
            row = {"AP50_vehicle": float(res_all.ap[0]), "AP50_vehicle_h25": float(res_25.ap[0])}
            row |= {"tp": int(res_all.n_tp[0]), "fp": int(res_all.n_fp[0]), "n_gt": n_gt}
            if name in self.seconds:
                row["ms_per_frame"] = 1000 * float(np.mean(self.seconds[name]))
            out[name] = row
        return out


# --- the dataset --------------------------------------------------------------------------------

_OUTPUTS = ("image_2", "label_2", "calib", "scores", "ImageSets", "frames.csv", "manifest.json")


@dataclass(frozen=True)
class Manifest:
    """What was built, from what, how: written as manifest.json beside the data."""

    out: Path
    frames: int
    frames_by_kind: dict[str, int]
    counts: dict[str, dict[str, int]]  # "pseudo" / "kitti_gt" -> KITTI type -> boxes
    sources: list[dict[str, object]]
    teachers: list[dict[str, object]]
    tiling: dict[str, object]
    labels: dict[str, object]
    video_stride: int
    frames_per_clip: int | None
    evaluation: dict[str, dict[str, float]]
    seconds: float
    versions: dict[str, str]
    format: str = FORMAT

    def to_dict(self) -> dict[str, object]:
        data = asdict(self)
        data["out"] = str(self.out)
        return data


def _prepare_out(out: Path, overwrite: bool) -> None:
    existing = [name for name in _OUTPUTS if (out / name).exists()]
    if existing and not overwrite:
        raise MonodistError(
            f"output already holds a dataset ({', '.join(existing)}); pass overwrite", path=out
        )
    for name in existing:
        target = out / name
        shutil.rmtree(target) if target.is_dir() else target.unlink()
    for sub in ("image_2", "label_2", "calib", "scores", "ImageSets"):
        (out / sub).mkdir(parents=True, exist_ok=True)


def build_pseudo_dataset(
    out: Path,
    *,
    kitti_dirs: Sequence[Path],
    videos: Sequence[Path],
    stills: Sequence[Path],
    teachers_dir: Path,
    video_stride: int = 2,
    frames_per_clip: int | None = None,
    teacher_names: Sequence[str] | None = None,
    still_intrinsics: Sequence[tuple[str, Path]] = (),
    tiling: TilingConfig | None = None,
    config: LabelConfig | None = None,
    overwrite: bool = False,
    progress: bool = False,
    threads: int = 2,
) -> Manifest:
    """Label every input frame and write the KITTI-layout dataset to `out`; returns its manifest.

    KITTI frames that have a label file keep their real labels (the teachers still run on them,
    for the evaluation figures in the manifest); every other frame gets pseudo-labels. Frames are
    renumbered 000000.. in input order (frames.csv maps each id to its source).
    """
    if video_stride < 1:
        raise MonodistError(f"video stride must be >= 1, got {video_stride}")
    if frames_per_clip is not None and frames_per_clip < 1:
        raise MonodistError(f"frames per clip must be >= 1, got {frames_per_clip}")
    out = Path(out)
    tiling = tiling or TilingConfig()
    config = config or LabelConfig()
    teachers = load_teachers(Path(teachers_dir), teacher_names, threads=threads)
    if config.min_teachers > len(teachers):
        raise MonodistError(
            f"labels need {config.min_teachers} agreeing teachers but only {len(teachers)} "
            f"loaded ({', '.join(t.name for t in teachers)}): lower min_teachers",
            path=teachers_dir,
        )
    _prepare_out(out, overwrite)

    started = time.perf_counter()
    evaluation = _Evaluation([t.name for t in teachers])
    counts: dict[str, Counter[str]] = {"pseudo": Counter(), "kitti_gt": Counter()}
    by_kind: Counter[str] = Counter()
    used: Counter[Path] = Counter()
    rows: list[dict[str, object]] = []
    frames = iter_frames(
        kitti_dirs, videos, stills, video_stride, still_intrinsics, frames_per_clip
    )
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc="pseudo-labelling", unit="frame")
    for number, frame in enumerate(frames):
        frame_id = f"{number:06d}"
        height, width = frame.image.shape[:2]
        labels, per_teacher, fused, seconds = label_frame(frame.image, teachers, tiling, config)

        if frame.file is not None:  # KITTI and stills: the original bytes
            suffix = frame.file.suffix.lower()
            shutil.copyfile(frame.file, out / "image_2" / f"{frame_id}{suffix}")
        else:  # video frames: lossless
            cv2.imwrite(str(out / "image_2" / f"{frame_id}.png"), frame.image)
        if frame.intrinsics is None:
            shutil.copyfile(
                calib_path(frame.source, frame.index), out / "calib" / f"{frame_id}.txt"
            )
        else:
            (out / "calib" / f"{frame_id}.txt").write_text(calib_text(frame.intrinsics))

        if frame.gt_label is not None:
            gt = read_labels(frame.gt_label)
            shutil.copyfile(frame.gt_label, out / "label_2" / f"{frame_id}.txt")
            counts["kitti_gt"].update(o.type for o in gt)
            evaluation.add(gt, per_teacher, fused, labels, seconds)
            label_source, n_written = "kitti-gt", len(gt)
        else:
            write_labels(out / "label_2" / f"{frame_id}.txt", labels.to_objects())
            (out / "scores" / f"{frame_id}.txt").write_text(
                "".join(
                    f"{t} {s:.4f} {n:d}\n"
                    for t, s, n in zip(labels.types, labels.score, labels.n_teachers, strict=True)
                )
            )
            counts["pseudo"].update(labels.types)
            label_source, n_written = "pseudo", len(labels)
        by_kind[frame.kind] += 1
        used[frame.source] += 1
        rows.append({
            "id": frame_id, "kind": frame.kind, "source": str(frame.source),
            "index": frame.index, "width": width, "height": height,
            "intrinsics": frame.intrinsics_kind, "labels": label_source, "objects": n_written,
            "dontcare": sum(t == DONTCARE for t in labels.types) if label_source == "pseudo"
            else sum(o.type == DONTCARE for o in gt),
            "teacher_ms": round(1000 * sum(seconds), 1),
        })  # fmt: skip
    if not rows:
        raise MonodistError("no input frames: give KITTI folders, videos or stills")

    (out / "ImageSets" / "train.txt").write_text("".join(f"{r['id']}\n" for r in rows))
    with (out / "frames.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    intrinsics_of = {r["source"]: r["intrinsics"] for r in rows}
    sources: list[dict[str, object]] = [
        {"path": str(root), "kind": "kitti", "frames_used": used[Path(root)]} for root in kitti_dirs
    ]
    for kind, paths in (("video", list(map(Path, videos))), ("still", _still_paths(stills))):
        sources += [
            {"path": str(p), "kind": kind, "sha256": sha256_of(p), "frames_used": used[p],
             "intrinsics": intrinsics_of.get(str(p), "")}
            for p in paths
        ]  # fmt: skip
    manifest = Manifest(
        out=out,
        frames=len(rows),
        frames_by_kind=dict(by_kind),
        counts={key: dict(sorted(c.items())) for key, c in counts.items()},
        sources=sources,
        teachers=[
            {
                "name": t.name,
                "file": t.spec.filename,
                "sha256": sha256_of(t.path),
                "input_size": t.size,
                "source": t.spec.source,
                "weight": config.weights.get(t.name, 1.0),
            }
            for t in teachers
        ],
        tiling=asdict(tiling),
        labels=asdict(config),
        video_stride=video_stride,
        frames_per_clip=frames_per_clip,
        evaluation=evaluation.summary() if evaluation.truth_all else {},
        seconds=round(time.perf_counter() - started, 1),
        versions={
            "monodist": __version__,
            "numpy": np.__version__,
            "opencv": cv2.__version__,
            "onnxruntime": import_onnxruntime().__version__,
            "python": sys.version.split()[0],
        },
    )
    (out / "manifest.json").write_text(json.dumps(manifest.to_dict(), indent=1) + "\n")
    return manifest


# --- command line -------------------------------------------------------------------------------


def _pattern(text: str) -> tuple[str, Path]:
    pattern, sep, path = text.partition("=")
    if not sep or not pattern or not path:
        raise argparse.ArgumentTypeError(f"expected GLOB=CALIBFILE, got {text!r}")
    return pattern, Path(path)


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m monodist.train.pseudolabel`: build the dataset, print counts and figures."""
    parser = argparse.ArgumentParser(
        prog="python -m monodist.train.pseudolabel", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", type=Path, required=True, help="output dataset folder")
    parser.add_argument(
        "--kitti",
        type=Path,
        action="append",
        default=[],
        help="KITTI object folder (image_2/, label_2/, calib/); repeatable",
    )
    parser.add_argument(
        "--video",
        type=Path,
        action="append",
        default=[],
        help="video clip; <stem>.intrinsics.json beside it is used; repeatable",
    )
    parser.add_argument(
        "--stills",
        type=Path,
        action="append",
        default=[],
        help="still image or folder of images; repeatable",
    )
    parser.add_argument(
        "--still-intrinsics",
        type=_pattern,
        action="append",
        default=[],
        metavar="GLOB=CALIB",
        help="calib file for stills whose name matches",
    )
    parser.add_argument("--teachers", type=Path, required=True, help="folder of teacher ONNX files")
    parser.add_argument(
        "--teacher",
        action="append",
        default=None,
        help="use only this teacher (repeatable); default: all found",
    )
    parser.add_argument("--video-stride", type=int, default=2, help="keep every N-th video frame")
    parser.add_argument(
        "--frames-per-clip", type=int, default=None,
        help="raise a clip's stride to keep about N of its frames",
    )  # fmt: skip
    parser.add_argument("--high", type=float, default=LabelConfig.high)
    parser.add_argument("--low", type=float, default=LabelConfig.low)
    parser.add_argument("--min-teachers", type=int, default=LabelConfig.min_teachers)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    args = parser.parse_args(argv)  # fmt: skip
    config = LabelConfig(high=args.high, low=args.low, min_teachers=args.min_teachers)
    try:
        manifest = build_pseudo_dataset(
            args.out,
            kitti_dirs=args.kitti,
            videos=args.video,
            stills=args.stills,
            teachers_dir=args.teachers,
            video_stride=args.video_stride,
            frames_per_clip=args.frames_per_clip,
            teacher_names=args.teacher,
            still_intrinsics=args.still_intrinsics,
            config=config,
            overwrite=args.overwrite,
            progress=True,
        )
    except MonodistError as error:
        if args.debug:
            raise
        print(f"error: {error}", file=sys.stderr)
        return error.exit_code
    print(f"{manifest.frames} frames {manifest.frames_by_kind} -> {manifest.out}")
    print(f"  teachers: {', '.join(str(t['name']) for t in manifest.teachers)}")
    for key, counts in manifest.counts.items():
        print(f"  {key}: {counts}")
    for name, row in manifest.evaluation.items():
        figures = "  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                            for k, v in row.items())  # fmt: skip
        print(f"  {name:>16}: {figures}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
