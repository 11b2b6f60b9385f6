"""The KITTI object layout: label files, frame discovery and the boxes a detector learns from.

Shared by `monodist train` (torch side) and `monodist eval` (no torch), so nothing here imports
torch or decodes images. A KITTI object folder (e.g. `object/training`) holds `image_2/<id>.png`,
`label_2/<id>.txt` and `calib/<id>.txt`; a label line has 15 fields (16 with a trailing score in
result files):

    type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]

Which objects a detector learns is a choice: `DEFAULT_CLASSES` are the targets, objects whose type
is in `DEFAULT_IGNORE_TYPES` are *ignore regions* (neither targets nor background: a prediction
there is not penalised in training and not a false positive in evaluation), and every other type
is background. DontCare marks regions KITTI did not label; Person_sitting, Tram and Misc are
ignored too because they look like a target class (a sitting person like a pedestrian, a tram or a
trailer like a truck) and punishing the detector for seeing them would teach it noise.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from monodist.errors import MonodistError, shorten
from monodist.io.imageheader import image_size

DEFAULT_CLASSES: tuple[str, ...] = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
DEFAULT_IGNORE_TYPES: tuple[str, ...] = ("DontCare", "Person_sitting", "Tram", "Misc")
VEHICLES: tuple[str, ...] = ("Car", "Van", "Truck")  # the `vehicle` group of AP and validation
KITTI_TYPES: tuple[str, ...] = (
    "Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare",
)  # fmt: skip
IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg")
LAYOUT = "KITTI object layout: image_2/<id>.png, label_2/<id>.txt, calib/<id>.txt"
# KITTI clips boxes to the image (x2 <= width - 1); allow a little slack for rounding and for
# labels made on a slightly different crop, but not a label file of another image size.
BOX_TOLERANCE_PX = 4.0

# P2 fx (px, 1 decimal) of each KITTI recording date -> image (width, height), for label folders
# without images (KITTI uses one camera calibration and one image size per date). Sizes of the
# KITTI object images at hand (1242x375, 1224x370, 1238x374); 2011_10_03's 1241x376 from the
# largest label coordinates of that date (x2 <= 1240, y2 <= 375, labels clip at W-1 / H-1).
KITTI_FRAME_SIZES: dict[float, tuple[int, int]] = {
    721.5: (1242, 375),  # 2011_09_26
    707.0: (1224, 370),  # 2011_09_28
    718.3: (1238, 374),  # 2011_09_29
    718.9: (1241, 376),  # 2011_10_03
}

# Every number of a label line lies within +-MAX_LABEL_VALUE (pixels, metres, radians): KITTI's
# own extremes are DontCare's -1000 m locations. Larger values are a corrupt file, and would
# overflow to inf in the squares and products of evaluation.
MAX_LABEL_VALUE = 1e6
# Tracking frame numbers: KITTI sequences hold at most ~1,200 frames (raw drives ~5,200). The
# frames up to the last labelled one are all evaluated (unlabelled ones as empty frames), so a
# corrupt 999999 would make a million frames (44 s, 360 MB): 99,999 (2.8 h at 10 Hz) is the limit.
# Track ids are int32, -1 for DontCare.
MAX_TRACKING_FRAME = 99_999
MAX_TRACK_ID = 2**31 - 1
# Numbers as KITTI writes them. float() and int() also take "1_000", non-ASCII digits and
# "infinity"; a label holding those is not what it seems. Unambiguous (linear) as in camera.py.
_FLOAT = re.compile(r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?", flags=re.ASCII)
_INT = re.compile(r"[-+]?\d+", flags=re.ASCII)

_FIELDS = ("type", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2", "h", "w", "l", "x",
           "y", "z", "rotation_y", "score")  # fmt: skip


@dataclass(frozen=True)
class KittiObject:
    """One line of a KITTI label file. bbox is (x1, y1, x2, y2) in image pixels, dimensions
    (h, w, l) and location (x, y, z, bottom centre) in camera metres; score only in results."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dimensions: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None

    def to_line(self) -> str:
        """The label line (with the score if there is one), as KITTI writes it."""
        numbers = (self.alpha, *self.bbox, *self.dimensions, *self.location, self.rotation_y)
        line = f"{self.type} {self.truncated:.2f} {self.occluded:d} " + " ".join(
            f"{v:.2f}" for v in numbers
        )
        return line if self.score is None else f"{line} {self.score:.4f}"


