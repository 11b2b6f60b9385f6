"""`monodist eval`: detection AP and distance accuracy on labelled KITTI frames.

Three modes. With ground-truth boxes (`gt_boxes`) the labelled 2D boxes and classes go straight
to the distance methods: it measures the distance step alone, and needs only labels and calib
files. With a model, the detector runs on the images; AP is computed per class at IoU 0.5 and
0.7, and the distance metrics are computed on the detections matched to a labelled box (IoU >=
0.5), so a missed car is missing from the distance figures rather than counted as an error. With
`pred`, a folder of KITTI result files (one `<frame key>.txt` per labelled frame, from monodist
`detect --save-labels kitti` or any other tool) takes the model's place: the same AP, and the
distance metrics on the files' own locations (reported as the method "pred"), no model run.
With `pred_tracks` (tracking layout), MOTChallenge files (one `<seq>.txt` per sequence) are
scored for tracking alone: MOTA, IDF1 and ID switches of the vehicle group, class-agnostic (MOT
files carry no class), no detection AP and no distance.

AP rules (monodist.ap): all-point interpolation over every labelled box (no KITTI difficulty
levels, no minimum height); DontCare regions are ignored; as in the KITTI devkit, a Van is neither
a miss nor a false positive for Car, nor a Person_sitting for Pedestrian. The `vehicle` group
takes Car, Van and Truck labels against any vehicle class of the model, class-agnostic inside it.
Model classes are matched to KITTI classes by name (COCO names through distance.ALIASES: a COCO
model's "car" is Car, "bus" and "truck" are Truck).

Distances are scored against the label's depth z and, beside it, the Euclidean distance of the
label's bottom centre (x, y, z), for objects with 0 < z <= max_depth. Every registered distance
method runs on the same boxes, so the report can put the chosen one beside the paper's pinhole
rule; `config.distance` is the one reported as "distance" in the JSON. Each entry also has
coverage90 (share of true values inside the method's 90 % interval) and width90_rel (median
interval width over the true value), and "distance_reliability" the observed coverage of the
depth intervals at the nominal 50 / 68 / 80 / 90 / 95 %.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from itertools import compress, groupby
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from monodist import __version__, kitti
from monodist.ap import GroundTruth, box_iou, evaluate_ap, resample_frames, resampled_ap
from monodist.camera import Intrinsics, load_calib
from monodist.depth.metrics import binned_metrics, reliability
from monodist.detections import Detections
from monodist.distance import DistanceMethod, available_methods, get_method, kitti_class
from monodist.errors import MonodistError
from monodist.io.sources import read_image

if TYPE_CHECKING:
    from monodist.track.evaluation import TrackingEvaluation

VEHICLES = kitti.VEHICLES
VEHICLE_GROUP = "vehicle"
PRED_METHOD = "pred"  # the distances of --pred result files
AP_IOUS: tuple[float, ...] = (0.5, 0.7)
# --intervals: bootstrap resamples of the frames, and the frames a block of a tracking sequence
# holds (neighbouring frames are near-copies: one by one, the interval would come out too narrow)
RESAMPLES, SEQUENCE_BLOCK = 2000, 10
MATCH_IOU = 0.5
# Detector settings for AP: every box down to a low score, as AP needs the whole ranking.
AP_CONF, AP_NMS_IOU = 0.001, 0.6
# KITTI devkit: a neighbouring class's labelled box is neither a miss nor a false positive.
NEIGHBOURS: dict[str, tuple[str, ...]] = {"Car": ("Van",), "Pedestrian": ("Person_sitting",)}

# The paper's KITTI figures (Vehicle-Related Distance Estimation Using Customized YOLOv7,
# Tables 1 and 2): overall, and AbsRel per range.
PAPER_FIGURES: dict[str, float] = {"abs_rel": 0.134, "sq_rel": 1.528, "rmse": 4.253}
PAPER_BIN_ABS_REL: dict[str, float] = {"0-10": 0.117, "10-20": 0.139, ">20": 0.173}


def group_members(group: str, classes: Sequence[str] = VEHICLES) -> tuple[str, ...]:
    """The KITTI classes a report group counts: the vehicle group's (those of VEHICLES among the
    classes evaluated, so `--classes Car,Pedestrian` scores it on cars alone, as its distances
    are), or the class itself."""
    return tuple(c for c in VEHICLES if c in classes) if group == VEHICLE_GROUP else (group,)


@dataclass(frozen=True)
class EvalConfig:
    """What `monodist eval` measures; saved as the "config" of the JSON report.

    conf: score threshold of the detections whose distances and tracks are scored (AP ranks
    every box). iou: their NMS IoU, `detect --iou`'s; AP ranks the boxes of NMS 0.6.
    """

    data: Path
    model: Path | None = None
    pred: Path | None = None  # KITTI result files instead of a model
    pred_tracks: Path | None = None  # MOT track files (tracking layout): tracking only
    precision: str = ""  # how the model was chosen, e.g. "fp32 (no VNNI)"
    gt_boxes: bool = False
    distance: str = "fused"
    classes: tuple[str, ...] = kitti.DEFAULT_CLASSES
    max_depth_m: float = 80.0
    camera_height_m: float | None = None
    distance_model: Path | None = None  # a train-distance regressor for learned and fused
    conf: float = 0.25
    iou: float = 0.45
    imgsz: int | None = None
    tta: bool = False  # the detector also runs the mirrored frame (monodist.detector.flip_fused)
    threads: int | None = None
    device: str = "cpu"  # where the model runs (monodist.detector: cpu, openvino, cuda, auto)
    track: bool = True  # tracking layout: also run the tracker and score it
    fps: float = 10.0  # frame rate of tracking sequences (KITTI: 10 Hz)
    intervals: bool = False  # 95 % bootstrap intervals of AP, MOTA, IDF1 (resample_frames)

    def __post_init__(self) -> None:
        modes = (self.model, self.pred, self.pred_tracks)
        if self.gt_boxes + sum(m is not None for m in modes) != 1:
            raise MonodistError("give one of a model, --pred, --pred-tracks or --gt-boxes")
        if self.pred is not None:  # the files' own distances are scored, under this name
            object.__setattr__(self, "distance", PRED_METHOD)
            object.__setattr__(self, "track", False)
        unknown = [c for c in self.classes if c not in kitti.DEFAULT_CLASSES]
        if unknown or not self.classes:
            raise MonodistError(
                f"unknown classes {unknown}; KITTI classes: {', '.join(kitti.DEFAULT_CLASSES)}"
            )
        if not 0.0 <= self.iou <= 1.0:
            raise MonodistError(f"--iou must lie in [0, 1], got {self.iou:g}")
        if not self.fps > 0:
            raise MonodistError(f"--fps must be positive, got {self.fps:g}")
        if not self.max_depth_m > 0:
            raise MonodistError(f"--max-depth must be positive, got {self.max_depth_m:g}")
        if self.distance not in (*available_methods(), PRED_METHOD):
            get_method(self.distance)  # raises with the list of known methods


@dataclass
class DistanceSamples:
    """One entry per scored box: its label class, true depth and distance, and each method's."""

    cls: list[str] = field(default_factory=list)
    depth: list[float] = field(default_factory=list)
    dist: list[float] = field(default_factory=list)
    pred_depth: dict[str, list[float]] = field(default_factory=dict)
    pred_dist: dict[str, list[float]] = field(default_factory=dict)
    # per method, per box: (lo, hi) of the 90 % depth and distance intervals, and the depth
    # quantiles at every stored level (monodist.depth.interval); absent for --pred files
    interval_depth: dict[str, list[np.ndarray]] = field(default_factory=dict)
    interval_dist: dict[str, list[np.ndarray]] = field(default_factory=dict)
    quantiles: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def add(self, objects: Sequence[kitti.KittiObject], results: dict[str, Detections]) -> None:
        for obj in objects:
            self.cls.append(obj.type)
            self.depth.append(obj.location[2])
            self.dist.append(float(np.linalg.norm(obj.location)))
        for name, dets in results.items():
            self.pred_depth.setdefault(name, []).extend(np.asarray(dets.depth_m, float).tolist())
            self.pred_dist.setdefault(name, []).extend(np.asarray(dets.distance_m, float).tolist())
            if "depth_quantiles" in dets.data:
                depth = np.stack([dets.depth_lo_m, dets.depth_hi_m], 1)
                dist = np.stack([dets.distance_lo_m, dets.distance_hi_m], 1)
                self.interval_depth.setdefault(name, []).append(depth)
                self.interval_dist.setdefault(name, []).append(dist)
                self.quantiles.setdefault(name, []).append(dets.data["depth_quantiles"])

    def _select(self, group: str) -> np.ndarray:
        return np.isin(np.asarray(self.cls, dtype=object), group_members(group))

    def arrays(self, group: str, method: str, euclidean: bool = False) -> tuple[np.ndarray, ...]:
        """(pred, truth) of the boxes of a class or the vehicle group, for one method."""
        sel = self._select(group)
        pred = self.pred_dist if euclidean else self.pred_depth
        truth = self.dist if euclidean else self.depth
        return np.asarray(pred.get(method, []), float)[sel], np.asarray(truth, float)[sel]

    def interval(
        self, group: str, method: str, euclidean: bool = False
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) of the method's 90 % intervals for the group's boxes; None without any."""
        parts = (self.interval_dist if euclidean else self.interval_depth).get(method)
        if not parts:
            return None
        both = np.concatenate(parts)[self._select(group)]
        return both[:, 0], both[:, 1]

    def depth_quantiles(self, group: str, method: str) -> np.ndarray | None:
        """(n, K) depth quantiles of the group's boxes (QUANTILE_LEVELS); None without any."""
        parts = self.quantiles.get(method)
        return np.concatenate(parts)[self._select(group)] if parts else None


