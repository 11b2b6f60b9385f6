"""Detections made from labelled tracks, with controlled noise: the tracker's test harness.

`noisy_detections` turns one frame's labelled boxes into what a detector might report: each box
jittered (centre and size moved by a normal fraction of its size), some dropped, false positives
added at random places with low-to-middling scores. The random generator is passed in, so a
seed gives the same frames every time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from monodist.detections import Detections


@dataclass(frozen=True)
class Noise:
    jitter: float = 0.05  # std of centre and size changes, as a fraction of the box size
    drop: float = 0.10  # probability a labelled box is missed
    false_positives: float = 0.05  # expected false boxes per labelled box
    score_range: tuple[float, float] = (0.5, 1.0)  # scores of true boxes
    fp_score_range: tuple[float, float] = (0.1, 0.7)


def noisy_detections(
    xyxy: np.ndarray,
    class_id: np.ndarray,
    names: tuple[str, ...],
    frame_wh: tuple[int, int],
    noise: Noise,
    rng: np.random.Generator,
) -> tuple[Detections, np.ndarray]:
    """(detections, source) where source[i] is the labelled box a detection came from, -1 for a
    false positive. Boxes stay inside the frame."""
    xyxy = np.asarray(xyxy, np.float64).reshape(-1, 4)
    n = len(xyxy)
    keep = rng.random(n) >= noise.drop
    boxes, cls = xyxy[keep], np.asarray(class_id)[keep]
    source = np.flatnonzero(keep)
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    cx = (boxes[:, 0] + boxes[:, 2]) / 2 + rng.normal(0, noise.jitter, len(boxes)) * w
    cy = (boxes[:, 1] + boxes[:, 3]) / 2 + rng.normal(0, noise.jitter, len(boxes)) * h
    w = w * np.exp(rng.normal(0, noise.jitter, len(boxes)))
    h = h * np.exp(rng.normal(0, noise.jitter, len(boxes)))
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    scores = rng.uniform(*noise.score_range, len(boxes))

    n_fp = rng.poisson(noise.false_positives * n)
    W, H = frame_wh
    fw = rng.uniform(20, 200, n_fp)
    fh = fw * rng.uniform(0.5, 1.2, n_fp)
    fx = rng.uniform(0, W, n_fp)
    fy = rng.uniform(H * 0.3, H, n_fp)
    fp = np.stack([fx - fw / 2, fy - fh / 2, fx + fw / 2, fy + fh / 2], axis=1)
    fp_cls = rng.integers(0, len(names), n_fp) if n_fp else np.zeros(0, np.int64)

    all_boxes = np.concatenate([boxes, fp]).reshape(-1, 4)
    all_boxes[:, [0, 2]] = all_boxes[:, [0, 2]].clip(0, W - 1)
    all_boxes[:, [1, 3]] = all_boxes[:, [1, 3]].clip(0, H - 1)
    valid = (all_boxes[:, 2] - all_boxes[:, 0] >= 2) & (all_boxes[:, 3] - all_boxes[:, 1] >= 2)
    dets = Detections(
        xyxy=all_boxes[valid].astype(np.float32),
        score=np.concatenate([scores, rng.uniform(*noise.fp_score_range, n_fp)])[valid],
        class_id=np.concatenate([cls, fp_cls]).astype(np.int64)[valid],
        names=names,
    )
    return dets, np.concatenate([source, np.full(n_fp, -1)])[valid]
