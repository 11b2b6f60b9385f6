"""The learned distance method: a small MLP on box-geometry features, run by onnxruntime.

The model (trained by `monodist.train.distance_regressor`, shipped as
`monodist/models/distance_regressor.onnx`) maps the features of `monodist.depth.features` to a
log-depth point estimate and the log-variance of log depth, i.e. it says how uncertain it is:
little for a whole car at 15 m, a lot for one cut by the image border. The ONNX metadata carry
the feature version and class list, checked on load, so a model never meets features it was not
trained on. One onnxruntime session per `LearnedDistance`, created on first use.
"""

from __future__ import annotations

import functools
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from monodist.depth.features import CLASSES, FEATURE_VERSION, box_features, class_indices
from monodist.depth.interval import IntervalCalibration, gaussian
from monodist.depth.result import with_depth
from monodist.detections import Detections
from monodist.errors import MonodistError
from monodist.runtime import import_onnxruntime, session_options

if TYPE_CHECKING:
    from monodist.camera import Intrinsics

_log = logging.getLogger(__name__)

MODEL_FORMAT = "monodist-distance/1"
DEFAULT_MODEL_NAME = "distance_regressor.onnx"  # shipped in models/ (package monodist.models)
# Log-variance outputs are clamped to this range (sigma of log depth from 0.0025 to 20).
LOG_VAR_RANGE = (-12.0, 6.0)


def default_model_path() -> Path:
    """The shipped regressor; a clear error when this installation lacks it."""
    from monodist.models import shipped_model

    path = shipped_model(DEFAULT_MODEL_NAME)
    if path is None:
        raise MonodistError(f"the shipped distance model {DEFAULT_MODEL_NAME} is missing")
    return path


class LearnedDistance:
    """DistanceMethod backed by the ONNX regressor: `LearnedDistance()(dets, intrinsics, wh)`.

    depth_m is the model's point estimate (trained on relative error); sigma, the predicted
    std of log depth, is kept per box in `data["depth_log_std"]` for methods that fuse cues in
    log depth, and the 90 % interval comes from sigma through the calibration stored with the
    model (metadata "intervals", written by `train-distance`; see `intervals`).
    """

    name = "learned"

    def __init__(
        self,
        model_path: str | Path | None = None,
        providers: Sequence[str] = ("CPUExecutionProvider",),
        intervals: Mapping[str, IntervalCalibration] | None = None,
    ) -> None:
        self.model_path = Path(model_path) if model_path is not None else default_model_path()
        self.providers = tuple(providers)
        self._session: Any = None
        self._input = ""
        self.metadata: dict[str, Any] = {}
        # method -> calibration; `intervals` given here override the model's (calibration code)
        self._intervals: dict[str, IntervalCalibration] = dict(intervals or {})

    def _load(self) -> Any:
        """Create the session once, check providers and metadata against this code."""
        if self._session is not None:
            return self._session
        path = self.model_path
        if not path.is_file():
            raise MonodistError("distance model not found", path=path)
        ort = import_onnxruntime()
        # One thread, the calling one: a model of microseconds gains nothing from a pool, and
        # onnxruntime's default (a thread per core) would sit beside the detector's, in every
        # batch worker too. (Alternating rounds on 2 cores showed no difference in the noise.)
        options = session_options(ort, threads=1)
        try:
            session = ort.InferenceSession(
                str(path), sess_options=options, providers=list(self.providers)
            )
        except Exception as exc:  # onnxruntime raises its own exception types
            raise MonodistError(f"cannot load distance model: {exc}", path=path) from None
        missing = [p for p in self.providers if p not in session.get_providers()]
        if missing:
            raise MonodistError(f"providers {missing} not available to onnxruntime", path=path)
        props = session.get_modelmeta().custom_metadata_map
        try:
            meta = {key: json.loads(value) for key, value in props.items()}
        except ValueError:
            raise MonodistError("distance model metadata are not JSON", path=path) from None
        if meta.get("format") != MODEL_FORMAT:
            raise MonodistError(f"not a {MODEL_FORMAT} model: {meta.get('format')!r}", path=path)
        if meta.get("feature_version") != FEATURE_VERSION:
            raise MonodistError(
                f"model features v{meta.get('feature_version')}, code v{FEATURE_VERSION}", path
            )
        if tuple(meta.get("classes", ())) != CLASSES:
            raise MonodistError(f"model classes {meta.get('classes')} differ from {CLASSES}", path)
        self._input = session.get_inputs()[0].name
        self.metadata = meta
        self._session = session
        return session

    def intervals(self, method: str) -> IntervalCalibration:
        """The interval calibration of `method` ("learned" or "fused") stored with the model,
        or the Gaussian fallback when the model has none (a notice says so on load)."""
        if method not in self._intervals:
            self._load()
            data = self.metadata.get("intervals", {}).get(method)
            if data is None:
                _log.warning(
                    "%s has no interval calibration (written by an older train-distance): "
                    "the %s intervals are Gaussian in its own std, not calibrated",
                    self.model_path.name,
                    method,
                )
                calibration = gaussian(f"{self.model_path.name}: no calibration")
            else:
                try:
                    calibration = IntervalCalibration.from_json(data)
                except MonodistError as exc:
                    raise MonodistError(str(exc), path=self.model_path) from None
            self._intervals[method] = calibration
        return self._intervals[method]

    def predict(
        self,
        xyxy: np.ndarray,
        cls: np.ndarray,
        intrinsics: Intrinsics,
        frame_wh: tuple[float, float],
        cuts: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(log depth, std of log depth), each (N,), for boxes `xyxy` of CLASSES indices `cls`."""
        session = self._load()
        feats = box_features(xyxy, cls, intrinsics, frame_wh, cuts=cuts)
        if not len(feats):
            return np.zeros(0), np.zeros(0)
        out = session.run(None, {self._input: feats})[0].astype(np.float64)  # (N, 2)
        log_var = np.clip(out[:, 1], *LOG_VAR_RANGE)
        return out[:, 0], np.exp(0.5 * log_var)

    def __call__(
        self, dets: Detections, intrinsics: Intrinsics, frame_wh: tuple[int, int]
    ) -> Detections:
        cls = class_indices(dets.names, dets.class_id)
        log_z, log_std = self.predict(dets.xyxy, cls, intrinsics, frame_wh)
        return with_depth(
            dets, intrinsics, frame_wh, np.exp(log_z), log_std, self.name, self.intervals(self.name)
        )


@functools.cache
def default_learned() -> LearnedDistance:
    """The LearnedDistance of the shipped model, made (and its session opened) on first use."""
    return LearnedDistance()


def learned_from(model_path: Path) -> LearnedDistance:
    """LearnedDistance of the regressor at `model_path`, opened and checked now (a bad file is
    a MonodistError naming it before any frame is read)."""
    method = LearnedDistance(model_path)
    method._load()
    method.intervals("learned")  # an older model's notice now, not at the first box
    return method


def configured(camera_height_m: float | None, model_path: Path | None) -> LearnedDistance:
    """The learned method with the regressor at `model_path` (None: the shipped one). It does
    not use the camera height (see get_method)."""
    return default_learned() if model_path is None else learned_from(model_path)


def learned(dets: Detections, intrinsics: Intrinsics, frame_wh: tuple[int, int]) -> Detections:
    """DistanceMethod: `default_learned()(dets, intrinsics, frame_wh)`."""
    return default_learned()(dets, intrinsics, frame_wh)