@dataclass
class EvalResult:
    """Everything `monodist eval` reports; `to_json` gives the documented JSON shape."""

    config: EvalConfig
    layout: str
    frames: int
    seconds: float
    groups: tuple[str, ...]
    samples: DistanceSamples
    n_labelled: dict[str, int]  # labelled boxes per group within the depth range
    detection: dict[str, dict[str, float | int | None]] | None = None
    tracking: TrackingEvaluation | None = None  # tracking layout only

    def distance(self, method: str, euclidean: bool = False) -> dict[str, dict]:
        """{group: {"all": metrics, "bins": {...}}} for one method."""
        out = {}
        for group in self.groups:
            pred, truth = self.samples.arrays(group, method, euclidean)
            interval = self.samples.interval(group, method, euclidean)
            out[group] = binned_metrics(
                pred, truth, max_depth=self.config.max_depth_m, interval=interval
            )
        return out

    def reliability(self, method: str) -> dict[str, dict[str, float | None]]:
        """{group: {nominal level: observed coverage}} of the method's depth intervals (boxes
        with 0 < z <= max_depth); empty for a method without intervals (--pred files)."""
        out = {}
        for group in self.groups:
            quantiles = self.samples.depth_quantiles(group, method)
            if quantiles is None:
                return {}
            _, truth = self.samples.arrays(group, method)
            keep = (truth > 0) & (truth <= self.config.max_depth_m)
            out[group] = reliability(quantiles[keep], truth[keep])
        return out

    def to_json(self) -> dict:
        config = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self.config).items()}
        config |= {
            "layout": self.layout,
            "frames": self.frames,
            "classes": list(self.config.classes),
            "ap": {
                "iou_thresholds": list(AP_IOUS),
                "interpolation": "all-point",
                "ignored": "DontCare regions; Van labels for Car, Person_sitting for Pedestrian",
            },
            "distance_match_iou": None if self.config.gt_boxes else MATCH_IOU,
            "monodist_version": __version__,
        }
        report: dict = {
            "distance": self.distance(self.config.distance),
            "distance_euclidean": self.distance(self.config.distance, euclidean=True),
            "distance_reliability": self.reliability(self.config.distance),
        }
        if self.detection is not None:
            report["detection"] = self.detection
        if self.tracking is not None:
            report |= self.tracking.to_json()
        report["config"] = config
        return report


