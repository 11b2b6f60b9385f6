"""Depth-estimation metrics as the monocular-depth literature reports them (Eigen et al. 2014).

abs_rel = mean |d - d*| / d*, sq_rel = mean (d - d*)^2 / d*, rmse = sqrt mean (d - d*)^2,
rmse_log = sqrt mean (log d - log d*)^2, mae = mean |d - d*|, delta_k = share of
max(d / d*, d* / d) < 1.25^k; d the prediction, d* the ground truth, in metres.

Predictions are clipped to [min_depth, max_depth] first, the usual KITTI convention; a missing
answer (NaN, inf, <= 0: e.g. the ground method above the horizon) counts as max_depth, so a
method is charged for the boxes it cannot range instead of being scored on the easy ones only.
`n_invalid` says how many there were.

With a method's 90 % interval (lo, hi) beside the point, `interval_metrics` adds coverage90, the
share of true depths inside [lo, hi], and width90_rel, the median of (hi - lo) / d*; a box
without an interval (NaN) counts as not covered and as infinitely wide, the same charge.
`reliability` gives the observed coverage at several nominal levels from the quantile table of
`monodist.depth.interval`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

DEFAULT_BINS: tuple[tuple[float, float], ...] = ((0, 10), (10, 20), (20, 40), (40, 80))
METRIC_KEYS = (
    "abs_rel",
    "sq_rel",
    "rmse",
    "rmse_log",
    "mae",
    "delta1",
    "delta2",
    "delta3",
)


def depth_metrics(
    pred: np.ndarray, gt: np.ndarray, min_depth: float = 1e-3, max_depth: float = 80.0
) -> dict[str, float | int | None]:
    """Metrics of predictions `pred` against ground truth `gt` (both (N,), metres, gt > 0).

    Returns n, n_invalid and METRIC_KEYS as plain floats; with n == 0 the metrics are None, so
    the dict is JSON-safe either way.
    """
    pred = np.asarray(pred, dtype=np.float64).reshape(-1)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1)
    if pred.shape != gt.shape:
        raise ValueError(f"pred has {pred.size} values, gt has {gt.size}")
    if (gt <= 0).any() or not np.isfinite(gt).all():
        raise ValueError("ground-truth depths must be finite and > 0")
    n = int(gt.size)
    invalid = ~np.isfinite(pred) | (pred <= 0)
    result: dict[str, float | int | None] = {"n": n, "n_invalid": int(invalid.sum())}
    if n == 0:
        return result | dict.fromkeys(METRIC_KEYS)
    d = np.clip(np.where(invalid, max_depth, pred), min_depth, max_depth)
    err = d - gt
    ratio = np.maximum(d / gt, gt / d)
    values = {
        "abs_rel": np.mean(np.abs(err) / gt),
        "sq_rel": np.mean(err**2 / gt),
        "rmse": np.sqrt(np.mean(err**2)),
        "rmse_log": np.sqrt(np.mean((np.log(d) - np.log(gt)) ** 2)),
        "mae": np.mean(np.abs(err)),
        "delta1": np.mean(ratio < 1.25),
        "delta2": np.mean(ratio < 1.25**2),
        "delta3": np.mean(ratio < 1.25**3),
    }
    return result | {k: float(v) for k, v in values.items()}


def interval_metrics(lo: np.ndarray, hi: np.ndarray, gt: np.ndarray) -> dict[str, float | None]:
    """coverage90 and width90_rel of intervals [lo, hi] against ground truth gt (all (N,))."""
    lo, hi, gt = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (lo, hi, gt))
    if not len(gt):
        return {"coverage90": None, "width90_rel": None}
    known = ~(np.isnan(lo) | np.isnan(hi))
    inside = known & (lo <= gt) & (gt <= hi)
    with np.errstate(invalid="ignore"):
        width = np.where(known, (hi - lo) / gt, np.inf)
    return {"coverage90": float(inside.mean()), "width90_rel": float(np.median(width))}


def reliability(
    quantiles: np.ndarray, gt: np.ndarray, levels: Sequence[float] | None = None
) -> dict[str, float | None]:
    """{"0.5": observed coverage, ...} of the central intervals of `quantiles` (N, K), the depths
    at `monodist.depth.interval.QUANTILE_LEVELS`, at each nominal level."""
    from monodist.depth.interval import CENTRAL_LEVELS, QUANTILE_LEVELS, level_columns

    gt = np.asarray(gt, dtype=np.float64).reshape(-1)
    q = np.asarray(quantiles, dtype=np.float64).reshape(len(gt), len(QUANTILE_LEVELS))
    out: dict[str, float | None] = {}
    for level in levels or CENTRAL_LEVELS:
        i, j = level_columns(level)
        inside = (q[:, i] <= gt) & (gt <= q[:, j])  # NaN compares False: not covered
        out[f"{level:g}"] = float(inside.mean()) if len(gt) else None
    return out


def _bin_name(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}"


def binned_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    bins: Sequence[tuple[float, float]] = DEFAULT_BINS,
    max_depth: float = 80.0,
    extra_above: float | None = 20.0,
    interval: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, dict]:
    """depth_metrics over all objects with 0 < gt <= max_depth and per ground-truth bin.

    Bins are half-open (lo, hi]; `extra_above` adds a ">lo" bin up to max_depth (the paper
    reports 0-10, 10-20 and >20 m). Returns {"all": {...}, "bins": {"0-10": {...}, ...}}; an
    empty bin has n 0 and None metrics. With `interval` (lo, hi), each entry also has the
    `interval_metrics`.
    """
    pred = np.asarray(pred, dtype=np.float64).reshape(-1)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1)
    if pred.shape != gt.shape:
        raise ValueError(f"pred has {pred.size} values, gt has {gt.size}")
    keep = (gt > 0) & (gt <= max_depth)
    pred, gt = pred[keep], gt[keep]
    lo, hi = (
        (np.asarray(a, np.float64).reshape(-1)[keep] for a in interval)
        if interval
        else (None, None)
    )

    def metrics(sel: np.ndarray | slice) -> dict:
        out = depth_metrics(pred[sel], gt[sel], max_depth=max_depth)
        return out if lo is None else out | interval_metrics(lo[sel], hi[sel], gt[sel])

    ranges = [(_bin_name(a, b), a, b) for a, b in bins]
    if extra_above is not None:
        ranges.append((f">{extra_above:g}", extra_above, max_depth))
    per_bin = {name: metrics((gt > a) & (gt <= b)) for name, a, b in ranges}
    return {"all": metrics(slice(None)), "bins": per_bin}
