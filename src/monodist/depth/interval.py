"""Calibrated predictive intervals for a distance method's depth, per regime, by split conformal.

Every method gives a point depth Z and a scale sigma, the std of log depth it believes in (the
class-height prior for pinhole, the geometry for ground, the regressor's own head for learned and
fused). The residual r = (log z_true - log Z) / sigma is what the interval is about: Gaussian
if the method's sigma were right, in practice skewed (a border-cut box looks farther than it is)
and too narrow or too wide depending on the regime. So the quantiles of r are measured on
labelled boxes, separately for each regime (vehicle or person / cyclist, times box cut by the
frame border or whole, times the predicted depth bin 0-10 / 10-20 / 20-40 / >40 m), and a box's
interval at central level L is

    [Z exp(sigma q_(1-L)/2), Z exp(sigma q_(1+L)/2)]

with q the regime's quantiles. The quantiles are order statistics of the calibration residuals
taken the split-conformal way (the ceil((n + 1) p)-th of n), so with exchangeable boxes each
regime's coverage is at least L. A regime with fewer than `min_count` calibration boxes borrows
the quantiles of its class group and cut flag over all depths, then of all boxes. The lower
quantiles are capped at 0 and the upper ones floored at 0, so lo <= Z <= hi always.

`QUANTILE_LEVELS` are kept for several central levels (50, 68, 80, 90 and 95 %): the shown
interval is the 90 % one, the others serve the reliability plot of `monodist eval`. Without a
calibration (a regressor written by an older `train-distance`) the fallback is the Gaussian of
the method's own sigma, flagged `calibrated=False`.

The tables are fitted on labelled boxes. A detector's boxes are a few pixels off as well, so
they carry a `BoxNoise` (measured for the shipped detector) that widens their sigma before the
quantiles apply (docs/distance-intervals.md).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from importlib import resources
from statistics import NormalDist

import numpy as np

from monodist.errors import MonodistError

FORMAT = "monodist-intervals/1"
# Probabilities of the stored quantiles: pairs (1 - L) / 2 and (1 + L) / 2 of CENTRAL_LEVELS.
CENTRAL_LEVELS: tuple[float, ...] = (0.5, 0.68, 0.8, 0.9, 0.95)
QUANTILE_LEVELS: tuple[float, ...] = tuple(
    sorted(round((1 + sign * lv) / 2, 3) for lv in CENTRAL_LEVELS for sign in (-1, 1))
)
LEVEL = 0.9  # the interval written to the CSV and drawn on frames
Z90 = NormalDist().inv_cdf((1 + LEVEL) / 2)  # half-width of a Gaussian LEVEL interval, in stds
DEPTH_EDGES_M: tuple[float, ...] = (10.0, 20.0, 40.0)  # regimes by predicted depth
CLASS_GROUPS = ("vehicle", "person")  # person: Pedestrian, Person_sitting, Cyclist
CUT_NAMES = ("whole", "cut")
_PERSONS = frozenset({"Pedestrian", "Person_sitting", "Cyclist"})
MIN_COUNT = 40
SHIPPED_FILE = "intervals.json"  # pinhole's and ground's tables, the box noise; monodist.models


def level_columns(level: float) -> tuple[int, int]:
    """Indices into QUANTILE_LEVELS of the lower and upper ends of central level `level`."""
    want = (round((1 - level) / 2, 3), round((1 + level) / 2, 3))
    if not all(p in QUANTILE_LEVELS for p in want):
        raise ValueError(f"no stored quantiles for a {level:g} interval; have {CENTRAL_LEVELS}")
    return QUANTILE_LEVELS.index(want[0]), QUANTILE_LEVELS.index(want[1])


@dataclass(frozen=True, eq=False)
class IntervalCalibration:
    """Quantiles of the normalised log residual per regime.

    quantiles: (2, 2, len(edges) + 1, len(QUANTILE_LEVELS)), indexed [CLASS_GROUPS][CUT_NAMES]
    [depth bin][p]. counts: (2, 2, len(edges) + 1) calibration boxes each regime had.
    source: what it was calibrated on, for the model card and the notices.
    """

    quantiles: np.ndarray
    counts: np.ndarray
    edges: tuple[float, ...] = DEPTH_EDGES_M
    calibrated: bool = True
    source: str = ""

    def __post_init__(self) -> None:
        shape = (len(CLASS_GROUPS), len(CUT_NAMES), len(self.edges) + 1, len(QUANTILE_LEVELS))
        q = np.asarray(self.quantiles, np.float64)
        if q.shape != shape or np.isnan(q).any() or (q[..., 1:] < q[..., :-1]).any():
            raise ValueError(f"interval quantiles must be a sorted {shape} table")
        object.__setattr__(self, "quantiles", q)
        object.__setattr__(self, "counts", np.asarray(self.counts, np.int64).reshape(shape[:3]))

    def depth_quantiles(
        self, depth: np.ndarray, log_std: np.ndarray, cut: np.ndarray, person: np.ndarray
    ) -> np.ndarray:
        """(N, len(QUANTILE_LEVELS)) depths at each stored probability, for boxes with point
        depth `depth`, std of log depth `log_std`, border cut `cut` and class group `person`.

        An infinite sigma gives (0, inf) at every level; a NaN depth or sigma gives NaN.
        """
        z = np.asarray(depth, np.float64).reshape(-1)
        sigma = np.asarray(log_std, np.float64).reshape(-1)
        g, c = (np.asarray(a, bool).reshape(-1).astype(np.int64) for a in (person, cut))
        q = self.quantiles[g, c, np.digitize(np.nan_to_num(z, nan=np.inf), self.edges)]  # (N, K)
        with np.errstate(invalid="ignore"):
            # a finite sigma stays a finite interval (Z exp(60) still fits a float32)
            scaled = np.clip(q * sigma[:, None], -60.0, 60.0)
            unbounded = np.where(np.array(QUANTILE_LEVELS) < 0.5, -np.inf, np.inf)
            scaled = np.where(np.isinf(sigma)[:, None], unbounded, scaled)
            out = z[:, None] * np.exp(scaled)
        bad = ~np.isfinite(z) | (z <= 0) | np.isnan(sigma)
        out[bad] = np.nan
        return out

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "levels": list(QUANTILE_LEVELS),
            "edges_m": list(self.edges),
            "class_groups": list(CLASS_GROUPS),
            "cut": list(CUT_NAMES),
            "quantiles": np.round(self.quantiles, 4).tolist(),
            "counts": self.counts.tolist(),
            "source": self.source,
        }

    @classmethod
    def from_json(cls, data: dict) -> IntervalCalibration:
        """The calibration of a `to_json` dict; MonodistError if it is not one this code reads."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise MonodistError(f"not a {FORMAT} interval calibration")
        if tuple(data.get("levels", ())) != QUANTILE_LEVELS:
            raise MonodistError(f"interval levels {data.get('levels')} differ from this code's")
        try:
            return cls(
                np.array(data["quantiles"], np.float64),
                np.array(data["counts"]),
                edges=tuple(float(e) for e in data["edges_m"]),
                source=str(data.get("source", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MonodistError(f"malformed interval calibration: {exc}") from None


def gaussian(source: str = "") -> IntervalCalibration:
    """The fallback: the method's own sigma taken as a Gaussian std of log depth (uncalibrated)."""
    z = np.array([NormalDist().inv_cdf(p) for p in QUANTILE_LEVELS])
    shape = (len(CLASS_GROUPS), len(CUT_NAMES), len(DEPTH_EDGES_M) + 1)
    q = np.broadcast_to(z, (*shape, len(z))).copy()
    return IntervalCalibration(q, np.zeros(shape), calibrated=False, source=source)


def _conformal_quantiles(r: np.ndarray) -> np.ndarray:
    """(len(QUANTILE_LEVELS),) the interval ends, per central level, of residuals `r` (n >= 1).

    For level L: the floor((n + 1)(1 - L) / 2)-th smallest and the ceil((n + 1)(1 + L) / 2)-th,
    the split-conformal order statistics (an index beyond the sample is -+inf: too few boxes to
    bound that tail). Where both ends fall on one side of 0 (the method is biased there, e.g.
    every border-cut box is nearer than it looks), the interval is moved to end at 0, so that
    it holds the point, and its other end is taken so that it still spans ceil((n + 1) L) of
    the residuals: coverage stays L instead of growing.
    """
    r = np.sort(r)
    n = len(r)
    k_level = len(CENTRAL_LEVELS)
    lo, hi = np.empty(k_level), np.empty(k_level)

    def at(k: int) -> float:  # the k-th smallest, 1-based; +-inf beyond the sample
        return -np.inf if k < 1 else np.inf if k > n else float(r[k - 1])

    for j, level in enumerate(CENTRAL_LEVELS):
        a, b = at(math.floor((n + 1) * (1 - level) / 2)), at(math.ceil((n + 1) * (1 + level) / 2))
        need = math.ceil((n + 1) * level)
        if b < 0:  # all of it below the point
            a, b = at(int(np.sum(r <= 0)) - need + 1), 0.0
        elif a > 0:  # all of it above
            a, b = 0.0, at(int(np.sum(r < 0)) + need)
        lo[j], hi[j] = min(a, 0.0), max(b, 0.0)
    # CENTRAL_LEVELS ascend: the lower ends, widest first, then the upper ends; a wider level
    # never gives a narrower interval
    return np.concatenate([np.minimum.accumulate(lo)[::-1], np.maximum.accumulate(hi)])


def fit(
    depth: np.ndarray,
    log_std: np.ndarray,
    depth_true: np.ndarray,
    cut: np.ndarray,
    person: np.ndarray,
    *,
    edges: tuple[float, ...] = DEPTH_EDGES_M,
    min_count: int = MIN_COUNT,
    source: str = "",
) -> IntervalCalibration:
    """Calibrate on boxes with predictions (`depth`, `log_std`), truth `depth_true`, cut flags
    and class groups (`person`: Pedestrian, Person_sitting or Cyclist).

    Boxes without a finite prediction or sigma are left out (their interval is (0, inf) or NaN
    whatever the table says).
    """
    z = np.asarray(depth, np.float64)
    sigma = np.asarray(log_std, np.float64)
    truth = np.asarray(depth_true, np.float64)
    ok = np.isfinite(z) & (z > 0) & np.isfinite(sigma) & (sigma > 0) & (truth > 0)
    if ok.sum() < min_count:
        raise MonodistError(f"{ok.sum()} usable boxes; interval calibration needs {min_count}")
    r = (np.log(truth[ok]) - np.log(z[ok])) / sigma[ok]
    g = np.asarray(person, bool)[ok]
    c = np.asarray(cut, bool)[ok]
    b = np.digitize(z[ok], edges)
    shape = (len(CLASS_GROUPS), len(CUT_NAMES), len(edges) + 1)
    counts = np.zeros(shape, np.int64)
    q = np.empty((*shape, len(QUANTILE_LEVELS)))
    pooled = _conformal_quantiles(r)
    for gi, ci in np.ndindex(shape[:2]):
        group = (g == gi) & (c == ci)
        group_q = _conformal_quantiles(r[group]) if group.sum() >= min_count else pooled
        for bi in range(shape[2]):
            sel = group & (b == bi)
            counts[gi, ci, bi] = sel.sum()
            q[gi, ci, bi] = _conformal_quantiles(r[sel]) if sel.sum() >= min_count else group_q
    return IntervalCalibration(q, counts, edges=edges, source=source)


def person_boxes(names: tuple[str, ...], class_id: np.ndarray) -> np.ndarray:
    """(N,) bool: the box's class is a person or cyclist (the second class group)."""
    from monodist.distance import kitti_class

    table = np.array([kitti_class(name) in _PERSONS for name in names], bool)
    return table[np.asarray(class_id, np.int64)] if len(table) else np.zeros(0, bool)


@functools.cache
def shipped(method: str) -> IntervalCalibration:
    """The shipped calibration of `method` ("pinhole" or "ground"); Gaussian if none ships."""
    tables = _shipped_tables()
    if method not in tables:
        return gaussian(f"{SHIPPED_FILE} has no {method} calibration")
    return IntervalCalibration.from_json(tables[method])


@dataclass(frozen=True)
class BoxNoise:
    """How much a detector's box adds to the depth error, as a std of log depth: hypot(floor,
    px / h) for a box h network-input pixels tall (its edges off by about `px` pixels, plus a
    share `floor` of its height). The tables above are fitted on labelled boxes; a detector's
    boxes are noisier (most for small, far boxes), so its boxes carry this in
    `data["box_log_std"]` and their sigma grows to hypot(sigma, box_log_std) before the
    quantiles apply."""

    floor: float
    px: float
    source: str = ""

    def log_std(self, height_px: np.ndarray) -> np.ndarray:
        return np.hypot(self.floor, self.px / np.maximum(np.asarray(height_px, np.float64), 1.0))

    def to_json(self) -> dict:
        return {"floor": self.floor, "px": self.px, "source": self.source}


def _shipped_tables() -> dict:
    path = resources.files("monodist.models").joinpath(SHIPPED_FILE)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {}


@functools.cache
def box_noise() -> BoxNoise | None:
    """The detector box noise measured for the shipped detector (None where none ships)."""
    data = _shipped_tables().get("detections")
    if data is None:
        return None
    return BoxNoise(float(data["floor"]), float(data["px"]), str(data.get("source", "")))


def fields_for(
    depth: np.ndarray,
    log_std: np.ndarray,
    cut: np.ndarray,
    person: np.ndarray,
    calibration: IntervalCalibration,
) -> dict[str, np.ndarray]:
    """The interval fields of Detections for these boxes: depth_lo_m, depth_hi_m (LEVEL) and
    depth_std_m, the std a Gaussian with that 90 % interval has in metres (what the tracker's
    depth filter weighs a box by), plus the (N, K) `depth_quantiles` for `data`."""
    quantiles = calibration.depth_quantiles(depth, log_std, cut, person)
    lo_i, hi_i = level_columns(LEVEL)
    lo, hi = quantiles[:, lo_i], quantiles[:, hi_i]
    z = np.asarray(depth, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        std = z * np.log(hi / lo) / (2 * Z90)
    return {"depth_lo_m": lo, "depth_hi_m": hi, "depth_std_m": std, "quantiles": quantiles}