def _evaluate_tracks(config: EvalConfig, layout: str, start: float) -> EvalResult:
    """`pred_tracks`: MOT files scored on the labelled tracks of the vehicle group."""
    from monodist.io.mot import mot_files, read_mot
    from monodist.track.evaluation import TrackingEvaluation

    if layout != "tracking":
        raise MonodistError("--pred-tracks needs a KITTI tracking folder (label_02/)", config.data)
    frames = kitti.labelled_frames(config.data)
    by_seq: dict[str, list[kitti.LabelledFrame]] = {}
    for frame in frames:
        by_seq.setdefault(frame.key.rsplit("/", 1)[0], []).append(frame)
    files = mot_files(config.pred_tracks, list(by_seq))  # type: ignore[arg-type]
    tracks = {seq: read_mot(path, len(by_seq[seq])) for seq, path in files.items()}
    groups = (VEHICLE_GROUP,)
    tracking = TrackingEvaluation(groups, config.fps, config.max_depth_m, classes=config.classes)
    no_boxes = (np.zeros(0, np.int64), np.zeros((0, 4), np.float32))
    for seq, seq_frames in by_seq.items():
        for frame in seq_frames:
            number = int(frame.key.rsplit("/", 1)[1])
            ids, xyxy = tracks[seq].get(number, no_boxes)
            tracking.add_tracks(
                frame.key, frame.objects, frame.track_ids or (), ids, xyxy, frame.objects
            )
    if config.intervals:
        tracking.add_intervals(frame_resamples(frames, layout))
    return EvalResult(
        config=config,
        layout=layout,
        frames=len(frames),
        seconds=time.perf_counter() - start,
        groups=groups,
        samples=DistanceSamples(),
        n_labelled=dict.fromkeys(groups, 0),
        tracking=tracking,
    )