@dataclass(frozen=True)
class FrameBoxes:
    """The detection targets of one frame in image pixels.

    xyxy: (N, 4) float32 target boxes, class_id: (N,) int64 indices into the class list,
    ignore_xyxy: (K, 4) float32 ignore regions (DontCare and the other ignore types).
    """

    xyxy: np.ndarray
    class_id: np.ndarray
    ignore_xyxy: np.ndarray


def parse_label_line(
    line: str, path: str | Path, line_no: int, any_type: bool = False
) -> KittiObject:
    """Parse one label line; errors name the file, the line and the field.

    Numbers must be plain decimals within +-MAX_LABEL_VALUE (nan, inf, 1e308 are refused),
    `occluded` an integer, the box's corners in order and the type one of KITTI_TYPES: a label
    is ground truth, and a wrong value in it is silently wrong everywhere downstream (a 'car'
    would be dropped from every count). `any_type` takes other types too, for result files,
    which carry whatever classes the detector has.
    """
    tokens = line.split()
    if len(tokens) not in (15, 16):
        raise MonodistError(
            f"line {line_no} has {len(tokens)} fields; a KITTI label line has 15 "
            "(type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y), 16 with a score",
            path=path,
        )
    values = [
        _label_number(token, index, path, line_no)
        for index, token in enumerate(tokens[1:], start=1)
    ]
    if values[1] != round(values[1]):
        raise MonodistError(
            f"line {line_no}: field 3 (occluded) must be an integer, got '{shorten(tokens[2])}'",
            path=path,
        )
    if not any_type and tokens[0] not in KITTI_TYPES:
        raise MonodistError(
            f"line {line_no}: type '{shorten(tokens[0])}' is not a KITTI type "
            f"({', '.join(KITTI_TYPES)})",
            path=path,
        )
    if values[5] < values[3] or values[6] < values[4]:
        raise MonodistError(f"line {line_no}: box has x2 < x1 or y2 < y1", path=path)
    return KittiObject(
        type=tokens[0],
        truncated=values[0],
        occluded=int(values[1]),
        alpha=values[2],
        bbox=(values[3], values[4], values[5], values[6]),
        dimensions=(values[7], values[8], values[9]),
        location=(values[10], values[11], values[12]),
        rotation_y=values[13],
        score=values[14] if len(values) == 15 else None,
    )


def _label_number(token: str, index: int, path: str | Path, line_no: int) -> float:
    """Field `index` (0-based, after the type) of a label line as a float, or a MonodistError."""
    where = f"line {line_no}: field {index + 1} ({_FIELDS[index]})"
    if token.lower().lstrip("+-") in ("nan", "inf", "infinity"):
        raise MonodistError(f"{where} is {token}: labels hold finite numbers", path=path)
    if not _FLOAT.fullmatch(token):
        raise MonodistError(f"{where} is not a number: '{shorten(token)}'", path=path)
    value = float(token)
    if not abs(value) <= MAX_LABEL_VALUE:
        raise MonodistError(
            f"{where} is '{shorten(token)}', beyond +-{MAX_LABEL_VALUE:g}: not a KITTI value",
            path=path,
        )
    return value


def read_labels(path: str | Path, any_type: bool = False) -> list[KittiObject]:
    """All objects of a KITTI label file (an empty file is a frame without objects);
    `any_type` as in `parse_label_line`."""
    path = Path(path)
    text = _read_label_text(path)
    return [
        parse_label_line(line, path, line_no, any_type)
        for line_no, line in enumerate(text.splitlines(), start=1)
        if line.strip()
    ]


