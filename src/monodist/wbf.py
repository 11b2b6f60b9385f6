"""Weighted boxes fusion (Solovyev et al., 2021) in numpy: teacher ensembles, flip TTA.

NMS keeps one teacher's box and throws the others away; WBF averages the boxes that several
teachers put on the same object, weighted by their confidence, so the fused box is better than any
single teacher's, and its score says how many teachers agreed. Written here rather than taken from
the `ensemble-boxes` package because that package (1.0.9, last released 2022) pulls in pandas and
numba for some 60 lines of numpy, and numba lags behind new numpy releases.

Semantics follow the reference implementation's `conf_type="avg"`: boxes are visited in order of
weighted score; a box joins the cluster of the same label whose fused box it overlaps most (IoU >
iou_thr), else it starts a new cluster; the fused box is the score-weighted mean of its members.
The fused score is sum over models of weight * (that model's best score in the cluster) divided
by the sum of all weights, so a box found by one of five equally weighted models at 0.9 scores
0.18. (The reference averages every member box; counting each model once is the same when each
model gives one box per object, and cannot exceed 1 when a model gives two.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def _iou_one(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    lt = np.maximum(box[:2], boxes[:, :2])
    rb = np.minimum(box[2:], boxes[:, 2:])
    inter = np.clip(rb - lt, 0, None).prod(axis=1)
    area = np.clip(box[2:] - box[:2], 0, None).prod()
    areas = np.clip(boxes[:, 2:] - boxes[:, :2], 0, None).prod(axis=1)
    return inter / np.maximum(area + areas - inter, 1e-9)


@dataclass(frozen=True)
class FusedBoxes:
    """M fused boxes. members[i]: indices of the input boxes (models concatenated in order)."""

    xyxy: np.ndarray  # (M, 4) float32
    score: np.ndarray  # (M,) float32 in [0, 1]
    label: np.ndarray  # (M,) int64
    n_models: np.ndarray  # (M,) int64, distinct models with a box in the cluster
    members: tuple[np.ndarray, ...]

    def __len__(self) -> int:
        return len(self.xyxy)


def weighted_boxes_fusion(
    boxes: Sequence[np.ndarray],
    scores: Sequence[np.ndarray],
    labels: Sequence[np.ndarray],
    weights: Sequence[float] | None = None,
    iou_thr: float = 0.55,
    skip_thr: float = 0.0,
) -> FusedBoxes:
    """Fuse per-model boxes (any consistent units, xyxy) into one list, sorted by fused score."""
    n_models = len(boxes)
    if not (len(scores) == len(labels) == n_models):
        raise ValueError("boxes, scores and labels need one entry per model")
    w = np.ones(n_models) if weights is None else np.asarray(weights, dtype=np.float64)
    if len(w) != n_models or (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"need {n_models} non-negative weights with a positive sum, got {w}")

    all_boxes = np.concatenate([np.asarray(b, np.float64).reshape(-1, 4) for b in boxes])
    all_scores = np.concatenate([np.asarray(s, np.float64).reshape(-1) for s in scores])
    all_labels = np.concatenate([np.asarray(c, np.int64).reshape(-1) for c in labels])
    model = np.concatenate([np.full(len(np.reshape(s, -1)), m) for m, s in enumerate(scores)])
    model = model.astype(np.int64)
    weighted = all_scores * w[model]

    visit = np.argsort(-weighted, kind="stable")
    visit = visit[all_scores[visit] >= skip_thr]
    position = np.empty(len(all_boxes), np.int64)
    position[visit] = np.arange(len(visit))
    # Boxes of different labels never meet, so each label is clustered on its own, in visiting
    # order. A cluster's box is the running sum of weight * box over the running sum of weight.
    cluster_of = np.full(len(all_boxes), -1, np.int64)
    fused_parts, label_parts, first_parts = [], [], []
    n_clusters = 0
    for label in np.unique(all_labels[visit]):
        members = visit[all_labels[visit] == label]
        fused = np.zeros((len(members), 4))  # rows :k are the clusters' current boxes
        box_sum = np.zeros((len(members), 4))
        weight_sum = np.zeros(len(members))
        first = np.zeros(len(members), np.int64)  # visiting position of a cluster's first box
        k = 0
        for i in members:
            best = -1
            if k:
                iou = _iou_one(all_boxes[i], fused[:k])
                best = int(iou.argmax())
                if iou[best] <= iou_thr:
                    best = -1
            if best < 0:  # a new cluster, at the box itself
                best, k = k, k + 1
                first[best], fused[best] = position[i], all_boxes[i]
                box_sum[best], weight_sum[best] = weighted[i] * all_boxes[i], weighted[i]
            else:  # the box joins: the cluster's box moves to the new weighted mean
                box_sum[best] += weighted[i] * all_boxes[i]
                weight_sum[best] += weighted[i]
                fused[best] = box_sum[best] / max(weight_sum[best], 1e-12)
            cluster_of[i] = n_clusters + best
        fused_parts.append(fused[:k])
        label_parts.append(np.full(k, label, np.int64))
        first_parts.append(first[:k])
        n_clusters += k
    fused = np.concatenate([np.zeros((0, 4)), *fused_parts])
    fused_label = np.concatenate([np.zeros(0, np.int64), *label_parts])
    started = np.concatenate([np.zeros(0, np.int64), *first_parts])

    # each model counts once per cluster, with its best score there
    best_score = np.zeros((n_clusters, n_models))
    present = np.zeros((n_clusters, n_models), bool)
    np.maximum.at(best_score, (cluster_of[visit], model[visit]), all_scores[visit])
    present[cluster_of[visit], model[visit]] = True
    score = (best_score * w).sum(axis=1) / w.sum()
    # sorted by fused score; ties keep the order in which the clusters were started
    order = np.lexsort((started, -score))
    members_sorted = visit[np.argsort(cluster_of[visit], kind="stable")]
    bounds = np.cumsum(np.bincount(cluster_of[visit], minlength=n_clusters))[:-1]
    members_of = np.split(members_sorted, bounds)
    return FusedBoxes(
        xyxy=fused[order].astype(np.float32),
        score=score[order].astype(np.float32),
        label=fused_label[order],
        n_models=present.sum(axis=1)[order],
        members=tuple(members_of[k] for k in order),
    )
