"""Image placement (letterbox) and training augmentations, in numpy and OpenCV.

Every geometric step is a `Placement`: an axis-aligned scale and offset from source pixels to
canvas pixels (x' = x * sx + ox). Letterboxing, random scale/translate and mosaic are all
placements, so boxes follow images exactly and no affine warp (or rotation, which road scenes
do not need) is involved. Images are BGR uint8 as OpenCV reads them; boxes are (N, 4) xyxy
float32 pixels. Randomness comes from a `numpy.random.Generator` passed in, never a global.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

PAD_VALUE = 114  # YOLO's grey letterbox border


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation strengths, YOLOv7's hyp.scratch.tiny values. Probabilities are per sample."""

    hsv_h: float = 0.015  # hue gain (fraction of the hue circle)
    hsv_s: float = 0.7  # saturation gain
    hsv_v: float = 0.4  # value gain
    fliplr: float = 0.5  # probability of a horizontal flip
    scale: float = 0.5  # random scale in [1 - scale, 1 + scale] around the letterbox scale
    translate: float = 0.1  # random shift up to this fraction of the canvas
    mosaic: float = 0.0  # probability of a 4-image mosaic
    paste_max: int = 3  # copy-paste: up to this many vehicle crops per wide (KITTI-shaped) frame
    zoom: float = 0.0  # probability of a near-vehicle zoom (`zoom_placement`) instead of mosaic
    zoom_height: tuple[float, float] = (0.45, 1.0)  # the zoomed vehicle's height / canvas height
    zoom_max: float = 2.0  # ... reached by enlarging the source frame at most this much
    occlude: float = 0.0  # probability of a crop pasted in front of a vehicle (`occluding_box`)
    occlude_cover: tuple[float, float] = (0.25, 0.6)  # ... hiding this share of its width


@dataclass(frozen=True)
class Placement:
    """Source pixels -> canvas pixels: x' = x * sx + ox, y' = y * sy + oy (ox, oy integers)."""

    sx: float
    sy: float
    ox: int
    oy: int

    def map_boxes(self, xyxy: np.ndarray) -> np.ndarray:
        scale = np.array([self.sx, self.sy, self.sx, self.sy], np.float32)
        offset = np.array([self.ox, self.oy, self.ox, self.oy], np.float32)
        return np.asarray(xyxy, np.float32).reshape(-1, 4) * scale + offset

    def unmap_boxes(self, xyxy: np.ndarray) -> np.ndarray:
        """Canvas pixels back to source pixels (undo the letterbox)."""
        scale = np.array([self.sx, self.sy, self.sx, self.sy], np.float32)
        offset = np.array([self.ox, self.oy, self.ox, self.oy], np.float32)
        return (np.asarray(xyxy, np.float32).reshape(-1, 4) - offset) / scale


def _placement(src_wh: tuple[int, int], scale: float, ox: float, oy: float) -> Placement:
    # The resized image has integer size; its true per-axis scale follows from that.
    w, h = src_wh
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    return Placement(nw / w, nh / h, math.floor(ox), math.floor(oy))


