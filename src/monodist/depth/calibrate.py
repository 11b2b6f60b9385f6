"""Fit the distance methods' interval calibrations on labelled boxes, and store them.

The figures must come from drives that neither the regressor nor the calibration saw. The
regressor holds out a share of the recording drives (`is_holdout`, in its metadata); those are
halved once more by a stable hash of the drive name (`calibration_drives`): the test half is
kept for the figures only, and the intervals are calibrated on all other drives (the
regressor's training drives and the calibration half). pinhole and ground fit nothing on any
drive; learned's residuals on its training drives are in-sample, which a cross-fit over the two
held-out halves showed costs less than calibrating on the ten held-out drives alone
(docs/distance-intervals.md). All four methods are judged on the same boxes.

Where the tables live: pinhole's and ground's in `monodist/models/intervals.json` (they do not
depend on any model file), learned's and fused's in the regressor's ONNX metadata ("intervals"),
because they describe that regressor's errors and must travel with it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from monodist.camera import Intrinsics
from monodist.depth.dataset import LabelBoxes
from monodist.depth.features import CLASSES
from monodist.depth.interval import MIN_COUNT, IntervalCalibration, fit, person_boxes
from monodist.detections import Detections
from monodist.distance import DistanceMethod
from monodist.metadata import read_props, write_props


def calibration_drives(drives: np.ndarray) -> np.ndarray:
    """(N,) bool: the box's drive is in the calibration half (of whatever drives are given).

    SHA-256 of the drive name, not `drive_hash` with another seed: CRC-32 is affine, so for
    names of one length crc32("1:" + d) is crc32("0:" + d) XOR a constant, and the drives the
    regressor held out (hash < 0.2) would all land on the same side.
    """
    unique, inverse = np.unique(np.asarray(drives, dtype=str), return_inverse=True)
    digest = [hashlib.sha256(f"calibration:{d}".encode()).digest()[:4] for d in unique]
    u = np.array([int.from_bytes(b, "big") / 2**32 for b in digest])
    return (u < 0.5)[inverse.reshape(-1)] if len(unique) else np.zeros(0, bool)


def box_outputs(
    boxes: LabelBoxes, methods: Mapping[str, DistanceMethod]
) -> dict[str, dict[str, np.ndarray]]:
    """Each method's fields for every box, each frame run as one Detections (as `detect` does).

    Per method: depth, log_std (its std of log depth), std (depth_std_m), cut
    (border-truncated), lo, hi (90 %) and quantiles (N, K), in the order of `boxes`.
    """
    n = len(boxes)
    out: dict[str, dict[str, np.ndarray]] = {}
    frames = boxes.frame.astype(str)
    for frame in np.unique(frames):
        idx = np.nonzero(frames == frame)[0]
        b = boxes[idx]
        k = Intrinsics(b.fx[0], b.fy[0], b.cx[0], b.cy[0], source=frame)
        wh = (int(b.frame_w[0]), int(b.frame_h[0]))
        dets = Detections(b.xyxy, np.ones(len(b)), b.cls, CLASSES)
        for name, method in methods.items():
            r = method(dets, k, wh)
            fields = {
                "depth": r.depth_m,
                "log_std": r.data["depth_log_std"],
                "std": r.depth_std_m,
                "cut": r.truncated,
                "lo": r.depth_lo_m,
                "hi": r.depth_hi_m,
                "quantiles": r.data["depth_quantiles"],
            }
            if name not in out:
                out[name] = {key: np.full((n, *v.shape[1:]), np.nan) for key, v in fields.items()}
            for key, value in fields.items():
                out[name][key][idx] = value
    for fields in out.values():
        fields["cut"] = fields["cut"].astype(bool)
    return out


def fit_methods(
    boxes: LabelBoxes,
    methods: Mapping[str, DistanceMethod],
    source: str,
    min_count: int = MIN_COUNT,
) -> dict[str, IntervalCalibration]:
    """One calibration per method, fitted on all of `boxes` (pass calibration drives only)."""
    outputs = box_outputs(boxes, methods)
    person = person_boxes(CLASSES, boxes.cls)
    truth = boxes.depth_m
    return {
        name: fit(
            o["depth"], o["log_std"], truth, o["cut"], person, min_count=min_count, source=source
        )
        for name, o in outputs.items()
    }


def write_model_intervals(path: Path, tables: Mapping[str, IntervalCalibration]) -> None:
    """Store `tables` as the "intervals" metadata of the regressor ONNX at `path` (in place;
    the graph and weights are unchanged)."""
    intervals = json.dumps({name: t.to_json() for name, t in tables.items()})
    write_props(path, read_props(path) | {"intervals": intervals})