def _groups(classes: Sequence[str]) -> tuple[str, ...]:
    has_vehicle = any(c in VEHICLES for c in classes)
    return (*classes, VEHICLE_GROUP) if has_vehicle else tuple(classes)


def _label_file(root: Path, layout: str, key: str) -> Path:
    """The label file of frame `key` (a tracking sequence's file for "0003/000012")."""
    if layout == "tracking":
        return Path(root) / "label_02" / f"{key.split('/')[0]}.txt"
    return kitti.label_path(root, key)


def _frame_size(frame: kitti.LabelledFrame, intrinsics: Intrinsics) -> tuple[int, int]:
    if frame.image is not None:
        return kitti.read_image_size(frame.image)
    return kitti.kitti_frame_size(intrinsics.fx, intrinsics.cx, intrinsics.cy)


def _gt_detections(objects: Sequence[kitti.KittiObject], classes: Sequence[str]) -> Detections:
    index = {name: i for i, name in enumerate(classes)}
    return Detections(
        xyxy=np.array([o.bbox for o in objects], np.float32).reshape(-1, 4),
        score=np.ones(len(objects), np.float32),
        class_id=np.array([index[o.type] for o in objects], np.int64),
        names=tuple(classes),
    )


def match_detections(
    dets: Detections, truth_xyxy: np.ndarray, iou: float = MATCH_IOU
) -> np.ndarray:
    """(G,) index of the detection matched to each labelled box, -1 where none is.

    Greedy by score, one to one, class-agnostic: each detection, best first, takes the free
    labelled box it overlaps most (IoU >= iou). A car detected as a truck keeps the truck's
    distance: that is the estimate a user would get.
    """
    matched = np.full(len(truth_xyxy), -1, np.int64)
    if not len(dets) or not len(truth_xyxy):
        return matched
    overlap = box_iou(dets.xyxy, truth_xyxy)  # (D, G)
    for d in np.argsort(-dets.score, kind="stable"):
        free = (matched < 0) & (overlap[d] >= iou)
        if free.any():
            matched[np.flatnonzero(free)[np.argmax(overlap[d, free])]] = d
    return matched


