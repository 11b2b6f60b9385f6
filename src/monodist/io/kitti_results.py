"""KITTI result files: detections written as KITTI labels with a score, and read back.

Why: researchers compare detectors through the KITTI results format (the devkit, mmdetection3d,
leaderboards), so `detect --save-labels kitti` writes it, and `eval --pred DIR` scores such
files from any tool with monodist's own AP and distance code.

A result line (KITTI's label order, the score as the 16th field):

    type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y score

type: the KITTI class of the model's class (COCO names mapped, e.g. "bus" -> Truck); a class
with no KITTI counterpart keeps its own name, spaces as underscores. truncated, occluded: -1
(unknown). h, w, l: the class's mean size over 3,755 KITTI label files. x, y, z: the box's bottom
centre from the distance step (y down, at the object's bottom, as KITTI), so |(x, y, z)| is the
CSV's distance_m. rotation_y: -10 (monodist does not estimate orientation), and alpha = -theta
with theta = atan2(x, z) the ray through the box centre: the observation angle of an object with
rotation_y 0. A box without a distance (a class without a size prior) gets x, y, z = -1000 and
h, w, l = -1, KITTI's values for "not given".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from monodist import kitti
from monodist.detections import Detections
from monodist.distance import KITTI_HEIGHTS, kitti_class
from monodist.errors import MonodistError, writing
from monodist.io.sinks import FrameResult, Sink

if TYPE_CHECKING:
    from monodist.io.sources import FrameSource

# Mean (width, length) in metres per class over the 3,755 label files the height priors come
# from (../shared/data/kitti/object/labels_only), rounded to cm.
WIDTH_LENGTH_M: dict[str, tuple[float, float]] = {
    "Car": (1.63, 3.89), "Van": (1.91, 5.11), "Truck": (2.58, 9.93), "Pedestrian": (0.66, 0.84),
    "Person_sitting": (0.60, 0.77), "Cyclist": (0.59, 1.76), "Tram": (2.57, 15.43),
    "Misc": (1.51, 3.59),
}  # fmt: skip
# The classes a result file may name, in the order `read_results` numbers them.
RESULT_CLASSES: tuple[str, ...] = tuple(KITTI_HEIGHTS)
_UNKNOWN_LOCATION = (-1000.0, -1000.0, -1000.0)
_UNKNOWN_SIZE = (-1.0, -1.0, -1.0)


def to_result_objects(dets: Detections, cy: float | None = None) -> list[kitti.KittiObject]:
    """The boxes of one frame as KITTI result objects (see the module docstring).

    cy: the principal point's row, which tells whether a box's bottom lies below the optical
    axis (y > 0) or above it; None takes below (a camera looking at the road).
    """
    objects = []
    for i in range(len(dets)):
        name = dets.names[dets.class_id[i]]
        cls = kitti_class(name) or name.strip().replace(" ", "_")
        x, z, d = float(dets.lateral_m[i]), float(dets.depth_m[i]), float(dets.distance_m[i])
        if math.isfinite(x) and math.isfinite(z) and math.isfinite(d) and z > 0:
            # the distance step back-projects the box's bottom centre: |(x, y, z)| = distance
            above = cy is not None and float(dets.xyxy[i, 3]) < cy
            y = math.copysign(math.sqrt(max(d * d - x * x - z * z, 0.0)), -1.0 if above else 1.0)
            location = (x, y, z)
            height = KITTI_HEIGHTS[cls].mean_m if cls in KITTI_HEIGHTS else -1.0
            size = (height, *WIDTH_LENGTH_M.get(cls, (-1.0, -1.0)))
            alpha = -math.atan2(x, z)
        else:
            location, size, alpha = _UNKNOWN_LOCATION, _UNKNOWN_SIZE, -10.0
        objects.append(
            kitti.KittiObject(
                type=cls, truncated=-1.0, occluded=-1, alpha=alpha,
                bbox=tuple(float(v) for v in dets.xyxy[i]),  # type: ignore[arg-type]
                dimensions=size, location=location, rotation_y=-10.0, score=float(dets.score[i]),
            )
        )  # fmt: skip
    return objects


def read_results(path: Path) -> Detections:
    """A KITTI result file as Detections over RESULT_CLASSES, with depth (z), lateral offset (x)
    and distance |(x, y, z)| from its locations (NaN where the location is -1000: not given).
    Lines of other types (DontCare, a tool's own classes) are left out; every line needs its
    score."""
    objects = kitti.read_labels(path, any_type=True)  # a detector's own classes
    keep = [o for o in objects if o.type in RESULT_CLASSES]
    for line_no, obj in enumerate(objects, start=1):
        if obj.score is None:
            raise MonodistError(
                f"line {line_no} has no score (a result line has 16 fields, the score last)",
                path=path,
            )
    location = np.array([o.location for o in keep], np.float64).reshape(-1, 3)
    given = location[:, 2] > -1000
    x, z = np.where(given, location[:, 0], np.nan), np.where(given, location[:, 2], np.nan)
    return Detections(
        xyxy=np.array([o.bbox for o in keep], np.float32).reshape(-1, 4),
        score=np.array([o.score for o in keep], np.float32),
        class_id=np.array([RESULT_CLASSES.index(o.type) for o in keep], np.int64),
        names=RESULT_CLASSES,
        depth_m=z,
        lateral_m=x,
        distance_m=np.where(given, np.linalg.norm(location, axis=1), np.nan),
        method="pred",
    )


def result_files(folder: Path, keys: Sequence[str]) -> dict[str, Path]:
    """key -> `folder/<key>.txt` for every labelled frame; MonodistError when a frame has no
    file, or a file names no labelled frame (results of other frames: the wrong folder)."""
    if not folder.is_dir():
        raise MonodistError("result folder not found", path=folder)
    files = {key: folder / f"{key}.txt" for key in keys}
    missing = [key for key, path in files.items() if not path.is_file()]
    if missing:
        raise MonodistError(
            f"no result file for {len(missing)} labelled frames (first: {missing[0]}.txt); "
            "every frame needs one, empty if it has no boxes",
            path=folder,
        )
    known = {path.resolve() for path in files.values()}
    extra = sorted(p for p in folder.rglob("*.txt") if p.resolve() not in known)
    if extra:
        rel = extra[0].relative_to(folder).as_posix()
        raise MonodistError(
            f"{len(extra)} result files name no labelled frame (first: {rel})", path=folder
        )
    return files


class KittiLabelSink(Sink):
    """OUT/labels/<stem>/<name>.txt per frame: <name> is the image's stem for image files, the
    frame number (6 digits) for video frames. A frame without boxes gets an empty file.

    Two images of one source with the same stem (000001.png beside 000001.jpg, or a glob over
    a/000001.png and b/000001.png) would write one file: the later gets <stem>_<frame number>."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._dir: Path | None = None
        self._stem = ""
        self._names: set[str] = set()  # the names this source has written
        self.written = 0

    def begin_source(self, source: FrameSource, stem: str) -> None:
        self._stem = stem
        self._dir = None
        self._names = set()

    def write(self, result: FrameResult) -> None:
        frame = result.frame
        name = frame.path.stem if frame.path is not None else f"{frame.index:06d}"
        if name in self._names:
            name = f"{name}_{frame.index:06d}"
        self._names.add(name)
        cy = None if result.intrinsics is None else result.intrinsics.cy
        text = "".join(obj.to_line() + "\n" for obj in to_result_objects(result.detections, cy))
        folder = self.root / self._stem
        with writing(folder / f"{name}.txt"):
            if self._dir is None:  # set once the folder exists
                folder.mkdir(parents=True, exist_ok=True)
                self._dir = folder
            (folder / f"{name}.txt").write_text(text, encoding="utf-8")
        self.written += 1

    def outputs(self) -> list[Path]:
        return [self.root] if self.written else []
