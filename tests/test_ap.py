"""Average precision on small cases whose value can be worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from monodist.ap import (
    GroundTruth,
    average_precision,
    box_iou,
    evaluate_ap,
    resample_frames,
    resampled_ap,
)
from monodist.detections import Detections

NAMES = ("Car", "Pedestrian")
CAR_A = [100.0, 100.0, 200.0, 160.0]
CAR_B = [400.0, 120.0, 480.0, 180.0]


def dets(boxes: list[list[float]], scores: list[float], classes: list[int]) -> Detections:
    return Detections(np.array(boxes).reshape(-1, 4), np.array(scores), np.array(classes), NAMES)


def test_box_iou() -> None:
    iou = box_iou(
        np.array([[0, 0, 10, 10]]), np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]])
    )
    np.testing.assert_allclose(iou, [[1.0, 1 / 3, 0.0]])


def test_perfect_detections_give_ap_one() -> None:
    truths = [
        GroundTruth(np.array([CAR_A, CAR_B]), np.array([0, 0])),
        GroundTruth(np.array([CAR_A]), np.array([1])),
    ]
    result = evaluate_ap(
        [dets([CAR_A, CAR_B], [0.9, 0.8], [0, 0]), dets([CAR_A], [0.7], [1])], truths, NAMES
    )
    assert result.ap.tolist() == [1.0, 1.0] and result.map == 1.0
    assert result.n_gt.tolist() == [2, 1] and result.n_fp.tolist() == [0, 0]
    assert result.as_dict() == {"mAP50": 1.0, "AP50/Car": 1.0, "AP50/Pedestrian": 1.0}


def test_shifted_box_below_iou_threshold_scores_zero() -> None:
    shifted = [150.0, 100.0, 250.0, 160.0]  # IoU with CAR_A = 50 / 150 = 1/3
    result = evaluate_ap([dets([shifted], [0.9], [0])], [GroundTruth([CAR_A], [0])], NAMES)
    assert result.ap[0] == 0.0 and result.n_fp[0] == 1
    assert math.isnan(result.ap[1]) and result.map == 0.0  # no Pedestrian: not in the mean
    relaxed = evaluate_ap([dets([shifted], [0.9], [0])], [GroundTruth([CAR_A], [0])], NAMES, 0.3)
    assert relaxed.ap[0] == 1.0


def test_missing_half_the_boxes_gives_half() -> None:
    truth = GroundTruth(np.array([CAR_A, CAR_B]), np.array([0, 0]))
    result = evaluate_ap([dets([CAR_A], [0.9], [0])], [truth], NAMES)
    assert result.ap[0] == pytest.approx(0.5, abs=1e-12)


def test_all_point_interpolation_by_hand() -> None:
    # Ranked: TP (0.9), FP (0.8), TP (0.7) over 2 boxes: precision 1 up to recall 0.5, then the
    # envelope is 2/3 up to recall 1, so AP = 0.5 * 1 + 0.5 * 2/3.
    far = [700.0, 100.0, 760.0, 150.0]
    truth = GroundTruth(np.array([CAR_A, CAR_B]), np.array([0, 0]))
    result = evaluate_ap([dets([CAR_A, far, CAR_B], [0.9, 0.8, 0.7], [0, 0, 0])], [truth], NAMES)
    assert result.ap[0] == pytest.approx(0.5 + 0.5 * 2 / 3, abs=1e-12)
    assert average_precision(np.array([True, False, True]), np.array([0.9, 0.8, 0.7]), 2) == (
        pytest.approx(5 / 6)
    )


def test_duplicate_detection_is_a_false_positive() -> None:
    result = evaluate_ap(
        [dets([CAR_A, CAR_A], [0.9, 0.8], [0, 0])], [GroundTruth([CAR_A], [0])], NAMES
    )
    assert result.n_tp[0] == 1 and result.n_fp[0] == 1 and result.ap[0] == 1.0


def test_false_positive_inside_dontcare_is_not_counted() -> None:
    region = [380.0, 100.0, 500.0, 200.0]
    inside = [400.0, 120.0, 480.0, 180.0]
    detections = [dets([inside, CAR_A], [0.95, 0.6], [0, 0])]  # the stray box ranks first
    without = evaluate_ap(detections, [GroundTruth([CAR_A], [0])], NAMES)
    assert without.ap[0] == pytest.approx(0.5) and without.n_fp[0] == 1
    with_region = evaluate_ap(
        detections, [GroundTruth([CAR_A], [0], ignore_regions=[region])], NAMES
    )
    assert with_region.ap[0] == 1.0 and with_region.n_fp[0] == 0


def test_dontcare_excuses_by_the_metrics_own_threshold() -> None:
    # KITTI devkit: a false positive is excused where more than MIN_OVERLAP of it (the IoU bar
    # of the metric, 0.7 for AP70) lies inside a DontCare region
    region = [400.0, 100.0, 500.0, 200.0]
    stray = [340.0, 120.0, 440.0, 180.0]  # 40 % of it inside
    half_in = [350.0, 120.0, 450.0, 180.0]  # 50 % inside: not more than 0.5
    most_in = [370.0, 120.0, 470.0, 180.0]  # 70 % inside: not more than 0.7
    truth = [GroundTruth([CAR_A], [0], ignore_regions=[region])]
    for box, ap50, ap70 in ((stray, 0.5, 0.5), (half_in, 0.5, 0.5), (most_in, 1.0, 0.5)):
        detections = [dets([box, CAR_A], [0.95, 0.6], [0, 0])]  # the stray box ranks first
        assert evaluate_ap(detections, truth, NAMES, 0.5).ap[0] == pytest.approx(ap50)
        assert evaluate_ap(detections, truth, NAMES, 0.7).ap[0] == pytest.approx(ap70)
    lenient = evaluate_ap(detections, truth, NAMES, 0.7, region_overlap=0.5)
    assert lenient.ap[0] == 1.0


def test_equal_scores_do_not_make_ap_depend_on_frame_order() -> None:
    # a true and a false positive of the same score: one threshold takes both (precision 1/2),
    # whichever frame comes first
    far = [700.0, 100.0, 760.0, 150.0]
    hit, miss = dets([CAR_A], [0.8], [0]), dets([far], [0.8], [0])
    truth = GroundTruth([CAR_A], [0])
    empty = GroundTruth(np.zeros((0, 4)), [])
    first = evaluate_ap([hit, miss], [truth, empty], NAMES).ap[0]
    second = evaluate_ap([miss, hit], [empty, truth], NAMES).ap[0]
    assert first == second == pytest.approx(0.5)
    both = np.array([[0, 1], [1, 0]])
    np.testing.assert_allclose(resampled_ap([hit, miss], [truth, empty], both), [0.5, 0.5])
    assert average_precision(np.array([True, False]), np.array([0.8, 0.8]), 1) == 0.5


def test_ignored_truth_is_neither_missed_nor_a_false_positive() -> None:
    truth = GroundTruth(np.array([CAR_A, CAR_B]), np.array([0, 0]), ignore=np.array([False, True]))
    missed_ignored = evaluate_ap([dets([CAR_A], [0.9], [0])], [truth], NAMES)
    assert missed_ignored.ap[0] == 1.0 and missed_ignored.n_gt[0] == 1
    found_ignored = evaluate_ap([dets([CAR_B, CAR_A], [0.95, 0.9], [0, 0])], [truth], NAMES)
    assert found_ignored.ap[0] == 1.0 and found_ignored.n_fp[0] == 0


def test_wrong_class_does_not_match() -> None:
    result = evaluate_ap([dets([CAR_A], [0.9], [1])], [GroundTruth([CAR_A], [0])], NAMES)
    assert result.ap[0] == 0.0 and result.n_fp[1] == 1


def _frames(rng: np.random.Generator, n: int) -> tuple[list[Detections], list[GroundTruth]]:
    """n frames of one car class: two labelled cars, jittered detections and a stray box."""
    detections, truths = [], []
    for _ in range(n):
        truth = np.array([CAR_A, CAR_B]) + rng.uniform(-50, 50, (2, 1))
        boxes = np.concatenate([truth + rng.normal(0, 8, (2, 4)), [[700, 50, 760, 90]]])
        detections.append(dets(boxes.tolist(), rng.uniform(0.1, 1, 3).tolist(), [0, 0, 0]))
        truths.append(GroundTruth(truth, np.zeros(2)))
    return detections, truths


def test_resampled_ap_on_the_frames_themselves_is_the_ap() -> None:
    detections, truths = _frames(np.random.default_rng(0), 12)
    whole = evaluate_ap(detections, truths, NAMES[:1], iou_threshold=0.7).ap[0]
    once = np.arange(12)[None]
    assert resampled_ap(detections, truths, once, iou_threshold=0.7)[0] == pytest.approx(whole)
    shuffled = np.random.default_rng(1).permutation(12)[None]  # the order of frames is no matter
    assert resampled_ap(detections, truths, shuffled, iou_threshold=0.7)[0] == pytest.approx(whole)
    samples = resampled_ap(detections, truths, resample_frames([12], 300), iou_threshold=0.7)
    assert samples.shape == (300,) and samples.std() > 0
    assert np.percentile(samples, 2.5) < whole < np.percentile(samples, 97.5)


def test_resampled_ap_weights_a_frame_drawn_twice_as_two_copies() -> None:
    detections, truths = _frames(np.random.default_rng(2), 6)
    rows = np.array([[0, 0, 3, 5, 5, 5], [1, 2, 2, 4, 4, 0]])
    for row, got in zip(rows, resampled_ap(detections, truths, rows), strict=True):
        copies = [detections[f] for f in row], [truths[f] for f in row]
        assert got == pytest.approx(evaluate_ap(*copies, NAMES[:1]).ap[0])


def test_resample_frames_draws_blocks_within_each_sequence_and_every_frame_alike() -> None:
    rows = resample_frames([23, 17], 400, block=5, seed=3)
    assert rows.shape == (400, 40)
    assert (rows[:, :23] < 23).all() and (rows[:, 23:] >= 23).all()  # no block spans two
    steps = np.diff(rows[:, :20].reshape(400, 4, 5), axis=2)
    assert np.isin(steps, [1, -22]).all()  # consecutive frames, wrapping to the first
    drawn = np.bincount(rows.ravel(), minlength=40) / 400
    assert drawn.min() > 0.8 and drawn.max() < 1.2  # the first and last frames too
    assert (resample_frames([23, 17], 400, block=5, seed=3) == rows).all()  # same seed
    assert resample_frames([9], 10, block=10) is None  # one block: the same frames every time
    assert resample_frames([1], 10) is None
    with pytest.raises(ValueError):
        resample_frames([5], 0)