def model_class_groups(
    names: Sequence[str], groups: Sequence[str], classes: Sequence[str] = VEHICLES
) -> dict[str, np.ndarray]:
    """group -> the model's class ids that count for it (by name, COCO aliases mapped)."""
    kitti_of = [kitti_class(n) for n in names]
    out = {}
    for group in groups:
        members = group_members(group, classes)
        out[group] = np.array([i for i, k in enumerate(kitti_of) if k in members], np.int64)
    return out


def ground_truth(
    objects: Sequence[kitti.KittiObject], group: str, classes: Sequence[str] = VEHICLES
) -> GroundTruth:
    """One frame's labels as one group's AP scores them: its members counted, neighbouring
    classes ignored (NEIGHBOURS; for the vehicle group, the vehicle classes not evaluated),
    DontCare boxes as ignore regions."""
    counted = group_members(group, classes)
    neighbours = NEIGHBOURS.get(group, ())
    if group == VEHICLE_GROUP:
        neighbours = tuple(c for c in VEHICLES if c not in counted)
    boxes = [o for o in objects if o.type in counted or o.type in neighbours]
    return GroundTruth(
        xyxy=np.array([o.bbox for o in boxes], np.float32).reshape(-1, 4),
        class_id=np.zeros(len(boxes), np.int64),
        ignore=np.array([o.type in neighbours for o in boxes], bool),
        ignore_regions=np.array(
            [o.bbox for o in objects if o.type == "DontCare"], np.float32
        ).reshape(-1, 4),
    )


def detection_ap(
    detections: Sequence[Detections],
    objects: Sequence[Sequence[kitti.KittiObject]],
    groups: Sequence[str],
    classes: Sequence[str] = VEHICLES,
) -> dict[str, dict[str, float | int | None]]:
    """{group: {"ap50", "ap70", "n_gt"}} over frames (detections[i] and objects[i] one frame);
    classes: those evaluated, which the vehicle group is made of (group_members).

    AP is None where the model has no class for the group or no box of it is labelled.
    """
    names = detections[0].names if detections else ()
    ids = model_class_groups(names, groups, classes)
    out: dict[str, dict[str, float | int | None]] = {}
    for group in groups:
        mine, truths = _one_class(detections, objects, group, ids[group], classes)
        entry: dict[str, float | int | None] = {}
        for iou in AP_IOUS:
            result = evaluate_ap(mine, truths, (group,), iou_threshold=iou)
            ap = float(result.ap[0])
            usable = len(ids[group]) > 0 and np.isfinite(ap)
            entry[f"ap{round(iou * 100)}"] = ap if usable else None
        entry["n_gt"] = int(result.n_gt[0])
        out[group] = entry
    return out


def frame_resamples(
    frames: Sequence[kitti.LabelledFrame],
    layout: str,
    n_resamples: int = RESAMPLES,
    block: int = SEQUENCE_BLOCK,
    seed: int = 0,
) -> np.ndarray | None:
    """Bootstrap indices of labelled frames (`monodist.ap.resample_frames`): each tracking
    sequence in circular blocks of its own frames, object frames one by one (None: too few
    frames for an interval). `eval --intervals` and benchmarks/compare_detectors.py."""
    if layout != "tracking":
        return resample_frames([len(frames)], n_resamples, seed=seed)
    lengths = [len(list(run)) for _, run in groupby(f.key.rsplit("/", 1)[0] for f in frames)]
    return resample_frames(lengths, n_resamples, block, seed)


