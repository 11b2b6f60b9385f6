"""Distance intervals: the conformal fit on synthetic residuals with known noise, ordering and
monotonicity for every method, the shipped tables, a regressor without intervals, the tracker
weighing boxes by their interval, the conservative warning, eval's coverage keys and the label."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import onnx
import pytest

from monodist.annotate import box_label, distance_text
from monodist.camera import Intrinsics
from monodist.depth.interval import (
    CENTRAL_LEVELS,
    QUANTILE_LEVELS,
    IntervalCalibration,
    _conformal_quantiles,
    fields_for,
    fit,
    gaussian,
    level_columns,
    shipped,
)
from monodist.depth.learned import LearnedDistance, default_model_path
from monodist.depth.metrics import interval_metrics, reliability
from monodist.detections import Detections
from monodist.distance import available_methods, get_method
from monodist.errors import MonodistError
from monodist.evaluate import EvalConfig, evaluate
from monodist.track.tracker import Tracker
from monodist.track.warning import WarningConfig, assess

KITTI = Intrinsics(721.5, 721.5, 609.6, 172.9)
FRAME = (1242, 375)
NAMES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
DATA = Path(__file__).parent / "data"
LO, HI = level_columns(0.9)


def synthetic(n: int, rng: np.random.Generator, cut_share: float = 0.3) -> dict[str, np.ndarray]:
    """Boxes whose method believes sigma 0.1 but errs by 0.05 (whole) or, when cut, by a
    one-sided error (the truth nearer: a cut box looks farther than it is) of scale 0.4."""
    z = rng.uniform(3, 70, n)
    cut = rng.random(n) < cut_share
    sigma = np.full(n, 0.1)
    err = np.where(cut, -np.abs(rng.normal(0, 0.4, n)), rng.normal(0, 0.05, n))
    return {
        "depth": z,
        "sigma": sigma,
        "truth": z * np.exp(err),
        "cut": cut,
        "person": ~cut & False,
    }


def coverage(cal: IntervalCalibration, s: dict[str, np.ndarray], mask: np.ndarray) -> float:
    q = cal.depth_quantiles(s["depth"][mask], s["sigma"][mask], s["cut"][mask], s["person"][mask])
    t = s["truth"][mask]
    return float(np.mean((q[:, LO] <= t) & (t <= q[:, HI])))


def test_fit_reaches_nominal_coverage_per_regime_on_known_noise() -> None:
    rng = np.random.default_rng(0)
    cal = fit(**_fit_args(synthetic(20_000, rng)))
    test = synthetic(20_000, rng)
    for mask in (test["cut"], ~test["cut"], test["depth"] < 10, test["depth"] > 40):
        assert coverage(cal, test, mask) == pytest.approx(0.9, abs=0.015)
    # the Gaussian of the method's sigma is far off for both: too wide whole, too narrow cut
    naive = gaussian()
    assert coverage(naive, test, ~test["cut"]) > 0.99
    assert coverage(naive, test, test["cut"]) < 0.5
    # the cut boxes' interval lies below the point (the truth is nearer), the whole ones' about it
    q = cal.depth_quantiles([20.0, 20.0], [0.1, 0.1], [True, False], [False, False])
    assert q[0, HI] == pytest.approx(20.0, rel=0.01) and q[0, LO] < 12.0
    assert q[1, LO] == pytest.approx(20 * math.exp(-1.645 * 0.05), rel=0.03)


def _fit_args(s: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {
        "depth": s["depth"],
        "log_std": s["sigma"],
        "depth_true": s["truth"],
        "cut": s["cut"],
        "person": s["person"],
    }


def test_small_calibration_sets_cover_at_least_nominally_on_average() -> None:
    """Split conformal: over many draws of 60 calibration boxes, coverage is (n + 1 - 2 * 3) /
    (n + 1) = 0.902 on average, whatever the noise (the 3rd and 58th of 60 residuals)."""
    rng = np.random.default_rng(1)
    test = synthetic(5_000, rng, cut_share=0.0)
    covered = [
        coverage(fit(**_fit_args(synthetic(60, rng, 0.0)), min_count=40), test, ~test["cut"])
        for _ in range(200)
    ]
    assert np.mean(covered) == pytest.approx(55 / 61, abs=0.006)


def test_sparse_regimes_borrow_from_their_group() -> None:
    rng = np.random.default_rng(2)
    s = synthetic(500, rng)
    near = s["depth"] < 10
    keep = ~(near & s["cut"]) | (rng.random(len(near)) < 0.5)  # a handful of near cut boxes
    args = {k: v[keep] for k, v in _fit_args(s).items()}
    cal = fit(**args)
    assert 0 < cal.counts[0, 1, 0] < 40  # vehicle, cut, 0-10 m: too few, borrowed
    cut = args["cut"]
    r = np.log(args["depth_true"][cut] / args["depth"][cut]) / args["log_std"][cut]
    np.testing.assert_allclose(cal.quantiles[0, 1, 0], _conformal_quantiles(r))  # cut, all depths
    assert not np.allclose(cal.quantiles[0, 1, 0], cal.quantiles[0, 0, 0])


def test_quantiles_are_ordered_and_keep_the_point_inside() -> None:
    rng = np.random.default_rng(3)
    cal = fit(**_fit_args(synthetic(3_000, rng)))
    assert (np.diff(cal.quantiles, axis=-1) >= 0).all()
    n = 200
    q = cal.depth_quantiles(
        rng.uniform(1, 90, n), rng.uniform(0.01, 1.0, n), rng.random(n) < 0.5, rng.random(n) < 0.5
    )
    assert (np.diff(q, axis=1) >= 0).all()
    z = cal.depth_quantiles([25.0], [0.2], [False], [False])
    assert z[0, LO] <= 25.0 <= z[0, HI]
    # no idea (inf sigma): (0, inf); no answer (NaN): NaN
    q = cal.depth_quantiles([10.0, np.nan, 10.0], [np.inf, 0.1, np.nan], [False] * 3, [False] * 3)
    assert q[0, LO] == 0 and q[0, HI] == np.inf and np.isnan(q[1:]).all()


def test_json_round_trip_and_bad_tables() -> None:
    cal = fit(**_fit_args(synthetic(2_000, np.random.default_rng(4))), source="synthetic")
    back = IntervalCalibration.from_json(json.loads(json.dumps(cal.to_json())))
    np.testing.assert_allclose(back.quantiles, cal.quantiles, atol=1e-4)
    assert back.source == "synthetic" and back.calibrated
    with pytest.raises(MonodistError, match="not a monodist-intervals"):
        IntervalCalibration.from_json({"format": "other"})
    broken = cal.to_json() | {"quantiles": [[1, 2], [3]]}
    with pytest.raises(MonodistError, match="malformed"):
        IntervalCalibration.from_json(broken)
    with pytest.raises(MonodistError, match="needs 40"):
        fit([10.0], [0.1], [11.0], [False], [False])


def boxes() -> Detections:
    """Whole and border-cut cars near and far, a pedestrian, a box above the horizon."""
    xyxy = [
        [600, 170, 640, 200],  # far car
        [500, 150, 700, 300],  # near car
        [0, 140, 200, 374],  # cut by the left and bottom border
        [1100, 150, 1242, 250],  # cut by the right border
        [300, 150, 320, 200],  # pedestrian
        [400, 100, 430, 120],  # above the horizon (ground has no answer)
    ]
    return Detections(np.array(xyxy, np.float32), np.full(6, 0.9), [0, 0, 0, 0, 3, 0], NAMES)


@pytest.mark.parametrize("method", available_methods())
def test_every_method_orders_lo_point_hi(method: str) -> None:
    out = get_method(method)(boxes(), KITTI, FRAME)
    ok = np.isfinite(out.depth_m)
    assert ok.sum() >= 4
    assert (out.depth_lo_m[ok] <= out.depth_m[ok]).all()
    assert (out.depth_m[ok] <= out.depth_hi_m[ok]).all()
    assert (out.distance_lo_m[ok] <= out.distance_m[ok] + 1e-4).all()
    assert (out.distance_m[ok] <= out.distance_hi_m[ok] + 1e-4).all()
    q = out.data["depth_quantiles"][ok]
    assert q.shape[1] == len(QUANTILE_LEVELS) and (q[:, 1:] >= q[:, :-1]).all()
    # no depth, no interval (never a made-up one)
    assert np.isnan(out.depth_lo_m[~ok]).all() and np.isnan(out.depth_hi_m[~ok]).all()


def test_shipped_tables_are_calibrated() -> None:
    for method in ("pinhole", "ground"):
        assert shipped(method).calibrated
    learned = LearnedDistance()
    assert learned.intervals("learned").calibrated and learned.intervals("fused").calibrated


def test_cut_boxes_get_wider_intervals_than_whole_ones() -> None:
    out = get_method("fused")(boxes(), KITTI, FRAME)
    width = (out.depth_hi_m - out.depth_lo_m) / out.depth_m
    assert out.truncated.tolist()[:4] == [False, False, True, True]
    assert width[2] > 2 * width[1]  # near and cut by the bottom border vs near and whole


def test_regressor_without_intervals_falls_back_with_one_notice(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    model = onnx.load(str(default_model_path()))
    props = [(p.key, p.value) for p in model.metadata_props if p.key != "intervals"]
    del model.metadata_props[:]
    for key, value in props:
        model.metadata_props.add(key=key, value=value)
    old = tmp_path / "old_regressor.onnx"
    onnx.save(model, str(old))
    with caplog.at_level(logging.WARNING):
        method = get_method("fused", model_path=old)
        out = method(boxes(), KITTI, FRAME)
        method(boxes(), KITTI, FRAME)
    assert (
        caplog.text.count("old_regressor.onnx has no interval calibration") == 2
    )  # learned, fused
    ok = np.isfinite(out.depth_m)
    assert (out.depth_lo_m[ok] < out.depth_m[ok]).all() and (
        out.depth_hi_m[ok] > out.depth_m[ok]
    ).all()
    # the fallback is the Gaussian of the model's own std of log depth
    sigma = out.data["depth_log_std"][ok]
    np.testing.assert_allclose(
        out.depth_hi_m[ok], out.depth_m[ok] * np.exp(1.6449 * sigma), rtol=1e-3
    )


def test_interval_metrics_and_reliability() -> None:
    gt = np.array([10.0, 20.0, 30.0, 40.0])
    lo = np.array([9.0, 21.0, 25.0, np.nan])
    hi = np.array([11.0, 25.0, 35.0, np.nan])
    m = interval_metrics(lo, hi, gt)
    assert m["coverage90"] == 0.5  # the NaN interval counts as not covering
    assert m["width90_rel"] == pytest.approx(np.median([0.2, 0.2, 1 / 3, np.inf]))
    q = np.tile(np.array(QUANTILE_LEVELS) * 0 + 1, (4, 1)) * gt[:, None]
    q[:, : len(QUANTILE_LEVELS) // 2] *= 0.9  # every lower end below, every upper end at the truth
    assert set(reliability(q, gt).values()) == {1.0}
    assert list(reliability(q, gt)) == [f"{lv:g}" for lv in CENTRAL_LEVELS]


# ---------------------------------------------------------------------------------------------
# tracking and warnings


def car(depth: float, sigma: float) -> Detections:
    d = Detections(np.array([[600, 150, 660, 200]], np.float32), [0.9], [0], NAMES)
    f = fields_for([depth], [sigma], [False], [False], gaussian())
    return d.with_fields(
        depth_m=[depth], distance_m=[depth], lateral_m=[0.0], depth_lo_m=f["depth_lo_m"],
        depth_hi_m=f["depth_hi_m"], depth_std_m=f["depth_std_m"],
    )  # fmt: skip


def smoothed_after_jump(sigma_last: float) -> float:
    tracker = Tracker()
    for k in range(10):
        tracker.step(car(20.0, 0.05), 0.1 * k)
    return float(tracker.step(car(14.0, sigma_last), 1.0).data["depth_smooth_m"][0])


def test_a_wide_interval_moves_the_smoothed_depth_less() -> None:
    narrow, wide = smoothed_after_jump(0.05), smoothed_after_jump(0.6)
    assert 20.0 - wide < 0.3 * (20.0 - narrow)
    assert narrow < 19.0


def test_track_intervals_contain_their_point() -> None:
    tracker = Tracker()
    for k in range(30):  # approaching at 5 m/s from 30 m
        out = tracker.step(car(30.0 - 0.5 * k, 0.08), 0.1 * k)
    d = out.data
    assert d["depth_smooth_lo_m"][0] < d["depth_smooth_m"][0] < d["depth_smooth_hi_m"][0]
    assert d["closing_speed_std_mps"][0] > 0
    assert 0 < d["ttc_lo_s"][0] < d["ttc_s"][0]


def warning_of(ttc: float, ttc_lo: float, depth: float = 20.0, depth_lo: float = 20.0) -> tuple:
    d = car(depth, 0.1).with_data(
        track_id=np.array([1]), ttc_s=np.array([ttc]), ttc_lo_s=np.array([ttc_lo]),
        depth_smooth_m=np.array([depth]), depth_smooth_lo_m=np.array([depth_lo]),
        closing_speed_mps=np.array([2.0]),
    )  # fmt: skip
    out = assess(d, WarningConfig()).data
    return int(out["warning"][0]), bool(out["warning_uncertain"][0])


def test_warnings_take_the_conservative_side_and_say_so() -> None:
    assert warning_of(3.0, 2.5) == (1, False)  # caution on the point already
    assert warning_of(4.5, 3.5) == (1, True)  # caution only from the interval's soonest TTC
    assert warning_of(2.5, 1.5) == (2, True)  # danger only from the interval
    assert warning_of(math.nan, math.nan, depth=6.0, depth_lo=4.0) == (1, True)  # maybe too near
    assert warning_of(8.0, 6.0) == (0, False)


# ---------------------------------------------------------------------------------------------
# eval and the label


def test_eval_reports_coverage_and_reliability(tmp_path: Path) -> None:
    result = evaluate(EvalConfig(data=DATA / "kitti", gt_boxes=True))
    report = result.to_json()
    car_all = report["distance"]["Car"]["all"]
    assert 0 <= car_all["coverage90"] <= 1 and car_all["width90_rel"] > 0
    assert "coverage90" in report["distance"]["Car"]["bins"]["10-20"]
    assert "coverage90" in report["distance_euclidean"]["Car"]["all"]
    levels = report["distance_reliability"]["Car"]
    assert list(levels) == [f"{lv:g}" for lv in CENTRAL_LEVELS]
    values = [v for v in levels.values()]
    assert values == sorted(values)  # a wider nominal interval never covers less
    pytest.importorskip("matplotlib")
    from monodist.plots import write_plots

    assert (tmp_path / "reliability.png") in write_plots(result, tmp_path)


def test_label_shows_the_interval_where_it_matters() -> None:
    assert distance_text(12.3, 11.2, 13.4) == "12.3 m +-1.1"
    assert distance_text(18.0, 10.0, 30.0) == "~18 m?"  # wider than 70 % of the distance
    assert distance_text(18.0, 10.0, math.inf) == "~18 m?"
    assert distance_text(18.0) == "18.0 m"  # no interval: as before
    assert distance_text(math.nan, 1.0, 2.0) == ""
    assert box_label("car", 0.87, 12.3, 4, 3.1, 11.2, 13.4) == "#4 car 0.87 12.3 m +-1.1 TTC 3.1 s"


def test_detector_boxes_carry_their_own_noise_into_the_interval() -> None:
    """A detection's interval is wider than the same box's as a label: the box itself is off by
    a few pixels (BoxNoise, fitted for the shipped detector), most for small boxes."""
    import cv2

    from monodist.depth.interval import box_noise
    from monodist.detector import OnnxDetector, default_model_path

    noise = box_noise()
    assert noise is not None and noise.log_std(10.0) >= noise.log_std(100.0) > 0
    image = cv2.imread(str(DATA / "kitti/image_2/000001.png"))
    found = OnnxDetector(default_model_path("fp32"))(image)
    assert len(found) and (found.data["box_log_std"] > 0).all()
    labelled = found.with_data(box_log_std=np.zeros(len(found), np.float32))
    method = get_method("fused")
    wh = (image.shape[1], image.shape[0])
    det, lab = method(found, KITTI, wh), method(labelled, KITTI, wh)
    np.testing.assert_allclose(det.depth_m, lab.depth_m)  # the point does not move
    assert ((det.depth_hi_m - det.depth_lo_m) > (lab.depth_hi_m - lab.depth_lo_m)).all()