def _read_label_text(path: Path) -> str:
    """The text of a label file; a UTF-8 byte-order mark is dropped (it would glue to the
    first type, turning "Car" into an unknown class)."""
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise MonodistError("label file not found", path=path) from None
    except UnicodeDecodeError:
        raise MonodistError("cannot read label file: it is not UTF-8 text", path=path) from None
    except OSError as error:
        raise MonodistError(f"cannot read label file ({error.strerror})", path=path) from None


def write_labels(path: str | Path, objects: Sequence[KittiObject]) -> None:
    """Write objects as a KITTI label (or result) file."""
    Path(path).write_text("".join(obj.to_line() + "\n" for obj in objects), encoding="utf-8")


def find_object_frames(root: str | Path, labels: bool = True) -> list[str]:
    """Sorted frame ids of a KITTI object folder, after checking its layout.

    With `labels`, every image needs a label file and every label file an image; a folder that
    breaks this is reported (first offender named) rather than silently trained on in part.
    """
    root = Path(root)
    if not root.is_dir():
        raise MonodistError(f"dataset folder not found ({LAYOUT})", path=root)
    image_dir = root / "image_2"
    if not image_dir.is_dir():
        hint = next(
            (f"; did you mean {root / sub}?" for sub in ("training", "object/training")
             if (root / sub / "image_2").is_dir()),
            "",
        )  # fmt: skip
        raise MonodistError(f"no image_2/ folder ({LAYOUT}){hint}", path=root)
    images = {
        p.stem: p for p in sorted(image_dir.iterdir())
        if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
    }  # fmt: skip
    if not images:
        raise MonodistError("image_2/ holds no .png or .jpg images", path=image_dir)
    if not labels:
        return sorted(images)
    label_dir = root / "label_2"
    if not label_dir.is_dir():
        raise MonodistError(f"no label_2/ folder ({LAYOUT})", path=root)
    label_ids = {p.stem for p in label_dir.glob("*.txt") if not p.name.startswith(".")}
    if not label_ids:
        raise MonodistError("label_2/ holds no .txt label files", path=label_dir)
    without_image = sorted(label_ids - images.keys())
    if without_image:
        raise MonodistError(
            f"label has no image in image_2/ ({len(without_image)} labels without an image)",
            path=label_dir / f"{without_image[0]}.txt",
        )
    without_label = sorted(images.keys() - label_ids)
    if without_label:
        raise MonodistError(
            f"image has no label in label_2/ ({len(without_label)} images without a label)",
            path=images[without_label[0]],
        )
    return sorted(label_ids)


def image_path(root: str | Path, frame_id: str) -> Path:
    """The image of a frame (png first, then jpg)."""
    path = _image_in(Path(root) / "image_2", frame_id)
    if path is None:
        raise MonodistError(f"no image for frame {frame_id}", path=Path(root) / "image_2")
    return path


def label_path(root: str | Path, frame_id: str) -> Path:
    return Path(root) / "label_2" / f"{frame_id}.txt"


def calib_path(root: str | Path, frame_id: str) -> Path | None:
    """The calib file of a frame, or None where the folder has none (detection needs none)."""
    path = Path(root) / "calib" / f"{frame_id}.txt"
    return path if path.is_file() else None


