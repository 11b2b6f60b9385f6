"""The tracker's matcher: the best total IoU over gated pairs (checked against scipy's solver on
random matrices, which it replaced in the tracker), and a tracking run that never imports
scipy (its import was a 0.5-0.8 s stall on a video's second frame)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from monodist.track.assignment import max_iou_matching


def best_total(iou: np.ndarray, gate: float) -> float:
    weight = np.where(iou >= gate, iou, 0.0)
    if not weight.size:
        return 0.0
    rows, cols = linear_sum_assignment(-weight)
    return float(weight[rows, cols].sum())


@pytest.mark.parametrize("density", [0.1, 0.4, 1.0])
def test_matches_scipy_on_random_matrices(density: float) -> None:
    rng = np.random.default_rng(7)
    for _ in range(400):
        shape = tuple(rng.integers(0, 9, 2))
        iou = np.where(rng.random(shape) < density, rng.random(shape), 0.0)
        rows, cols = max_iou_matching(iou, 0.3)
        assert np.all(np.diff(rows) > 0)  # one pair per row, sorted by row
        assert len(set(cols.tolist())) == len(cols)  # one pair per column
        assert np.all(iou[rows, cols] >= 0.3)
        assert iou[rows, cols].sum() == pytest.approx(best_total(iou, 0.3), abs=1e-9)


def test_ties_and_whole_numbers() -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        iou = rng.integers(0, 3, tuple(rng.integers(1, 7, 2))) / 2  # 0, 0.5, 1: many ties
        rows, cols = max_iou_matching(iou, 0.5)
        assert iou[rows, cols].sum() == pytest.approx(best_total(iou, 0.5))


def test_a_pair_under_the_gate_never_costs_one_above_it() -> None:
    # track 0 fits box 0 (0.5) and box 1 (0.25, under the gate); track 1 fits box 0 (0.3).
    # A full assignment takes 0-1 and 1-0 (0.55 in all) and then drops 0-1: one match.
    iou = np.array([[0.5, 0.25], [0.3, 0.0]])
    rows, cols = max_iou_matching(iou, 0.3)
    assert rows.tolist() == [0] and cols.tolist() == [0]


def test_empty_and_no_overlap() -> None:
    for iou in (np.zeros((0, 3)), np.zeros((2, 0)), np.zeros((3, 3))):
        rows, cols = max_iou_matching(iou, 0.3)
        assert len(rows) == len(cols) == 0


def test_tracking_does_not_import_scipy() -> None:
    code = """
import sys
import numpy as np
from monodist.detections import Detections
from monodist.track.tracker import Tracker
tracker = Tracker()
for k in range(5):
    x = 100.0 + 5 * k
    boxes = np.array([[x, 100, x + 40, 140], [x + 30, 100, x + 70, 140]], np.float32)
    dets = Detections(xyxy=boxes, score=np.array([0.9, 0.8]), class_id=np.zeros(2, np.int64),
                      names=("Car",))
    out = tracker.step(dets, k / 10)
assert (out.data["track_id"] >= 0).sum() == 2, out.data["track_id"]
print("scipy" in sys.modules)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"
