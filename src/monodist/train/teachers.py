"""COCO-trained ONNX teachers that label unlabelled frames (a data-preparation tool only).

Five small COCO detectors in `shared/teachers/` (see its WEIGHTS.md) each have their own input
normalisation and raw output layout. This module turns each into the same thing: a `Teacher` that
takes a BGR frame of any size and returns `Detections` over the 80 COCO names, in frame pixels.

Frames are read at native resolution: every pass resizes the frame by one scale, cuts it into
overlapping squares of the teacher's input size and runs the teacher on each square, so a 30 px car
of a 1242x375 KITTI frame stays 30 px instead of shrinking to 9 px. The coarsest pass (the whole
frame letterboxed into one square) catches near cars larger than a tile.

The decoders are pure functions of the raw output arrays (tested on hand-made arrays), and they
are multi-label: each candidate cell gives a score for every class, so a rider's person and
bicycle centred on the same cell both survive. Nothing here is shipped for `monodist detect`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from monodist.detections import Detections
from monodist.errors import MonodistError
from monodist.postprocess import batched_nms
from monodist.runtime import import_onnxruntime

COCO_NAMES: tuple[str, ...] = (
    "person", "bicycle", "car", "motorbike", "aeroplane", "bus", "train", "truck", "boat",
    "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog",
    "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella",
    "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball", "kite",
    "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket", "bottle",
    "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple", "sandwich", "orange",
    "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "sofa", "pottedplant",
    "bed", "diningtable", "toilet", "tvmonitor", "laptop", "mouse", "remote", "keyboard",
    "cell phone", "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase",
    "scissors", "teddy bear", "hair drier", "toothbrush",
)  # fmt: skip
# darknet coco.names order, identical in the three source repositories

# The COCO classes the pseudo-labels use; every other class is dropped right after decoding.
ROAD_CLASSES: tuple[int, ...] = (0, 1, 2, 3, 5, 7)  # person, bicycle, car, motorbike, bus, truck


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _cxcywh_to_xyxy(cx: np.ndarray, cy: np.ndarray, w: np.ndarray, h: np.ndarray) -> np.ndarray:
    return np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1).astype(np.float32)


# --- decoders: raw output arrays -> (xyxy in input pixels (N, 4), class scores (N, 80)) ---------


def decode_fastestdet(raw: np.ndarray, input_size: int) -> tuple[np.ndarray, np.ndarray]:
    """FastestDet: raw (85, G, G) or (1, 85, G, G), per cell [obj, tx, ty, tw, th, 80 cls].

    obj and cls are already probabilities (the graph ends in sigmoid/softmax). The repository's
    demo thresholds obj**0.6 * cls**0.4; here the score of class c is obj * cls_c like the other
    YOLO-style teachers, because the fused score averages teachers and must mean the same for
    each: on the 13 KITTI frames the demo score put 118 boxes >= 0.5 for 33 true cars, the product
    36 for 31. Box centre = (col + tanh(tx)) / G, size = sigmoid(tw), as fractions of the side.
    """
    raw = raw.reshape(raw.shape[-3:])
    channels, rows, cols = raw.shape
    cells = raw.reshape(channels, -1).T  # (G*G, 85), row-major cells
    row, col = np.divmod(np.arange(rows * cols), cols)
    cx = (col + np.tanh(cells[:, 1])) / cols * input_size
    cy = (row + np.tanh(cells[:, 2])) / rows * input_size
    w = _sigmoid(cells[:, 3]) * input_size
    h = _sigmoid(cells[:, 4]) * input_size
    obj = np.clip(cells[:, :1], 0, 1)
    scores = obj * np.clip(cells[:, 5:], 0, 1)
    return _cxcywh_to_xyxy(cx, cy, w, h), scores.astype(np.float32)


YOLO_FASTESTV2_ANCHORS: dict[int, tuple[tuple[float, float], ...]] = {
    16: ((12.64, 19.39), (37.88, 51.48), (55.71, 138.31)),
    32: ((126.91, 78.23), (131.57, 214.55), (279.92, 258.87)),
}


def decode_yolo_fastestv2(raw: np.ndarray, input_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Yolo-FastestV2: raw (R, 95), rows = (S/16)^2 cells of stride 16 then (S/32)^2 of stride 32.

    Columns 0-11: 3 anchors x (x, y, w, h), sigmoid applied; 12-14: the 3 anchors' objectness;
    15-94: 80 class probabilities shared by the 3 anchors. YOLOv5-style: xy = (2v - 0.5 + grid) *
    stride, wh = (2v)^2 * anchor. Score of class c for anchor a = obj_a * cls_c.
    """
    raw = raw.reshape(-1, raw.shape[-1])
    boxes, scores, start = [], [], 0
    for stride, anchors in YOLO_FASTESTV2_ANCHORS.items():
        g = input_size // stride
        block = raw[start : start + g * g]
        start += g * g
        gy, gx = np.divmod(np.arange(g * g), g)
        for a, (aw, ah) in enumerate(anchors):
            v = block[:, 4 * a : 4 * a + 4]
            cx = (v[:, 0] * 2 - 0.5 + gx) * stride
            cy = (v[:, 1] * 2 - 0.5 + gy) * stride
            w = (v[:, 2] * 2) ** 2 * aw
            h = (v[:, 3] * 2) ** 2 * ah
            boxes.append(_cxcywh_to_xyxy(cx, cy, w, h))
            scores.append(block[:, 12 + a : 13 + a] * block[:, 15:])
    if start != len(raw):
        raise ValueError(f"Yolo-FastestV2 output has {len(raw)} rows, expected {start}")
    return np.concatenate(boxes), np.concatenate(scores).astype(np.float32)