def read_image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image, from its header when possible (no decoding)."""
    path = Path(path)
    try:
        with path.open("rb") as file:
            head = file.read(1 << 18)  # a JPEG's frame header may follow 64 KB of EXIF
    except OSError as error:
        raise MonodistError(f"cannot read image ({error})", path=path) from None
    size = image_size(head)
    if size is not None:
        return size
    from monodist.io.sources import read_image  # a header we cannot parse: decode

    image = read_image(path, max_pixels=None)
    return int(image.shape[1]), int(image.shape[0])


def check_boxes_inside(
    objects: Sequence[KittiObject],
    size: tuple[int, int],
    label: str | Path,
    image: str | Path,
    tolerance: float = BOX_TOLERANCE_PX,
) -> None:
    """Raise if a box lies outside the image by more than `tolerance` px (wrong image or labels)."""
    width, height = size
    for line_no, obj in enumerate(objects, start=1):
        x1, y1, x2, y2 = obj.bbox
        if x1 < -tolerance or y1 < -tolerance or x2 > width + tolerance or y2 > height + tolerance:
            raise MonodistError(
                f"object {line_no} ({obj.type}) box ({x1:.1f}, {y1:.1f}, {x2:.1f}, {y2:.1f}) lies "
                f"outside its {width}x{height} image {Path(image).name}: label and image disagree",
                path=label,
            )


def boxes_from_objects(
    objects: Sequence[KittiObject],
    classes: Sequence[str] = DEFAULT_CLASSES,
    ignore_types: Sequence[str] = DEFAULT_IGNORE_TYPES,
) -> FrameBoxes:
    """Split a frame's objects into targets (types in `classes`) and ignore regions."""
    index = {name: i for i, name in enumerate(classes)}
    targets = [(obj.bbox, index[obj.type]) for obj in objects if obj.type in index]
    ignored = [obj.bbox for obj in objects if obj.type in ignore_types and obj.type not in index]
    return FrameBoxes(
        xyxy=np.array([box for box, _ in targets], np.float32).reshape(-1, 4),
        class_id=np.array([cls for _, cls in targets], np.int64),
        ignore_xyxy=np.array(ignored, np.float32).reshape(-1, 4),
    )


def kitti_frame_size(fx: float, cx: float, cy: float) -> tuple[int, int]:
    """(width, height) of KITTI images taken with P2 focal length fx; (2 cx, 2 cy) if unknown."""
    size = KITTI_FRAME_SIZES.get(round(fx, 1))
    return size if size is not None else (round(2 * cx), round(2 * cy))


# ---------------------------------------------------------------------------------------------
# Labelled frames of either KITTI layout, for evaluation: object (label_2/<id>.txt, one file per
# frame) and tracking (label_02/<seq>.txt, one line per object per frame, frame and track id
# first). Images are optional: distance evaluation on ground-truth boxes needs labels and calib.

TRACKING_LAYOUT = (
    "KITTI tracking layout: image_02/<seq>/<frame>.png, label_02/<seq>.txt, calib/<seq>.txt"
)


@dataclass(frozen=True)
class LabelledFrame:
    """One labelled frame: `key` names it in reports ("000001", or "0003/000012" for tracking);
    `track_ids` (tracking only) is parallel to `objects`; `image` is None when absent."""

    key: str
    objects: list[KittiObject]
    calib: Path
    image: Path | None
    track_ids: tuple[int, ...] | None = None


def find_layout(root: str | Path) -> str:
    """ "object" or "tracking", from the label folder present; MonodistError for anything else."""
    root = Path(root)
    if not root.is_dir():
        raise MonodistError("data folder not found", path=root)
    if (root / "label_2").is_dir():
        return "object"
    if (root / "label_02").is_dir():
        return "tracking"
    hint = next(
        (f"; did you mean {root / sub}?" for sub in ("training", "object/training")
         if (root / sub / "label_2").is_dir() or (root / sub / "label_02").is_dir()),
        "",
    )  # fmt: skip
    raise MonodistError(
        f"neither KITTI object (label_2/) nor tracking (label_02/) layout{hint}", path=root
    )


def read_tracking_labels(path: str | Path) -> dict[int, list[tuple[int, KittiObject]]]:
    """frame -> [(track id, object)] of a KITTI tracking label file (17 fields, 18 with score).

    Frames are integers from 0 to MAX_TRACKING_FRAME (99,999), track ids from -1 (DontCare) to
    MAX_TRACK_ID; the other fields as in `parse_label_line`.
    """
    path = Path(path)
    text = _read_label_text(path)
    frames: dict[int, list[tuple[int, KittiObject]]] = {}
    for line_no, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) not in (17, 18):
            raise MonodistError(
                f"line {line_no} has {len(tokens)} fields; a KITTI tracking label line has 17 "
                "(frame track_id type truncated occluded alpha x1 y1 x2 y2 h w l x y z "
                "rotation_y), 18 with a score",
                path=path,
            )
        frame = _bounded_int(tokens[0], "frame", 0, MAX_TRACKING_FRAME, path, line_no)
        track = _bounded_int(tokens[1], "track_id", -1, MAX_TRACK_ID, path, line_no)
        obj = parse_label_line(" ".join(tokens[2:]), path, line_no)
        frames.setdefault(frame, []).append((track, obj))
    return frames