def interval95(samples: np.ndarray) -> list[float] | None:
    """[lo, hi]: the central 95 % of a bootstrap's finite samples (None if there are none)."""
    finite = np.asarray(samples, np.float64)
    finite = finite[np.isfinite(finite)]
    return [float(v) for v in np.percentile(finite, [2.5, 97.5])] if len(finite) else None


def resampled_detection_ap(
    detections: Sequence[Detections],
    objects: Sequence[Sequence[kitti.KittiObject]],
    group: str,
    indices: np.ndarray,
    classes: Sequence[str] = VEHICLES,
) -> dict[str, np.ndarray]:
    """{"ap50": (R,), "ap70": (R,)}: one group's AP, by detection_ap's rules, on each row of
    frame indices (`monodist.ap.resample_frames`), for bootstrap intervals and paired
    comparisons of detectors on the same frames (benchmarks/compare_detectors.py)."""
    names = detections[0].names if detections else ()
    ids = model_class_groups(names, (group,), classes)[group]
    mine, truths = _one_class(detections, objects, group, ids, classes)
    return {
        f"ap{round(iou * 100)}": resampled_ap(mine, truths, indices, iou_threshold=iou)
        for iou in AP_IOUS
    }


def _one_class(
    detections: Sequence[Detections],
    objects: Sequence[Sequence[kitti.KittiObject]],
    group: str,
    class_ids: np.ndarray,
    classes: Sequence[str],
) -> tuple[list[Detections], list[GroundTruth]]:
    """The group's boxes relabelled class 0 and its ground truth, frame by frame."""
    mine = [d[np.isin(d.class_id, class_ids)] for d in detections]
    mine = [d.with_fields(class_id=np.zeros(len(d), np.int64), names=(group,)) for d in mine]
    return mine, [ground_truth(objs, group, classes) for objs in objects]