def decode_nanodet(
    outputs: Sequence[np.ndarray], input_size: int, reg_max: int = 7
) -> tuple[np.ndarray, np.ndarray]:
    """NanoDet-m: three class-score arrays (cells, 80) and three box arrays (cells, 4*(reg_max+1)).

    The outputs are told apart by shape, never by name (the 320 export's names are wrong). Cells of
    stride s are row-major with centre (i*s + (s-1)/2); each side (left, top, right, bottom) is a
    softmax over reg_max+1 bins whose expectation times the stride is the distance to that side.
    """
    bins = reg_max + 1
    arrays = [np.asarray(o).reshape(-1, np.asarray(o).shape[-1]) for o in outputs]
    cls = {len(a): a for a in arrays if a.shape[1] == len(COCO_NAMES)}
    reg = {len(a): a for a in arrays if a.shape[1] == 4 * bins}
    if len(cls) != 3 or sorted(cls) != sorted(reg):
        raise ValueError(f"NanoDet outputs of shapes {[a.shape for a in arrays]} do not pair up")
    boxes, scores = [], []
    for stride in (8, 16, 32):
        g = int(np.ceil(input_size / stride))
        if g * g not in cls:
            raise ValueError(f"NanoDet has no output with {g * g} cells for stride {stride}")
        dist = reg[g * g].reshape(-1, 4, bins)
        dist = np.exp(dist - dist.max(axis=2, keepdims=True))
        dist /= dist.sum(axis=2, keepdims=True)
        ltrb = (dist * np.arange(bins)).sum(axis=2) * stride  # (cells, 4)
        gy, gx = np.divmod(np.arange(g * g), g)
        cx, cy = gx * stride + (stride - 1) / 2, gy * stride + (stride - 1) / 2
        xyxy = np.stack([cx - ltrb[:, 0], cy - ltrb[:, 1], cx + ltrb[:, 2], cy + ltrb[:, 3]], 1)
        boxes.append(xyxy.astype(np.float32))
        scores.append(cls[g * g])
    return np.concatenate(boxes), np.concatenate(scores).astype(np.float32)


def decode_yolox(raw: np.ndarray, input_size: int) -> tuple[np.ndarray, np.ndarray]:
    """YOLOX-nano: raw (R, 85) or (1, R, 85), rows = cells of strides 8, 16, 32 (row-major).

    Columns [dx, dy, log w, log h] are raw; obj and 80 cls are already sigmoid. xy = (d + grid) *
    stride, wh = exp(v) * stride, score of class c = obj * cls_c.
    """
    raw = raw.reshape(-1, raw.shape[-1])
    grids, strides = [], []
    for stride in (8, 16, 32):
        g = input_size // stride
        gy, gx = np.divmod(np.arange(g * g), g)
        grids.append(np.stack([gx, gy], 1))
        strides.append(np.full(g * g, stride))
    grid, stride_col = np.concatenate(grids), np.concatenate(strides)
    if len(grid) != len(raw):
        raise ValueError(f"YOLOX output has {len(raw)} rows, expected {len(grid)}")
    cx = (raw[:, 0] + grid[:, 0]) * stride_col
    cy = (raw[:, 1] + grid[:, 1]) * stride_col
    # clip log-sizes so a wild raw value cannot overflow exp
    w = np.exp(np.clip(raw[:, 2], -10, 10)) * stride_col
    h = np.exp(np.clip(raw[:, 3], -10, 10)) * stride_col
    return _cxcywh_to_xyxy(cx, cy, w, h), (raw[:, 4:5] * raw[:, 5:]).astype(np.float32)