def _bounded_int(token: str, name: str, lo: int, hi: int, path: Path, line_no: int) -> int:
    """An integer field of a tracking line, from `lo` to `hi`, or a MonodistError."""
    if not _INT.fullmatch(token):
        raise MonodistError(
            f"line {line_no}: {name} must be an integer, got '{shorten(token)}'", path=path
        )
    value = int(token) if len(token) <= 20 else None  # int() refuses 4300+ digits anyway
    if value is None or not lo <= value <= hi:
        raise MonodistError(
            f"line {line_no}: {name} '{shorten(token)}' is outside {lo}..{hi}", path=path
        )
    return value


def labelled_frames(root: str | Path, need_images: bool = False) -> list[LabelledFrame]:
    """Every labelled frame of a KITTI object or tracking folder, in a stable order.

    Each label needs its calib file (object: calib/<id>.txt, tracking: calib/<seq>.txt). With
    `need_images` every frame needs its image too; otherwise `image` is filled where one exists.
    A frame with no objects is a frame like any other (an empty object label file; a tracking
    frame between labelled ones or with an image). All problems are MonodistErrors.
    """
    root = Path(root)
    layout = find_layout(root)
    frames = _object_frames(root) if layout == "object" else _tracking_frames(root)
    if not frames:
        folder = root / ("label_2" if layout == "object" else "label_02")
        if _label_files(folder):  # tracking files without a line, and no images to count
            raise MonodistError("its label files hold no frames (all empty, no image_02/)", folder)
        raise MonodistError("holds no .txt label files", path=folder)
    if need_images:
        missing = [f for f in frames if f.image is None]
        if missing:
            where = "image_2/<id>" if layout == "object" else "image_02/<seq>/<frame>"
            raise MonodistError(
                f"{len(missing)} of {len(frames)} labelled frames have no image ({where}.png); "
                f"first: {missing[0].key}",
                path=root,
            )
    return frames


def _label_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("*.txt") if not p.name.startswith("."))


def _calib_for(root: Path, label: Path) -> Path:
    calib = root / "calib" / label.name
    if not calib.is_file():
        raise MonodistError(f"label has no calib file ({calib} not found)", path=label)
    return calib


def _image_in(folder: Path, stem: str) -> Path | None:
    for suffix in IMAGE_SUFFIXES:
        path = folder / f"{stem}{suffix}"
        if path.is_file():
            return path
    return None


def _object_frames(root: Path) -> list[LabelledFrame]:
    return [
        LabelledFrame(
            key=label.stem,
            objects=read_labels(label),
            calib=_calib_for(root, label),
            image=_image_in(root / "image_2", label.stem),
        )
        for label in _label_files(root / "label_2")
    ]


def _tracking_frames(root: Path) -> list[LabelledFrame]:
    frames = []
    for label in _label_files(root / "label_02"):
        seq = label.stem
        calib = _calib_for(root, label)
        by_frame = read_tracking_labels(label)
        image_dir = root / "image_02" / seq
        numbers = set(by_frame)
        if image_dir.is_dir():
            numbers |= {
                int(p.stem) for p in image_dir.iterdir()
                if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.isascii() and p.stem.isdigit()
            }  # fmt: skip
        elif numbers:
            numbers |= set(range(max(numbers) + 1))  # unlabelled frames in between are empty
        for number in sorted(numbers):
            rows = by_frame.get(number, [])
            frames.append(
                LabelledFrame(
                    key=f"{seq}/{number:06d}",
                    objects=[obj for _, obj in rows],
                    calib=calib,
                    image=_image_in(image_dir, f"{number:06d}"),
                    track_ids=tuple(track for track, _ in rows),
                )
            )
    return frames
