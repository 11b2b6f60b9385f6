"""Detection average precision (AP) per class at one IoU threshold, in numpy.

Used by the trainer's validation and by `monodist eval`, so no torch. The rules:

- Detections of a class are ranked by score over all frames; each is matched greedily (highest
  score first) to the unmatched ground-truth box of its class with the highest IoU >= threshold:
  a true positive. A second detection of the same box is a false positive.
- Ground truth marked `ignore` (e.g. too small, or a neighbouring class) is neither a miss nor a
  hit: a detection that matches it is dropped from the ranking, as in the KITTI devkit.
- Ignore regions (KITTI DontCare) are class-agnostic: an otherwise false-positive detection
  whose area lies more than `region_overlap` inside one is dropped too. As in the devkit
  (`evaluate_object.cpp`: `boxoverlap(det, dc, 0) > MIN_OVERLAP`), the share is the intersection
  over the detection's area and the bar is the metric's own IoU threshold unless given.
- Detections of equal score enter the ranking together: precision and recall are read after the
  last of them, so the AP does not depend on the order of frames.
- AP is the area under the precision envelope at every recall step ("all-point" interpolation,
  PASCAL VOC 2010+), not the 11- or 40-point sampled variants.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from monodist.detections import Detections

TP, FP, IGNORED = 1, 0, -1
# share of a track's box inside a DontCare region that excuses it (KITTI tracking devkit; the
# detection AP uses its IoU threshold instead, as the object devkit does)
REGION_OVERLAP = 0.5


@dataclass(frozen=True)
class GroundTruth:
    """Ground truth of one frame: xyxy (N, 4), class_id (N,), ignore (N,) bool, and class-agnostic
    ignore_regions (K, 4), all in the same pixels as the detections."""

    xyxy: np.ndarray
    class_id: np.ndarray
    ignore: np.ndarray | None = None
    ignore_regions: np.ndarray | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        xyxy = np.asarray(self.xyxy, np.float32).reshape(-1, 4)
        set_(self, "xyxy", xyxy)
        set_(self, "class_id", np.asarray(self.class_id, np.int64).reshape(-1))
        ignore = np.zeros(len(xyxy), bool) if self.ignore is None else self.ignore
        set_(self, "ignore", np.asarray(ignore, bool).reshape(-1))
        regions = np.zeros((0, 4)) if self.ignore_regions is None else self.ignore_regions
        set_(self, "ignore_regions", np.asarray(regions, np.float32).reshape(-1, 4))
        if not len(self.class_id) == len(self.ignore) == len(xyxy):
            raise ValueError("GroundTruth xyxy, class_id and ignore differ in length")


@dataclass(frozen=True)
class APResult:
    """AP per class (NaN where a class has no counted ground truth), with the counts behind it."""

    names: tuple[str, ...]
    iou_threshold: float
    ap: np.ndarray  # (nc,)
    n_gt: np.ndarray  # (nc,) ground-truth boxes counted (not ignored)
    n_tp: np.ndarray  # (nc,) true positives over all scores
    n_fp: np.ndarray  # (nc,) false positives over all scores

    @property
    def map(self) -> float:
        """Mean AP over the classes that have ground truth (NaN if none has)."""
        present = self.n_gt > 0
        return float(self.ap[present].mean()) if present.any() else float("nan")

    def as_dict(self) -> dict[str, float]:
        """Flat metrics, e.g. {"mAP50": .., "AP50/Car": ..} for logs and checkpoints."""
        tag = f"{round(self.iou_threshold * 100):d}"
        metrics = {f"mAP{tag}": self.map}
        metrics |= {
            f"AP{tag}/{name}": float(ap) for name, ap in zip(self.names, self.ap, strict=True)
        }
        return metrics


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box in a (N, 4) with every box in b (M, 4), xyxy -> (N, M)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    inter = _intersection(a, b)
    area_a = (a[:, 2] - a[:, 0]).clip(0) * (a[:, 3] - a[:, 1]).clip(0)
    area_b = (b[:, 2] - b[:, 0]).clip(0) * (b[:, 3] - b[:, 1]).clip(0)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def _intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    wh = np.minimum(a[:, None, 2:], b[None, :, 2:]) - np.maximum(a[:, None, :2], b[None, :, :2])
    return wh.clip(0).prod(-1)


def match_frame(
    xyxy: np.ndarray,
    score: np.ndarray,
    truth_xyxy: np.ndarray,
    truth_ignore: np.ndarray,
    ignore_regions: np.ndarray,
    iou_threshold: float = 0.5,
    region_overlap: float | None = None,
) -> np.ndarray:
    """Label each detection of one class in one frame TP (1), FP (0) or IGNORED (-1).

    region_overlap: the share of a box inside an ignore region that excuses it (strictly more
    than; None: iou_threshold, the devkit's rule)."""
    labels = np.full(len(xyxy), FP, np.int64)
    if not len(xyxy):
        return labels
    iou = box_iou(xyxy, truth_xyxy)  # (D, G)
    matched = np.zeros(len(truth_xyxy), bool)
    counted = ~np.asarray(truth_ignore, bool)
    for d in np.argsort(-np.asarray(score), kind="stable"):
        free = counted & ~matched & (iou[d] >= iou_threshold)
        if free.any():
            g = np.flatnonzero(free)[np.argmax(iou[d, free])]
            matched[g] = True
            labels[d] = TP
        elif (~counted & (iou[d] >= iou_threshold)).any():
            labels[d] = IGNORED
    fp = labels == FP
    if fp.any() and len(ignore_regions):
        inside = inside_fraction(np.asarray(xyxy)[fp], ignore_regions)
        bar = iou_threshold if region_overlap is None else region_overlap
        labels[np.flatnonzero(fp)[(inside > bar).any(1)]] = IGNORED
    return labels


def inside_fraction(xyxy: np.ndarray, regions: np.ndarray) -> np.ndarray:
    """(D, K) share of each box's area that lies inside each region (KITTI's DontCare test)."""
    box = np.asarray(xyxy, np.float64).reshape(-1, 4)
    area = ((box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1])).clip(1e-12)
    return _intersection(box, np.asarray(regions, np.float64).reshape(-1, 4)) / area[:, None]