# --- selection --------------------------------------------------------------------------


def select_multilabel(
    xyxy: np.ndarray,
    class_scores: np.ndarray,
    conf: float,
    classes: Sequence[int] = ROAD_CLASSES,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (candidate, class) pair with score >= conf among `classes`: (xyxy, score, class_id)."""
    cols = np.asarray(classes, dtype=np.int64)
    cand, k = np.nonzero(class_scores[:, cols] >= conf)
    return xyxy[cand], class_scores[cand, cols[k]], cols[k]


# --- tiling -------------------------------------------------------------------------------------


def tile_origins(length: int, tile: int, overlap: float) -> list[int]:
    """Start offsets of `tile`-sized windows covering [0, length), neighbours sharing >= overlap."""
    if length <= tile:
        return [0]
    step = tile * (1.0 - overlap)
    n = int(np.ceil((length - tile) / step)) + 1
    return [round(i * (length - tile) / (n - 1)) for i in range(n)]


# --- teachers -----------------------------------------------------------------------------------

Normalise = Callable[[np.ndarray], np.ndarray]  # (S, S, 3) uint8 BGR -> (1, 3, S, S) float32
Decode = Callable[[list[np.ndarray], int], tuple[np.ndarray, np.ndarray]]


def _bgr_unit(tile: np.ndarray) -> np.ndarray:
    return (tile.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]


def _bgr_raw(tile: np.ndarray) -> np.ndarray:
    return tile.astype(np.float32).transpose(2, 0, 1)[None]


_NANODET_MEAN = np.array([103.53, 116.28, 123.675], np.float32)
_NANODET_STD = np.array([57.375, 57.12, 58.395], np.float32)


def _bgr_nanodet(tile: np.ndarray) -> np.ndarray:
    return ((tile.astype(np.float32) - _NANODET_MEAN) / _NANODET_STD).transpose(2, 0, 1)[None]


@dataclass(frozen=True)
class TeacherSpec:
    """How to feed and decode one teacher file (from shared/teachers/WEIGHTS.md)."""

    name: str
    filename: str
    sha256: str
    input_size: int
    normalise: Normalise
    decode: Decode
    pad_value: int  # the padding the model saw in training: 114 grey (YOLO family) or 0 black
    source: str


TEACHER_SPECS: dict[str, TeacherSpec] = {
    spec.name: spec
    for spec in (
        TeacherSpec(
            "fastestdet", "fastestdet_352_coco.onnx",
            "31cb14c017fce347cb4c846ec62fdf00d76bb3beecdf4be21e7116ac67feb880", 352, _bgr_unit,
            lambda outs, s: decode_fastestdet(outs[0], s), 114,
            "dog-qiuqiu/FastestDet@97df0a850c4949dcd7d9abf9c539679eee6b6a90 (BSD-3-Clause)",
        ),
        TeacherSpec(
            "yolo-fastestv2", "yolo-fastestv2_352_coco.onnx",
            "27c34bbd0d054cf799ab45d31cba11dcf86cf482ccfb43fa002349f495db7671", 352, _bgr_unit,
            lambda outs, s: decode_yolo_fastestv2(outs[0], s), 114,
            "hpc203/yolo-fastestv2-opencv@c1d3bc6376454af584cd95180cb6792fc4f9326e (no licence)",
        ),
        TeacherSpec(
            "nanodet-m-320", "nanodet-m_320_coco.onnx",
            "c59b6c947ce475d27023327808aed655fa000981fe144c4fd2026828999e19f8", 320,
            _bgr_nanodet, decode_nanodet, 0,
            "hpc203/nanodet-opncv-dnn-cpp-python@270281edbc74c880e0c056c59faa73ea71fa1f22 "
            "(no licence)",
        ),
        TeacherSpec(
            "nanodet-m-416", "nanodet-m_416_coco.onnx",
            "4b82da9944b88577175ee23a459dce2e26e6e4be573def65b1055dc2d9720186", 416,
            _bgr_nanodet, decode_nanodet, 0,
            "hpc203/nanodet-opncv-dnn-cpp-python@f46e225a0c92ef611395425940927cc4cbef3fb5 "
            "(no licence)",
        ),
        TeacherSpec(
            "yolox-nano", "yolox_nano_416_coco.onnx",
            "e8af074932d4ed7e232278e3055cefcdea3edf178874a3694ae292649fb464dd", 416, _bgr_raw,
            lambda outs, s: decode_yolox(outs[0], s), 114,
            "Bigisland1729/object-detection-models@6e770c5ef34fa42aaa2521eb7d0d9ec2bb5f40a3 "
            "(no licence)",
        ),
    )
}  # fmt: skip


def sha256_of(path: Path) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks (videos are large)."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as file:
        for chunk in iter(lambda: file.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass(frozen=True)
class TilingConfig:
    """How a frame is cut for one teacher.

    scales: resize factors of the frame; each resized frame is covered by overlapping squares of
    the teacher's input size. The special value 0 means "the whole frame in one square". A box
    that touches a tile edge inside the frame is dropped (it is cut; a neighbouring tile or the
    next coarser scale sees the whole object), so tiles need no merging beyond NMS. A shrinking
    scale (0 < s < 1) whose frame is shorter than one tile is skipped where the whole-frame pass
    is among the scales: it would be little more than that pass (KITTI at 0.5 is 621x188; on the
    13 KITTI frames dropping it kept the ensemble's vehicle AP and halved the duplicate ignore
    boxes). Alone it runs as one row of tiles, padded below: a teacher at a student's input
    scale (`benchmarks/detector_val.py --scales 0.593`: KITTI as the default model sees it).
    """

    scales: tuple[float, ...] = (1.0, 0.5, 0.0)
    overlap: float = 0.25
    edge_margin_px: float = 2.0
    conf: float = 0.05  # per-teacher pre-filter; thresholds that matter come after fusion
    # A frame whose short side at some scale is only a little larger than a tile (KITTI: 375 px
    # against 352) is shrunk to fit one row of tiles: half the tiles for a 6% smaller image.
    snap: float = 0.15
    nms_iou: float = 0.5


class Teacher:
    """One ONNX teacher: a session created once, called on BGR frames of any size."""

    def __init__(self, spec: TeacherSpec, path: Path, *, threads: int = 2) -> None:
        path = Path(path)
        if not path.is_file():
            raise MonodistError("teacher model not found", path=path)
        ort = import_onnxruntime()
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.log_severity_level = (
            3  # nanodet keeps initializers as inputs: ORT warns, harmlessly
        )
        try:
            self.session = ort.InferenceSession(
                str(path), options, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own opaque types
            raise MonodistError(f"cannot load teacher: {exc}", path=path) from exc
        self.spec = spec
        self.path = path
        self.input_name = self.session.get_inputs()[0].name
        self.size = spec.input_size

    @property
    def name(self) -> str:
        return self.spec.name

    def run_square(self, square: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw decode of one (S, S, 3) BGR square: (xyxy in square pixels, scores (N, 80))."""
        outs = self.session.run(None, {self.input_name: self.spec.normalise(square)})
        return self.spec.decode([np.asarray(o) for o in outs], self.size)

    def __call__(self, frame: np.ndarray, tiling: TilingConfig | None = None) -> Detections:
        """Detections (COCO names, frame pixels) of the road classes, NMS'd per class group."""
        tiling = tiling or TilingConfig()
        height, width = frame.shape[:2]
        whole_frame_pass = any(scale <= 0 for scale in tiling.scales)
        all_xyxy, all_score, all_cls = [], [], []
        for scale in tiling.scales:
            s = self.size / max(height, width) if scale <= 0 else scale
            if 0 < scale < 1 and min(height, width) * s < self.size and whole_frame_pass:
                continue  # little more than the whole-frame pass the tiling has too
            if self.size < min(height, width) * s <= self.size * (1 + tiling.snap):
                s = self.size / min(height, width)
            xyxy, score, cls = self._one_scale(frame, s, tiling)
            all_xyxy.append(xyxy)
            all_score.append(score)
            all_cls.append(cls)
        xyxy = np.concatenate(all_xyxy)
        score = np.concatenate(all_score)
        cls = np.concatenate(all_cls)
        xyxy[:, [0, 2]] = xyxy[:, [0, 2]].clip(0, width)
        xyxy[:, [1, 3]] = xyxy[:, [1, 3]].clip(0, height)
        valid = (xyxy[:, 2] - xyxy[:, 0] >= 1) & (xyxy[:, 3] - xyxy[:, 1] >= 1)
        xyxy, score, cls = xyxy[valid], score[valid], cls[valid]
        # one box per object and teacher: NMS across tiles and scales within each class group
        # (car/bus/truck compete, so a teacher votes once per vehicle)
        keep = batched_nms(xyxy, score, coco_group(cls), tiling.nms_iou)
        return Detections(xyxy[keep], score[keep], cls[keep], COCO_NAMES)

    def _one_scale(
        self, frame: np.ndarray, scale: float, tiling: TilingConfig
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        height, width = frame.shape[:2]
        if abs(scale - 1.0) > 1e-6:
            size = (max(1, round(width * scale)), max(1, round(height * scale)))
            interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
            frame = cv2.resize(frame, size, interpolation=interp)
        h, w = frame.shape[:2]
        S, margin = self.size, tiling.edge_margin_px
        out_xyxy, out_score, out_cls = [], [], []
        for y0 in tile_origins(h, S, tiling.overlap):
            for x0 in tile_origins(w, S, tiling.overlap):
                crop = frame[y0 : y0 + S, x0 : x0 + S]
                ch, cw = crop.shape[:2]
                square = np.full((S, S, 3), self.spec.pad_value, np.uint8)
                square[:ch, :cw] = crop  # pad right/bottom only: square pixels = crop pixels
                boxes, scores = self.run_square(square)
                xyxy, score, cls = select_multilabel(boxes, scores, tiling.conf)
                keep = batched_nms(xyxy, score, coco_group(cls), tiling.nms_iou)
                xyxy, score, cls = xyxy[keep], score[keep], cls[keep]
                # drop boxes cut by a tile edge that lies inside the frame
                cut = np.zeros(len(xyxy), bool)
                if x0 > 0:
                    cut |= xyxy[:, 0] <= margin
                if y0 > 0:
                    cut |= xyxy[:, 1] <= margin
                if x0 + S < w:
                    cut |= xyxy[:, 2] >= S - margin
                if y0 + S < h:
                    cut |= xyxy[:, 3] >= S - margin
                xyxy = xyxy[~cut] + np.array([x0, y0, x0, y0], np.float32)
                out_xyxy.append(xyxy / scale)
                out_score.append(score[~cut])
                out_cls.append(cls[~cut])
        return np.concatenate(out_xyxy), np.concatenate(out_score), np.concatenate(out_cls)


# The class groups that fuse together: a car seen as "truck" by one teacher is the same object.
GROUP_VEHICLE, GROUP_PERSON, GROUP_TWO_WHEELER, GROUP_OTHER = 0, 1, 2, 3
_COCO_GROUP = {2: GROUP_VEHICLE, 5: GROUP_VEHICLE, 7: GROUP_VEHICLE, 0: GROUP_PERSON}
_COCO_GROUP |= {1: GROUP_TWO_WHEELER, 3: GROUP_TWO_WHEELER}


_GROUP_OF_COCO = np.full(len(COCO_NAMES), GROUP_OTHER, dtype=np.int64)
for _coco, _group in _COCO_GROUP.items():
    _GROUP_OF_COCO[_coco] = _group


def coco_group(class_id: np.ndarray) -> np.ndarray:
    """Class group of each COCO class id (vehicle / person / two-wheeler / other)."""
    return _GROUP_OF_COCO[np.asarray(class_id, dtype=np.int64)]


def load_teachers(
    teachers_dir: Path,
    names: Sequence[str] | None = None,
    *,
    check_sha256: bool = True,
    threads: int = 2,
) -> list[Teacher]:
    """The named teachers (default: every one whose file is in `teachers_dir`), sha256-checked."""
    teachers_dir = Path(teachers_dir)
    wanted = list(TEACHER_SPECS) if names is None else list(names)
    teachers = []
    for name in wanted:
        if name not in TEACHER_SPECS:
            raise MonodistError(f"unknown teacher {name!r}; known: {', '.join(TEACHER_SPECS)}")
        spec = TEACHER_SPECS[name]
        path = teachers_dir / spec.filename
        if names is None and not path.is_file():
            continue
        if check_sha256 and path.is_file() and sha256_of(path) != spec.sha256:
            raise MonodistError(f"sha256 differs from {spec.sha256[:12]}...", path=path)
        teachers.append(Teacher(spec, path, threads=threads))
    if not teachers:
        raise MonodistError("no teacher models found", path=teachers_dir)
    return teachers