def evaluate(
    config: EvalConfig,
    progress: Callable[[Sequence[kitti.LabelledFrame]], Sequence[kitti.LabelledFrame]]
    | None = None,
    detector: Callable[[np.ndarray], Detections] | None = None,
) -> EvalResult:
    """Run the evaluation `config` describes. `progress` may wrap the frame list (a tqdm bar).

    `detector` (a BGR image -> Detections callable, run at the AP thresholds) replaces
    `config.model`, so any detector (a teacher, an ensemble) is scored by the same code; its
    boxes above `config.conf` are also the ones whose distances and tracks are scored. One with
    a `detect_at(image, ious)` method (`OnnxDetector`, the model) gives, from the same run, the
    boxes of NMS at `config.iou` for those, as `detect` gives them.
    """
    start = time.perf_counter()
    layout = kitti.find_layout(config.data)
    if config.pred_tracks is not None:
        return _evaluate_tracks(config, layout, start)
    # result files and labelled boxes need no pixels: labels and calib files are enough
    need_images = not config.gt_boxes and config.pred is None
    frames = kitti.labelled_frames(config.data, need_images=need_images)
    methods: dict[str, DistanceMethod] = {
        name: get_method(name, config.camera_height_m, config.distance_model)
        for name in available_methods()
    }
    if detector is None and config.model is not None:
        from monodist.detector import OnnxDetector

        detector = OnnxDetector(
            config.model,
            imgsz=config.imgsz,
            tta=config.tta,
            conf=AP_CONF,
            iou=AP_NMS_IOU,
            threads=config.threads,
            device=config.device,
        )
    # a model gives the boxes at AP's and at detect's NMS IoU from one run (OnnxDetector.detect_at)
    detect_at = getattr(detector, "detect_at", None)
    if detect_at is not None:
        detect_at = partial(detect_at, ious=(AP_NMS_IOU, config.iou))
    preds = None  # frame key -> its detections, with --pred: all read (and checked) up front
    if config.pred is not None:
        from monodist.io.kitti_results import read_results, result_files

        files = result_files(config.pred, [frame.key for frame in frames])
        preds = {key: read_results(path) for key, path in files.items()}
    groups = _groups(config.classes)
    samples = DistanceSamples()
    n_labelled = dict.fromkeys(groups, 0)
    all_dets: list[Detections] = []
    all_objects: list[list[kitti.KittiObject]] = []
    calibs: dict[Path, Intrinsics] = {}
    tracking = None
    if layout == "tracking" and config.track:
        from monodist.track.evaluation import TrackingEvaluation

        tracking = TrackingEvaluation(
            groups, config.fps, config.max_depth_m, classes=config.classes
        )
    for frame in progress(frames) if progress else frames:
        if frame.calib not in calibs:
            calibs[frame.calib] = load_calib(frame.calib, "P2")
        intrinsics = calibs[frame.calib]
        keep = [i for i, o in enumerate(frame.objects) if o.type in config.classes]
        labelled = [frame.objects[i] for i in keep]
        in_range = np.array([0 < o.location[2] <= config.max_depth_m for o in labelled], bool)
        for group in groups:
            members = group_members(group, config.classes)
            n_labelled[group] += sum(o.type in members for o in compress(labelled, in_range))
        if config.gt_boxes:  # the labelled boxes are the detections, matched to themselves
            boxes = _gt_detections(labelled, config.classes)
            matched = np.arange(len(labelled))
            wh = _frame_size(frame, intrinsics)
        else:
            if preds is not None:
                dets = scored_dets = preds[frame.key]
                wh = (0, 0)
            else:
                assert frame.image is not None  # labelled_frames(need_images=True)
                image = read_image(frame.image)
                wh = (image.shape[1], image.shape[0])
                # a label of another image size would score as misses and false positives
                label = _label_file(config.data, layout, frame.key)
                kitti.check_boxes_inside(frame.objects, wh, label, frame.image)
                if detect_at is not None:
                    dets, scored_dets = detect_at(image)
                else:
                    dets = scored_dets = detector(image)  # type: ignore[misc]
            all_dets.append(dets)
            all_objects.append(frame.objects)
            boxes = scored_dets[scored_dets.score >= config.conf]
            matched = match_detections(boxes, np.array([o.bbox for o in labelled]))
        if preds is not None:
            results = {PRED_METHOD: boxes}
        else:
            results = {name: m(boxes, intrinsics, wh) for name, m in methods.items()}
        scored = in_range & (matched >= 0)
        targets = [o for o, ok in zip(labelled, scored, strict=True) if ok]
        if targets:
            samples.add(targets, {name: r[matched[scored]] for name, r in results.items()})
        if tracking is not None:
            track_ids = [frame.track_ids[i] for i in keep] if frame.track_ids else []
            tracking.add(
                frame.key, labelled, track_ids, results[config.distance], matched, frame.objects
            )
    detection = (
        None if config.gt_boxes else detection_ap(all_dets, all_objects, groups, config.classes)
    )
    if config.intervals:
        indices = frame_resamples(frames, layout)
        for group, entry in (detection or {}).items():
            usable = indices is not None and entry["ap50"] is not None
            draws = (
                resampled_detection_ap(all_dets, all_objects, group, indices, config.classes)
                if usable
                else {}
            )
            for iou in AP_IOUS:
                key = f"ap{round(iou * 100)}"
                entry[f"{key}_interval"] = interval95(draws[key]) if key in draws else None
        if tracking is not None:
            tracking.add_intervals(indices)
    return EvalResult(
        config=config,
        layout=layout,
        frames=len(frames),
        seconds=time.perf_counter() - start,
        groups=groups,
        samples=samples,
        n_labelled=n_labelled,
        detection=detection,
        tracking=tracking,
    )