def average_precision(tp: np.ndarray, score: np.ndarray, n_gt: int) -> float:
    """All-point AP from per-detection TP flags (IGNORED already removed) and scores.

    NaN when n_gt is 0 (the class cannot be missed, so AP is undefined)."""
    if n_gt <= 0:
        return float("nan")
    order = np.argsort(-np.asarray(score), kind="stable")
    last = _last_of_ties(np.asarray(score)[order])
    tp_cum = np.cumsum(np.asarray(tp, bool)[order])[last]
    return _envelope_area(tp_cum / n_gt, tp_cum / (last + 1))


def _last_of_ties(ranked_score: np.ndarray) -> np.ndarray:
    """Positions in a ranking (scores sorted high to low) where a run of equal scores ends:
    the only places a threshold on the score can cut it, so the only points of the curve."""
    s = np.asarray(ranked_score)
    return np.r_[np.flatnonzero(s[1:] != s[:-1]), len(s) - 1] if len(s) else np.zeros(0, int)


def _envelope_area(recall: np.ndarray, precision: np.ndarray) -> float:
    """Area under the precision envelope (the best precision at this recall or any higher
    one), recall and precision taken at each score threshold, high to low."""
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


def _frame_labels(
    detections: Sequence[Detections],
    truths: Sequence[GroundTruth],
    class_id: int,
    iou_threshold: float,
    region_overlap: float | None,
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Frame by frame, one class: its detections' TP / FP / IGNORED labels (match_frame) and
    scores, and (F,) the counted ground truth of each frame."""
    labels, scores = [], []
    n_gt = np.zeros(len(truths), np.int64)
    for f, (det, truth) in enumerate(zip(detections, truths, strict=True)):
        is_c, mine = truth.class_id == class_id, det.class_id == class_id
        n_gt[f] = int((is_c & ~truth.ignore).sum())
        label = match_frame(
            det.xyxy[mine], det.score[mine], truth.xyxy[is_c], truth.ignore[is_c],
            truth.ignore_regions, iou_threshold, region_overlap,
        )  # fmt: skip
        labels.append(label)
        scores.append(det.score[mine])
    return labels, scores, n_gt


def evaluate_ap(
    detections: Sequence[Detections],
    truths: Sequence[GroundTruth],
    names: Sequence[str],
    iou_threshold: float = 0.5,
    region_overlap: float | None = None,
) -> APResult:
    """AP per class over frames; detections[i] and truths[i] belong to the same frame."""
    if len(detections) != len(truths):
        raise ValueError(f"{len(detections)} detection frames but {len(truths)} truth frames")
    nc = len(names)
    ap = np.full(nc, np.nan)
    n_gt = np.zeros(nc, np.int64)
    n_tp = np.zeros(nc, np.int64)
    n_fp = np.zeros(nc, np.int64)
    for c in range(nc):
        labels, scores, frame_gt = _frame_labels(
            detections, truths, c, iou_threshold, region_overlap
        )
        label = np.concatenate([np.zeros(0, np.int64), *labels])
        score = np.concatenate([np.zeros(0), *scores])
        kept = label != IGNORED
        n_gt[c] = int(frame_gt.sum())
        n_tp[c] = int((label == TP).sum())
        n_fp[c] = int((label == FP).sum())
        ap[c] = average_precision(label[kept] == TP, score[kept], int(n_gt[c]))
    return APResult(tuple(names), iou_threshold, ap, n_gt, n_tp, n_fp)


def resample_frames(
    lengths: Sequence[int], n_resamples: int = 2000, block: int = 1, seed: int = 0
) -> np.ndarray | None:
    """(n_resamples, sum(lengths)) frame indices for a bootstrap of a per-frame metric, or None
    where the frames hold fewer than two blocks (one block is always the same frames: no
    interval can be read from it).

    lengths: the frames of each sequence, in order (object frames: one length, block 1).
    block > 1 draws runs of `block` consecutive frames of one sequence (a circular block
    bootstrap: a run may wrap from a sequence's last frame to its first, so every frame is
    drawn equally often): neighbouring video frames are near-copies, and resampling them one by
    one would make the interval too narrow. Each sequence keeps its length. Pass the same
    indices to every model compared, so each resample scores the same frames (a paired
    comparison, much tighter than two separate intervals).
    """
    if n_resamples < 1 or block < 1 or any(n < 0 for n in lengths):
        raise ValueError("resample_frames needs lengths >= 0, n_resamples >= 1 and block >= 1")
    if sum(-(-n // block) for n in lengths) < 2:
        return None
    rng = np.random.default_rng(seed)
    parts, offset = [], 0
    for n in lengths:
        if n:
            starts = rng.integers(0, n, size=(n_resamples, -(-n // block)))
            runs = (starts[:, :, None] + np.arange(block)) % n  # (R, blocks, block)
            parts.append(offset + runs.reshape(n_resamples, -1)[:, :n])
        offset += n
    return np.concatenate(parts, axis=1)


def resampled_ap(
    detections: Sequence[Detections],
    truths: Sequence[GroundTruth],
    indices: np.ndarray,
    iou_threshold: float = 0.5,
    region_overlap: float | None = None,
) -> np.ndarray:
    """(R,) AP of class 0 on each row of `indices` (resample_frames), NaN where a resample
    holds no counted ground truth.

    Each frame is matched once and the detections ranked once; a resample weights each
    detection by how often its frame was drawn. A detection drawn k times is k equal entries
    of the ranking, and all-point AP only reads the precision after the last of them (the
    envelope takes the highest precision at or above each recall), so the weighted cumulative
    sums give the AP of the resample exactly (read, as in average_precision, where a run of
    equal scores ends)."""
    if len(detections) != len(truths):
        raise ValueError(f"{len(detections)} detection frames but {len(truths)} truth frames")
    labels, scores, n_gt = _frame_labels(detections, truths, 0, iou_threshold, region_overlap)
    label = np.concatenate([np.zeros(0, np.int64), *labels])
    frame = np.repeat(np.arange(len(truths)), [len(x) for x in labels])
    kept = label != IGNORED
    score = np.concatenate([np.zeros(0), *scores])[kept]
    order = np.argsort(-score, kind="stable")
    hit, frame = (label[kept] == TP)[order], frame[kept][order]
    last = _last_of_ties(score[order])
    out = np.full(len(indices), np.nan)
    for r, row in enumerate(np.asarray(indices)):
        drawn = np.bincount(row, minlength=len(truths))  # (F,) times each frame is drawn
        total_gt = int(drawn @ n_gt)
        if total_gt == 0:
            continue
        weight = drawn[frame]  # a frame not drawn weighs 0: its detections add nothing
        tp_cum, n_cum = np.cumsum(weight * hit)[last], np.cumsum(weight)[last]
        some = n_cum > 0  # thresholds above every drawn detection are no point of the curve
        out[r] = _envelope_area(tp_cum[some] / total_gt, tp_cum[some] / n_cum[some])
    return out
