"""Multi-object tracking metrics: MOTA and ID switches (CLEAR MOT) and IDF1.

- CLEAR MOT (Bernardin & Stiefelhagen, 2008): per frame, a ground-truth object keeps the track
  it was matched to last if they still overlap (IoU >= threshold); the others are matched
  optimally. A match to another track than the object's previous one is an ID switch.
  MOTA = 1 - (misses + false positives + ID switches) / ground-truth boxes.
- IDF1 (Ristani et al., 2016): the one-to-one assignment of ground-truth trajectories to tracks
  that maximises the frames where the two overlap (IDTP); IDF1 = 2 IDTP / (GT boxes + track
  boxes). It rewards keeping one id per object for the whole sequence.

Written here with scipy's assignment solver: motmetrics, the usual package, calls numpy
functions removed in numpy 2.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from monodist.ap import REGION_OVERLAP, box_iou, inside_fraction


@dataclass
class MotAccumulator:
    """Feed one frame at a time with `update`; read `summary()` at the end of a sequence (or of
    several: ids are taken as given, so give each sequence its own id space)."""

    iou_threshold: float = 0.5
    n_gt: int = 0
    n_hyp: int = 0
    misses: int = 0
    false_positives: int = 0
    switches: int = 0
    matches: int = 0
    _last_match: dict = field(default_factory=dict)  # gt id -> hyp id last matched
    # per update: misses + false positives + switches, for resampled_mota
    frame_errors: list[int] = field(default_factory=list, repr=False)
    # per update: (labelled ids, scored track ids, overlapping (gt, track) pairs), for
    # resampled_idf1
    frame_ids: list[tuple[list, list, list[tuple]]] = field(default_factory=list, repr=False)

    def update(
        self,
        gt_ids: list,
        gt_xyxy: np.ndarray,
        hyp_ids: list,
        hyp_xyxy: np.ndarray,
        ignore_boxes: np.ndarray | None = None,
        ignore_regions: np.ndarray | None = None,
    ) -> None:
        """One frame. A hypothesis left unmatched is no false positive, and counts nowhere, if
        it overlaps one of `ignore_boxes` (labels of a neighbouring class, a Van for Car) by
        the IoU threshold or lies half inside one of `ignore_regions` (DontCare): the rules
        of the KITTI devkit and of `monodist.ap`, so that a tracked far car that KITTI left
        unlabelled is not scored as a false track."""
        gt_ids, hyp_ids = list(gt_ids), list(hyp_ids)
        errors_before = self.misses + self.false_positives + self.switches
        iou = box_iou(gt_xyxy, hyp_xyxy) if gt_ids and hyp_ids else np.zeros((len(gt_ids), 0))
        ok = iou >= self.iou_threshold

        pairs: dict[int, int] = {}  # gt row -> hyp column
        hyp_col = {h: j for j, h in enumerate(hyp_ids)}
        for i, g in enumerate(gt_ids):  # keep last frame's correspondences that still hold
            j = hyp_col.get(self._last_match.get(g))
            if j is not None and ok[i, j] and j not in pairs.values():
                pairs[i] = j
        free_g = [i for i in range(len(gt_ids)) if i not in pairs]
        free_h = [j for j in range(len(hyp_ids)) if j not in pairs.values()]
        if free_g and free_h:
            sub = np.where(ok[np.ix_(free_g, free_h)], iou[np.ix_(free_g, free_h)], 0.0)
            rows, cols = linear_sum_assignment(-sub)
            for r, c in zip(rows, cols, strict=True):
                if sub[r, c] >= self.iou_threshold:
                    pairs[free_g[r]] = free_h[c]
        ignored = self._ignored(hyp_xyxy, ok, ignore_boxes, ignore_regions)

        self.n_gt += len(gt_ids)
        self.n_hyp += len(hyp_ids) - len(ignored)
        scored = [h for j, h in enumerate(hyp_ids) if j not in ignored]
        overlapping = [(gt_ids[i], hyp_ids[j]) for i, j in zip(*np.nonzero(ok), strict=True)]
        self.frame_ids.append((gt_ids, scored, overlapping))
        for i, j in pairs.items():
            g, h = gt_ids[i], hyp_ids[j]
            if g in self._last_match and self._last_match[g] != h:
                self.switches += 1
            self._last_match[g] = h
        self.matches += len(pairs)
        self.misses += len(gt_ids) - len(pairs)
        self.false_positives += len(hyp_ids) - len(pairs) - len(ignored)
        errors = self.misses + self.false_positives + self.switches - errors_before
        self.frame_errors.append(errors)

    def resampled_mota(self, indices: np.ndarray) -> np.ndarray:
        """(R,) MOTA on each row of update indices (`monodist.ap.resample_frames`), NaN where a
        row holds no labelled box: a bootstrap interval of MOTA from its per-frame errors."""
        indices = np.asarray(indices)
        frame_gt = np.array([len(gt_ids) for gt_ids, _, _ in self.frame_ids], np.int64)
        n_gt = frame_gt[indices].sum(-1)
        errors = np.array(self.frame_errors, np.int64)[indices].sum(-1)
        return np.where(n_gt > 0, 1 - errors / np.maximum(n_gt, 1), np.nan)

    def resampled_idf1(self, indices: np.ndarray) -> np.ndarray:
        """(R,) IDF1 on each row of update indices, NaN where a row holds no box: each drawn
        frame's labelled boxes, track boxes and overlaps counted as often as the row draws it,
        and the trajectory assignment solved again on those counts (IDF1 of the drawn frames
        fed in one after another, exactly: its counts do not depend on the frames' order)."""
        indices = np.atleast_2d(np.asarray(indices))
        pairs = list(dict.fromkeys(pair for _, _, overlaps in self.frame_ids for pair in overlaps))
        g_index = {g: i for i, g in enumerate(dict.fromkeys(g for g, _ in pairs))}
        h_index = {h: i for i, h in enumerate(dict.fromkeys(h for _, h in pairs))}
        p_index = {pair: i for i, pair in enumerate(pairs)}
        n_frames = len(self.frame_ids)
        boxes = np.zeros(n_frames)  # labelled + scored track boxes of each frame
        overlap = np.zeros((n_frames, len(pairs)))  # frame, (gt, track) pair -> 0 / 1
        for f, (gt_ids, scored, overlapping) in enumerate(self.frame_ids):
            boxes[f] = len(gt_ids) + len(scored)
            overlap[f, [p_index[pair] for pair in overlapping]] = 1
        draws = np.zeros((len(indices), n_frames))
        np.add.at(draws, (np.arange(len(indices))[:, None], indices), 1)
        totals, counts = draws @ boxes, draws @ overlap  # (R,), (R, pairs)
        # The assignment splits into the connected groups of overlapping gt / track ids: each
        # is solved alone (a lone pair is its own answer), not one matrix of all ids.
        idtp = np.zeros(len(indices))
        for group in _connected(pairs, g_index, h_index):
            if len(group) == 1:
                idtp += counts[:, group[0]]
                continue
            # the group's gt ids as rows, its track ids as columns of a small overlap matrix
            rows = np.unique([g_index[pairs[k][0]] for k in group], return_inverse=True)[1]
            cols = np.unique([h_index[pairs[k][1]] for k in group], return_inverse=True)[1]
            matrix = np.zeros((rows.max() + 1, cols.max() + 1))
            for r in range(len(indices)):
                matrix[rows, cols] = counts[r, group]
                a, b = linear_sum_assignment(-matrix)
                idtp[r] += matrix[a, b].sum()
        return np.where(totals > 0, 2 * idtp / np.maximum(totals, 1), np.nan)

    def _ignored(
        self,
        hyp_xyxy: np.ndarray,
        ok: np.ndarray,
        ignore_boxes: np.ndarray | None,
        ignore_regions: np.ndarray | None,
    ) -> set[int]:
        """Columns of the hypotheses that overlap no labelled box (so none is matched) and an
        ignored one."""
        hyp_xyxy = np.asarray(hyp_xyxy, np.float64).reshape(-1, 4)
        alone = ~ok.any(0) if ok.size else np.ones(len(hyp_xyxy), bool)
        if not alone.any():
            return set()
        excused = np.zeros(len(hyp_xyxy), bool)
        if ignore_boxes is not None and len(ignore_boxes):
            excused |= (box_iou(ignore_boxes, hyp_xyxy) >= self.iou_threshold).any(0)
        if ignore_regions is not None and len(ignore_regions):
            excused |= (inside_fraction(hyp_xyxy, ignore_regions) > REGION_OVERLAP).any(1)
        return set(np.flatnonzero(alone & excused).tolist())

    def idf1(self) -> float:
        return float(self.resampled_idf1(np.arange(len(self.frame_ids)))[0])

    def summary(self) -> dict[str, float | int]:
        mota = (
            1 - (self.misses + self.false_positives + self.switches) / self.n_gt
            if self.n_gt
            else float("nan")
        )
        return {
            "mota": float(mota),
            "idf1": self.idf1(),
            "id_switches": self.switches,
            "n_gt": self.n_gt,
            "misses": self.misses,
            "false_positives": self.false_positives,
        }


def _connected(pairs: list[tuple], g_index: dict, h_index: dict) -> list[list[int]]:
    """Indices of `pairs` grouped by the connected components of the gt / track id graph."""
    parent = list(range(len(g_index) + len(h_index)))  # gt ids first, then track ids

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for g, h in pairs:
        parent[root(g_index[g])] = root(len(g_index) + h_index[h])
    groups: dict[int, list[int]] = defaultdict(list)
    for k, (g, _) in enumerate(pairs):
        groups[root(g_index[g])].append(k)
    return list(groups.values())