def letterbox_placement(src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> Placement:
    """Fit the whole source into the canvas, keeping the aspect ratio, centred."""
    (w, h), (dw, dh) = src_wh, dst_wh
    r = min(dw / w, dh / h)
    return _placement(src_wh, r, (dw - round(w * r)) / 2, (dh - round(h * r)) / 2)


def random_placement(
    rng: np.random.Generator,
    src_wh: tuple[int, int],
    dst_wh: tuple[int, int],
    config: AugmentConfig,
    base_scale: float | None = None,
) -> Placement:
    """Letterbox scale times a random factor, centred and then shifted at random."""
    (w, h), (dw, dh) = src_wh, dst_wh
    base = min(dw / w, dh / h) if base_scale is None else base_scale
    r = base * rng.uniform(1 - config.scale, 1 + config.scale)
    tx, ty = rng.uniform(-config.translate, config.translate, 2) * (dw, dh)
    return _placement(src_wh, r, (dw - w * r) / 2 + tx, (dh - h * r) / 2 + ty)


def zoom_placement(
    rng: np.random.Generator,
    src_wh: tuple[int, int],
    dst_wh: tuple[int, int],
    vehicle_xyxy: np.ndarray,
    config: AugmentConfig,
) -> Placement | None:
    """A close-up: one of the frame's vehicles enlarged to near-vehicle size, or None.

    Why: a vehicle beside or just ahead of the camera fills half the frame's height or more (a
    truck alongside: all of it), but such boxes are rare in driving footage (1.3 % of the pool's
    KITTI-shaped vehicle labels, 5 % of the validation drives'), and the model trained without
    close-ups boxed only parts of them (models/README.md). A vehicle is drawn among those that
    reach `zoom_height` of the canvas at a source enlargement of at most `zoom_max` (so it is
    not blown up from a few pixels), its centre put at a random column (often cut by the
    canvas edge, as near vehicles are) and about the middle row; the frame is kept covering
    the canvas where it can.
    """
    (w, h), (dw, dh) = src_wh, dst_wh
    boxes = np.asarray(vehicle_xyxy, np.float64).reshape(-1, 4)
    heights = boxes[:, 3] - boxes[:, 1]
    lo, hi = config.zoom_height
    candidates = np.flatnonzero(heights * config.zoom_max >= lo * dh)
    if len(candidates) == 0:
        return None
    box = boxes[rng.choice(candidates)]
    target = rng.uniform(lo, min(hi, (box[3] - box[1]) * config.zoom_max / dh)) * dh
    r = target / (box[3] - box[1])
    cx, cy = rng.uniform(0, dw), rng.uniform(0.35, 0.65) * dh
    ox = cx - (box[0] + box[2]) / 2 * r
    oy = cy - (box[1] + box[3]) / 2 * r
    # keep the enlarged frame over the whole canvas along each axis it is large enough to cover
    if w * r >= dw:
        ox = min(0.0, max(dw - w * r, ox))
    if h * r >= dh:
        oy = min(0.0, max(dh - h * r, oy))
    return _placement(src_wh, r, ox, oy)


def place(image: np.ndarray, placement: Placement, canvas: np.ndarray) -> None:
    """Resize `image` by the placement and paste it into `canvas` (in place), cropping edges."""
    h, w = image.shape[:2]
    nw, nh = round(w * placement.sx), round(h * placement.sy)
    if (nw, nh) != (w, h):
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
    ch, cw = canvas.shape[:2]
    x0, y0 = max(placement.ox, 0), max(placement.oy, 0)
    x1, y1 = min(placement.ox + nw, cw), min(placement.oy + nh, ch)
    if x1 > x0 and y1 > y0:
        canvas[y0:y1, x0:x1] = image[y0 - placement.oy : y1 - placement.oy,
                                     x0 - placement.ox : x1 - placement.ox]  # fmt: skip


def letterbox(image: np.ndarray, dst_wh: tuple[int, int]) -> tuple[np.ndarray, Placement]:
    """The image letterboxed onto a grey (dst_h, dst_w) canvas, and its placement."""
    placement = letterbox_placement((image.shape[1], image.shape[0]), dst_wh)
    canvas = np.full((dst_wh[1], dst_wh[0], 3), PAD_VALUE, np.uint8)
    place(image, placement, canvas)
    return canvas, placement


def clip_boxes(
    xyxy: np.ndarray, wh: tuple[int, int], min_size: float = 2.0, min_visible: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip boxes to the canvas.

    Returns (clipped boxes, keep mask, partly-visible-but-dropped mask): a box is kept when its
    visible part is at least `min_size` px on each side and `min_visible` of its area (YOLO's
    box_candidates rule); a box that was cut down below that but is still visible is returned
    as dropped so the caller can make it an ignore region instead of background.
    """
    xyxy = np.asarray(xyxy, np.float32).reshape(-1, 4)
    clipped = xyxy.copy()
    clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(0, wh[0])
    clipped[:, [1, 3]] = clipped[:, [1, 3]].clip(0, wh[1])
    w, h = clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]
    area = (xyxy[:, 2] - xyxy[:, 0]) * (xyxy[:, 3] - xyxy[:, 1])
    visible = (w > 0) & (h > 0)
    keep = (w >= min_size) & (h >= min_size) & (w * h >= min_visible * np.maximum(area, 1e-6))
    return clipped, keep, visible & ~keep


def hsv_jitter(image: np.ndarray, rng: np.random.Generator, config: AugmentConfig) -> np.ndarray:
    """Random hue, saturation and value gains through lookup tables (YOLOv5 augment_hsv)."""
    gains = rng.uniform(-1, 1, 3) * (config.hsv_h, config.hsv_s, config.hsv_v) + 1
    hue, sat, val = cv2.split(cv2.cvtColor(image, cv2.COLOR_BGR2HSV))
    x = np.arange(256, dtype=np.float32)
    lut_hue = ((x * gains[0]) % 180).astype(np.uint8)  # OpenCV hue is 0..179
    lut_sat = np.clip(x * gains[1], 0, 255).astype(np.uint8)
    lut_val = np.clip(x * gains[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_hue), cv2.LUT(sat, lut_sat), cv2.LUT(val, lut_val)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def hflip(image: np.ndarray, *boxes: np.ndarray) -> tuple[np.ndarray, ...]:
    """Mirror the image left-right and every box array with it."""
    width = image.shape[1]
    flipped = [np.ascontiguousarray(image[:, ::-1])]
    for xyxy in boxes:
        out = np.asarray(xyxy, np.float32).reshape(-1, 4).copy()
        out[:, [0, 2]] = width - xyxy[:, [2, 0]]
        flipped.append(out)
    return tuple(flipped)


def mosaic_placements(
    rng: np.random.Generator, sizes: list[tuple[int, int]], dst_wh: tuple[int, int]
) -> tuple[tuple[int, int], list[Placement]]:
    """Placements of 4 images around a random centre on a (2 dst_h, 2 dst_w) canvas.

    Each image keeps its letterbox scale; image k touches the centre with its bottom-right
    (k=0), bottom-left (1), top-right (2) or top-left (3) corner, as in YOLOv5's load_mosaic.
    """
    dw, dh = dst_wh
    xc = int(rng.uniform(0.5 * dw, 1.5 * dw))
    yc = int(rng.uniform(0.5 * dh, 1.5 * dh))
    placements = []
    for k, (w, h) in enumerate(sizes[:4]):
        r = min(dw / w, dh / h)
        nw, nh = round(w * r), round(h * r)
        ox = xc - nw if k in (0, 2) else xc
        oy = yc - nh if k in (0, 1) else yc
        placements.append(_placement((w, h), r, ox, oy))
    return (2 * dw, 2 * dh), placements


def canvas_placement(
    rng: np.random.Generator,
    canvas_wh: tuple[int, int],
    dst_wh: tuple[int, int],
    config: AugmentConfig,
) -> Placement:
    """Random scale/translate of a mosaic canvas onto the output: at scale 1 its centre part."""
    (cw, ch), (dw, dh) = canvas_wh, dst_wh
    r = rng.uniform(1 - config.scale, 1 + config.scale)
    tx, ty = rng.uniform(-config.translate, config.translate, 2) * (dw, dh)
    return _placement(canvas_wh, r, dw / 2 - cw / 2 * r + tx, dh / 2 - ch / 2 * r + ty)


def copy_paste(
    rng: np.random.Generator,
    canvas: np.ndarray,
    crops: list[np.ndarray],
    positions: np.ndarray,
    occupied: np.ndarray,
    max_overlap: float = 0.1,
    tries: int = 10,
    zoom: tuple[float, float] = (0.5, 1.25),
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Paste vehicle crops where real labels put vehicles, without covering what is there.

    positions: (P, 4) xyxy boxes of real vehicles as fractions of their frame (KITTI's labels),
    so a crop lands at a plausible place and size: the crop is scaled to the drawn box's height,
    keeps its own aspect and stands on the box's bottom edge. Crops come at canvas scale, and
    only positions that resize a crop by a factor within `zoom` are drawn (a far car blown up
    to a near one would be a blur no camera makes). A draw is refused when the pasted box and
    any occupied box (targets, ignore regions, earlier pastes) cover more than `max_overlap` of
    either's area, or when it leaves the canvas. Returns the canvas (a copy when anything was
    pasted), the pasted boxes (K, 4) in canvas pixels and which crops they are.
    """
    height, width = canvas.shape[:2]
    scale = np.array([width, height, width, height], np.float32)
    taken = np.asarray(occupied, np.float32).reshape(-1, 4)
    heights = (positions[:, 3] - positions[:, 1]) * height  # of each position, canvas pixels
    pasted, which = [], []
    for k, crop in enumerate(crops):
        ch, cw = crop.shape[:2]
        fits = np.flatnonzero((heights >= zoom[0] * ch) & (heights <= zoom[1] * ch))
        if ch < 2 or cw < 2 or not len(fits):
            continue
        for _ in range(tries):
            x1, y1, x2, y2 = positions[fits[rng.integers(0, len(fits))]] * scale
            box_h = y2 - y1
            box_w = box_h * cw / ch
            cx = (x1 + x2) / 2
            box = np.array([cx - box_w / 2, y2 - box_h, cx + box_w / 2, y2], np.float32)
            if box_h < 8 or box[0] < 0 or box[1] < 0 or box[2] > width or box[3] > height:
                continue
            if _overlap(box, taken) > max_overlap:
                continue
            if not pasted:
                canvas = canvas.copy()
            bx1, by1, bx2, by2 = np.round(box).astype(int).tolist()
            bw, bh = max(1, bx2 - bx1), max(1, by2 - by1)
            bw, bh = min(bw, width - bx1), min(bh, height - by1)
            canvas[by1 : by1 + bh, bx1 : bx1 + bw] = cv2.resize(
                crop, (bw, bh), interpolation=cv2.INTER_AREA if bh < ch else cv2.INTER_LINEAR
            )
            placed = np.array([bx1, by1, bx1 + bw, by1 + bh], np.float32)
            taken = np.concatenate([taken, placed[None]])
            pasted.append(placed)
            which.append(k)
            break
    return canvas, np.array(pasted, np.float32).reshape(-1, 4), which


def occluding_box(
    rng: np.random.Generator,
    target: np.ndarray,
    crop_wh: tuple[int, int],
    canvas_wh: tuple[int, int],
    cover: tuple[float, float] = (0.25, 0.6),
) -> np.ndarray | None:
    """Where a vehicle crop goes to stand in front of the vehicle `target` (xyxy, canvas pixels),
    hiding a share in `cover` of its width from one side; None where it leaves the canvas.

    Partly hidden cars in queues are where the default detector trails its teachers most (on
    the validation drives it found 39 % of the vehicles KITTI marks partly occluded, YOLOX-nano
    61 %), and copy-paste alone never hides one vehicle behind another. The nearer vehicle
    stands lower in the frame and looks larger: its bottom edge 2-15 % of the target's height
    below the target's, its height 1-1.3x the target's, its aspect the crop's. Tried on the
    shipped default, it found no more hidden vehicles than the same schedule without it and
    added false boxes (models/README.md), so `AugmentConfig.occlude` is off by default.
    """
    x1, y1, x2, y2 = target
    height = (y2 - y1) * rng.uniform(1.0, 1.3)
    width = height * crop_wh[0] / crop_wh[1]
    bottom = y2 + (y2 - y1) * rng.uniform(0.02, 0.15)
    hidden = (x2 - x1) * rng.uniform(*cover)
    left = x1 + hidden - width if rng.random() < 0.5 else x2 - hidden  # from the left / right
    box = np.array([left, bottom - height, left + width, bottom], np.float32)
    if box[0] < 0 or box[1] < 0 or box[2] > canvas_wh[0] or box[3] > canvas_wh[1]:
        return None
    return box


def _overlap(box: np.ndarray, others: np.ndarray) -> float:
    """Largest share of either box's area that `box` and one of `others` (N, 4) share."""
    if not len(others):
        return 0.0
    iw = np.minimum(box[2], others[:, 2]) - np.maximum(box[0], others[:, 0])
    ih = np.minimum(box[3], others[:, 3]) - np.maximum(box[1], others[:, 1])
    inter = np.clip(iw, 0, None) * np.clip(ih, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (others[:, 2] - others[:, 0]) * (others[:, 3] - others[:, 1])
    return float((inter / np.maximum(np.minimum(area, areas), 1e-6)).max())


KITTI_ASPECT = 1242 / 375  # width / height of a KITTI frame


def kitti_strip(image_wh: tuple[int, int], vehicle_xyxy: np.ndarray) -> tuple[int, int]:
    """(top row, height) of the full-width strip of KITTI's aspect cut from a taller frame.

    Why: a 16:9 dashcam frame trains at 672x384, and every fine-tune that mixed such frames into
    the KITTI-shaped ones lost AP on KITTI drives; cut to KITTI's shape, the same footage trains
    at the KITTI input instead (benchmarks/kitti_strips.py, models/README.md). The strip is
    centred on the median vehicle box centre (vehicles sit about the horizon; the frame's middle
    when it has none) and kept inside the frame.
    """
    w, h = image_wh
    height = min(h, round(w / KITTI_ASPECT))
    centres = (np.asarray(vehicle_xyxy, np.float64).reshape(-1, 4)[:, [1, 3]]).mean(1)
    centre = float(np.median(centres)) if len(centres) else h / 2
    return int(np.clip(round(centre - height / 2), 0, h - height)), height
