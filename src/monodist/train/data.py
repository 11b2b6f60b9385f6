"""KITTI object frames as a torch Dataset: the paper's 7:3 split, letterboxing, augmentation.

Each frame is letterboxed onto the stride-aligned rectangle `monodist detect` runs it at
(`monodist.preprocess.letterbox_shape`), not a square: KITTI's 1242x375 frames give 736x224 at
imgsz 640 and 1248x384 at 1248, a 16:9 dashcam frame 672x384, so little compute goes to
padding. Frames of one rectangle form a bucket and `BucketBatchSampler` draws each batch from one
bucket, so batches stack. Passing `shape` puts every frame on that one rectangle instead.

Decoded images are kept in memory at the largest size augmentation asks for (1 + scale times
the letterbox scale), so a frame is decoded once per worker, not once per epoch.

Labels are read and checked when the dataset is built (field counts, numbers, boxes inside
their image), so a broken dataset fails before the first step, naming the file. Augmentation
randomness is drawn from a generator seeded by (seed, epoch, index): a sample is the same
whatever the worker count, which is what makes `--resume` exact.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from monodist import kitti
from monodist.ap import GroundTruth, inside_fraction
from monodist.errors import MonodistError
from monodist.preprocess import letterbox_shape
from monodist.train.augment import (
    PAD_VALUE,
    AugmentConfig,
    Placement,
    canvas_placement,
    clip_boxes,
    copy_paste,
    hflip,
    hsv_jitter,
    letterbox_placement,
    mosaic_placements,
    occluding_box,
    place,
    random_placement,
    zoom_placement,
)


def split_frames(
    frame_ids: Sequence[str], fraction: float = 0.7, seed: int = 0
) -> tuple[list[str], list[str]]:
    """The paper's random train/test split: `fraction` of the frames (rounded) for training.

    Deterministic for a seed and independent of the input order. fraction 1.0 trains on every
    frame and validates on the same frames (an overfitting check, not a measurement).
    """
    if not 0.0 < fraction <= 1.0:
        raise MonodistError(f"split must be in (0, 1], got {fraction}")
    ids = sorted(frame_ids)
    if fraction == 1.0:
        return ids, list(ids)
    if len(ids) < 2:
        raise MonodistError(f"a train/val split needs at least 2 frames, got {len(ids)}")
    n_train = min(max(round(fraction * len(ids)), 1), len(ids) - 1)
    order = np.random.default_rng(seed).permutation(len(ids))
    return sorted(ids[i] for i in order[:n_train]), sorted(ids[i] for i in order[n_train:])


def write_split(out: Path, train: Sequence[str], val: Sequence[str]) -> None:
    """train.txt and val.txt (one frame id a line) next to the checkpoints."""
    (out / "train.txt").write_text("".join(f"{i}\n" for i in train), encoding="utf-8")
    (out / "val.txt").write_text("".join(f"{i}\n" for i in val), encoding="utf-8")


def read_split(out: Path) -> tuple[list[str], list[str]]:
    parts = []
    for name in ("train.txt", "val.txt"):
        path = out / name
        if not path.is_file():
            raise MonodistError("split list missing; cannot resume this run", path=path)
        parts.append(path.read_text(encoding="utf-8").split())
    return parts[0], parts[1]


def input_shape(size: tuple[int, int], imgsz: int, stride: int = 32) -> tuple[int, int]:
    """(height, width) a (w, h) frame trains at: the rectangle `monodist detect` runs it at."""
    if imgsz % stride:
        raise MonodistError(f"imgsz {imgsz} is not a multiple of the model stride {stride}")
    return letterbox_shape((size[1], size[0]), imgsz, stride)


@dataclass(frozen=True)
class Frame:
    """A checked frame: image path, its (w, h), targets and ignore regions in image pixels."""

    id: str
    image: Path
    size: tuple[int, int]
    boxes: kitti.FrameBoxes


def load_frames(
    root: Path,
    frame_ids: Sequence[str],
    classes: Sequence[str],
    ignore_types: Sequence[str] = kitti.DEFAULT_IGNORE_TYPES,
) -> list[Frame]:
    """Read and check the labels of the frames (image headers only, no decoding)."""
    frames = []
    for frame_id in frame_ids:
        image = kitti.image_path(root, frame_id)
        label = kitti.label_path(root, frame_id)
        objects = kitti.read_labels(label)
        size = kitti.read_image_size(image)
        kitti.check_boxes_inside(objects, size, label, image)
        boxes = kitti.boxes_from_objects(objects, classes, ignore_types)
        # Clip the tolerated overhang so targets never leave the image.
        limit = np.array([size[0], size[1], size[0], size[1]], np.float32)
        boxes = kitti.FrameBoxes(
            boxes.xyxy.clip(0, limit), boxes.class_id, boxes.ignore_xyxy.clip(0, limit)
        )
        frames.append(Frame(frame_id, image, size, boxes))
    return frames


class Sample(NamedTuple):
    image: torch.Tensor  # (3, H, W) uint8 RGB
    targets: torch.Tensor  # (n, 5) float32: class, cx, cy, w, h in input pixels
    ignore: torch.Tensor  # (k, 4) float32 ignore regions, xyxy input pixels
    placement: torch.Tensor  # (4,) sx, sy, ox, oy of the letterbox (meaningful without augment)
    index: int


class Batch(NamedTuple):
    images: torch.Tensor  # (B, 3, H, W) uint8 RGB
    targets: torch.Tensor  # (n, 6) float32: image index in batch, class, cx, cy, w, h
    ignore: torch.Tensor  # (k, 5) float32: image index in batch, x1, y1, x2, y2
    placements: torch.Tensor  # (B, 4)
    indices: torch.Tensor  # (B,) dataset indices


def collate(samples: Sequence[Sample]) -> Batch:
    """Stack images; concatenate targets and ignore regions with their image index in front."""

    def with_index(arrays: Sequence[torch.Tensor]) -> torch.Tensor:
        return torch.cat(
            [torch.cat([torch.full((len(a), 1), float(i)), a], 1) for i, a in enumerate(arrays)]
        )

    return Batch(
        images=torch.stack([s.image for s in samples]),
        targets=with_index([s.targets for s in samples]),
        ignore=with_index([s.ignore for s in samples]),
        placements=torch.stack([s.placement for s in samples]),
        indices=torch.tensor([s.index for s in samples]),
    )


class KittiDataset(Dataset[Sample]):
    """KITTI object frames letterboxed to one (H, W) rectangle, optionally augmented."""

    def __init__(
        self,
        root: Path,
        frame_ids: Sequence[str],
        classes: Sequence[str] = kitti.DEFAULT_CLASSES,
        imgsz: int = 640,
        augment: AugmentConfig | None = None,
        ignore_types: Sequence[str] = kitti.DEFAULT_IGNORE_TYPES,
        shape: tuple[int, int] | None = None,
        seed: int = 0,
        stride: int = 32,
        paste_positions: np.ndarray | None = None,
    ) -> None:
        self.root = Path(root)
        self.classes = tuple(classes)
        self.frames = load_frames(self.root, frame_ids, self.classes, ignore_types)
        self.shapes = [shape or input_shape(f.size, imgsz, stride) for f in self.frames]
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        self._cache: dict[int, np.ndarray] = {}
        self.buckets: dict[tuple[int, int], list[int]] = {}  # (h, w) -> frame indices
        for i, hw in enumerate(self.shapes):
            self.buckets.setdefault(hw, []).append(i)
        # Copy-paste: vehicle crops of this dataset's own frames, pasted where KITTI labels put
        # vehicles (normalised xyxy rows), on frames of KITTI's wide shape only.
        self.paste_positions = paste_positions
        self._vehicle_ids = [i for i, name in enumerate(self.classes) if name in kitti.VEHICLES]
        pasting = paste_positions is not None
        self._crops = _crop_bank(self.frames, self._vehicle_ids) if pasting else []

    @property
    def shape(self) -> tuple[int, int]:
        """The largest rectangle (h, w) of any frame."""
        return max(h for h, _ in self.shapes), max(w for _, w in self.shapes)

    def __len__(self) -> int:
        return len(self.frames)

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draws of an epoch (call before iterating a DataLoader)."""
        self.epoch = epoch

    def ground_truth(self, index: int) -> GroundTruth:
        """Targets and ignore regions of a frame in its original pixels, for AP."""
        boxes = self.frames[index].boxes
        return GroundTruth(boxes.xyxy, boxes.class_id, ignore_regions=boxes.ignore_xyxy)

    def letterbox_placement(self, index: int) -> Placement:
        return letterbox_placement(self.frames[index].size, self.shapes[index][::-1])

    def read_image(self, index: int) -> np.ndarray:
        """The frame's BGR image, decoded once and kept at the largest size a sample uses."""
        if index in self._cache:
            return self._cache[index]
        frame = self.frames[index]
        image = cv2.imread(str(frame.image), cv2.IMREAD_COLOR)
        if image is None:
            raise MonodistError("cannot decode image", path=frame.image)
        if (image.shape[1], image.shape[0]) != frame.size:
            raise MonodistError(f"image is not {frame.size[0]}x{frame.size[1]}", path=frame.image)
        zoom = 1 + (self.augment.scale if self.augment else 0.0)  # random_placement's largest
        largest = self.letterbox_placement(index).sx * zoom
        if self.augment and self.augment.zoom > 0:
            largest = max(largest, self.augment.zoom_max)  # zoom_placement's, in source pixels
        if largest < 1:
            size = (round(frame.size[0] * largest), round(frame.size[1] * largest))
            # Validation frames are shrunk as `monodist.preprocess.letterbox` shrinks them at
            # inference (bilinear), so the AP that picks best.pt is the AP `monodist eval`
            # reports: area averaging here put it 0.01-0.03 above eval's on some checkpoints.
            # Training frames are shrunk once with area averaging (they are placed bilinearly
            # again at a random scale).
            interpolation = cv2.INTER_AREA if self.augment else cv2.INTER_LINEAR
            image = cv2.resize(image, size, interpolation=interpolation)
        self._cache[index] = image
        return image

    def place_frame(self, index: int, placement: Placement, canvas: np.ndarray) -> None:
        """Paste frame `index` onto the canvas by a placement made for its original size."""
        image = self.read_image(index)
        (w, h), (cw, ch) = self.frames[index].size, (image.shape[1], image.shape[0])
        p = placement
        place(image, Placement(p.sx * w / cw, p.sy * h / ch, p.ox, p.oy), canvas)

    def __getitem__(self, index: int) -> Sample:
        height, width = self.shapes[index]
        canvas = np.full((height, width, 3), PAD_VALUE, np.uint8)
        aug = self.augment
        rng = np.random.default_rng([self.seed, self.epoch, index])
        frame = self.frames[index]
        zoom = None
        if aug is not None and aug.zoom > 0 and rng.random() < aug.zoom:
            vehicles = np.isin(frame.boxes.class_id, self._vehicle_ids)
            zoom = zoom_placement(rng, frame.size, (width, height), frame.boxes.xyxy[vehicles], aug)
        if zoom is None and aug is not None and aug.mosaic > 0 and rng.random() < aug.mosaic:
            boxes, class_id, ignore = self._mosaic(index, rng, canvas)
        else:
            placement = zoom or (
                self.letterbox_placement(index) if aug is None
                else random_placement(rng, frame.size, (width, height), aug)
            )  # fmt: skip
            self.place_frame(index, placement, canvas)
            boxes = placement.map_boxes(frame.boxes.xyxy)
            class_id = frame.boxes.class_id
            ignore = placement.map_boxes(frame.boxes.ignore_xyxy)

        boxes, keep, cut = clip_boxes(boxes, (width, height))
        ignore, ignore_keep, _ = clip_boxes(ignore, (width, height), min_size=1.0, min_visible=0)
        # Targets cut down by the crop become ignore regions: neither targets nor background.
        ignore = np.concatenate([ignore[ignore_keep], boxes[cut]])
        boxes, class_id = boxes[keep], class_id[keep]
        if aug is not None and self._crops and width / height > WIDE_ASPECT:
            canvas, boxes, class_id = self._paste(rng, canvas, boxes, class_id, ignore)
            if aug.occlude > 0 and rng.random() < aug.occlude:
                canvas, boxes, class_id, ignore = self._occlude(
                    rng, canvas, boxes, class_id, ignore
                )
        if aug is not None:
            canvas = hsv_jitter(canvas, rng, aug)
            if rng.random() < aug.fliplr:
                canvas, boxes, ignore = hflip(canvas, boxes, ignore)

        rgb = np.ascontiguousarray(canvas[:, :, ::-1].transpose(2, 0, 1))
        cxcywh = np.concatenate([(boxes[:, :2] + boxes[:, 2:]) / 2, boxes[:, 2:] - boxes[:, :2]], 1)
        letterbox = self.letterbox_placement(index)
        return Sample(
            image=torch.from_numpy(rgb),
            targets=torch.from_numpy(
                np.concatenate([class_id[:, None], cxcywh], 1).astype(np.float32)
            ),
            ignore=torch.from_numpy(ignore.astype(np.float32).reshape(-1, 4)),
            placement=torch.tensor([letterbox.sx, letterbox.sy, letterbox.ox, letterbox.oy]),
            index=index,
        )

    def _mosaic(
        self, index: int, rng: np.random.Generator, out: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Four frames (this one and three at random) on a 2x canvas, placed onto `out`."""
        height, width = self.shapes[index]
        bucket = self.buckets[self.shapes[index]]  # partners of the same shape
        picks = [index, *(bucket[i] for i in rng.integers(0, len(bucket), 3))]
        canvas_wh, placements = mosaic_placements(
            rng, [self.frames[i].size for i in picks], (width, height)
        )
        canvas = np.full((canvas_wh[1], canvas_wh[0], 3), PAD_VALUE, np.uint8)
        boxes, class_id, ignore = [], [], []
        for i, placement in zip(picks, placements, strict=True):
            self.place_frame(i, placement, canvas)
            boxes.append(placement.map_boxes(self.frames[i].boxes.xyxy))
            class_id.append(self.frames[i].boxes.class_id)
            ignore.append(placement.map_boxes(self.frames[i].boxes.ignore_xyxy))
        # Clip to the mosaic canvas first (its quadrants crop the frames), then place the canvas.
        mosaic_boxes, keep, cut = clip_boxes(np.concatenate(boxes), canvas_wh)
        mosaic_ignore = np.concatenate([*ignore, mosaic_boxes[cut]])
        final = canvas_placement(rng, canvas_wh, (width, height), self.augment)
        place(canvas, final, out)
        return (
            final.map_boxes(mosaic_boxes[keep]),
            np.concatenate(class_id)[keep],
            final.map_boxes(mosaic_ignore),
        )

    def _paste(
        self,
        rng: np.random.Generator,
        canvas: np.ndarray,
        boxes: np.ndarray,
        class_id: np.ndarray,
        ignore: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Paste up to `paste_max` vehicle crops where KITTI labels put vehicles (see
        `augment.copy_paste`); the crops' class ids are appended to the targets."""
        assert self.paste_positions is not None and self.augment is not None
        n = int(rng.integers(0, self.augment.paste_max + 1))
        if n == 0:
            return canvas, boxes, class_id
        crops = [self._crops[i] for i in rng.integers(0, len(self._crops), n)]
        images = [self.read_crop(c) for c in crops]
        canvas, pasted, which = copy_paste(
            rng, canvas, images, self.paste_positions, np.concatenate([boxes, ignore])
        )
        ids = np.array([crops[i][2] for i in which], np.int64)
        return canvas, np.concatenate([boxes, pasted]), np.concatenate([class_id, ids])

    def _occlude(
        self,
        rng: np.random.Generator,
        canvas: np.ndarray,
        boxes: np.ndarray,
        class_id: np.ndarray,
        ignore: np.ndarray,
        tries: int = 5,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A vehicle crop pasted in front of one of the targets' vehicles, hiding part of it
        (`augment.occluding_box`). The hidden vehicle stays a target (at least 40 % of its width
        shows); any target the crop covers by more than 60 % of its area becomes an ignore
        region, as KITTI's labels of mostly hidden cars would be uncertain ones."""
        assert self.augment is not None
        heights = boxes[:, 3] - boxes[:, 1]
        vehicles = np.flatnonzero(np.isin(class_id, self._vehicle_ids) & (heights >= 16))
        if not len(vehicles):
            return canvas, boxes, class_id, ignore
        height, width = canvas.shape[:2]
        for _ in range(tries):
            target = boxes[vehicles[rng.integers(0, len(vehicles))]]
            crop = self._crops[rng.integers(0, len(self._crops))]
            pixels = self.read_crop(crop)
            box = occluding_box(
                rng, target, (pixels.shape[1], pixels.shape[0]), (width, height),
                self.augment.occlude_cover,
            )  # fmt: skip
            if box is None:
                continue
            x1, y1, x2, y2 = np.round(box).astype(int).tolist()
            canvas = canvas.copy()
            canvas[y1:y2, x1:x2] = cv2.resize(pixels, (x2 - x1, y2 - y1))
            placed = np.array([x1, y1, x2, y2], np.float32)
            hidden = inside_fraction(boxes, placed)[:, 0] > 0.6  # share of each under it
            ignore = np.concatenate([ignore, boxes[hidden]])
            boxes = np.concatenate([boxes[~hidden], placed[None]])
            class_id = np.concatenate([class_id[~hidden], [crop[2]]])
            return canvas, boxes, class_id, ignore
        return canvas, boxes, class_id, ignore

    def read_crop(self, crop: tuple[int, np.ndarray, int]) -> np.ndarray:
        """The pixels of a crop-bank entry (frame index, xyxy in original pixels, class), at
        the letterbox scale of its frame (the scale it would have on a canvas)."""
        index, xyxy, _ = crop
        image = self.read_image(index)
        scale = image.shape[1] / self.frames[index].size[0]
        x1, y1, x2, y2 = np.round(xyxy * scale).astype(int)
        pixels = image[y1:y2, x1:x2]
        zoom = self.letterbox_placement(index).sx / scale
        size = (max(1, round(pixels.shape[1] * zoom)), max(1, round(pixels.shape[0] * zoom)))
        return cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)


WIDE_ASPECT = 2.5  # width / height above which a frame has KITTI's wide shape (3.3)
MIN_CROP_PX = 24  # crop-bank vehicles at least this tall and wide ...
CROP_BORDER_PX = 3  # ... and this far from the image border (not cut off)


def _crop_bank(
    frames: Sequence[Frame], vehicle_ids: Sequence[int]
) -> list[tuple[int, np.ndarray, int]]:
    """Every whole vehicle target of the frames: (frame index, xyxy, class id)."""
    bank = []
    for index, frame in enumerate(frames):
        w, h = frame.size
        for xyxy, cls in zip(frame.boxes.xyxy, frame.boxes.class_id, strict=True):
            x1, y1, x2, y2 = xyxy
            whole = min(x1, y1, w - x2, h - y2) >= CROP_BORDER_PX
            if int(cls) in vehicle_ids and whole and min(x2 - x1, y2 - y1) >= MIN_CROP_PX:
                bank.append((index, xyxy.copy(), int(cls)))
    return bank


class BucketBatchSampler(Sampler[list[int]]):
    """Batches of frames of one input rectangle; order seeded by (seed, epoch), so the same
    run draws the same batches (what `--resume` needs)."""

    def __init__(
        self, dataset: KittiDataset, batch_size: int, shuffle: bool = True, seed: int = 0
    ) -> None:
        self.buckets = list(dataset.buckets.values())
        self.batch_size, self.shuffle, self.seed, self.epoch = batch_size, shuffle, seed, 0
        self.skip = 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        """Draw the batches of `epoch`, leaving out its first `skip` (done before a resume)."""
        self.epoch, self.skip = epoch, skip

    def __iter__(self) -> Iterator[list[int]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        batches = []
        for indices in self.buckets:
            order = rng.permutation(indices).tolist() if self.shuffle else list(indices)
            size = self.batch_size
            batches += [order[i : i + size] for i in range(0, len(order), size)]
        if self.shuffle:
            batches = [batches[i] for i in rng.permutation(len(batches))]
        return iter(batches[self.skip :])

    def __len__(self) -> int:
        return sum(math.ceil(len(b) / self.batch_size) for b in self.buckets) - self.skip
