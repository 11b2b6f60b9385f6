"""Frame -> network input: aspect-preserving letterbox, and the way back for boxes.

The network input is a rectangle whose sides are multiples of the model's largest stride, sized
from `imgsz` by `letterbox_shape` (a 1242x375 KITTI frame runs at 736x224 rather than 640x640),
and the frame resized by one gain into it, the rest padded with grey (114) and centred as in
YOLOv7's `letterbox(auto=True)`. Static-shape models get exactly their fixed (H, W) instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

PAD_VALUE = 114  # grey, as in YOLOv7 training (in 0..255; 114/255 in the tensor)
MAX_FILL = 1.2  # the most letterbox_shape widens the long side beyond imgsz (KITTI: 1.15)


@dataclass(frozen=True)
class Letterbox:
    """How a frame was mapped into the network input: input = frame * scale + (pad_x, pad_y).

    input_hw and frame_hw are (height, width) of the network input and of the original frame.
    """

    scale: float
    pad_x: float
    pad_y: float
    input_hw: tuple[int, int]
    frame_hw: tuple[int, int]

    def to_input(self, xyxy: np.ndarray) -> np.ndarray:
        """Frame-pixel boxes (N, 4) -> input pixels (no clipping); the inverse of `to_frame`."""
        xyxy = np.asarray(xyxy, np.float32).reshape(-1, 4)
        pad = np.array([self.pad_x, self.pad_y, self.pad_x, self.pad_y], np.float32)
        return xyxy * np.float32(self.scale) + pad

    def to_frame(self, xyxy: np.ndarray) -> np.ndarray:
        """Input-pixel boxes (N, 4) -> frame pixels, clipped to [0, W] x [0, H] of the frame."""
        xyxy = np.asarray(xyxy, np.float32).reshape(-1, 4)
        pad = np.array([self.pad_x, self.pad_y, self.pad_x, self.pad_y], np.float32)
        out = (xyxy - pad) / np.float32(self.scale)
        h, w = self.frame_hw
        np.clip(out[:, 0::2], 0, w, out=out[:, 0::2])
        np.clip(out[:, 1::2], 0, h, out=out[:, 1::2])
        return out


def letterbox_shape(frame_hw: tuple[int, int], imgsz: int, stride: int = 32) -> tuple[int, int]:
    """(H, W) of the network input for a frame: its short side is the frame's at a long side of
    `imgsz`, rounded up to a multiple of `stride`; its long side is as long as the frame reaches
    when scaled to fill that short side, in whole strides (never shorter than `imgsz`).

    Why fill: rounding the short side up leaves rows of padding the network computes on for
    nothing (31 of KITTI's 224 rows at a 640 long side). Widening the rectangle instead shows the
    frame 15 % larger for 13-17 % more time: 1242x375 -> (224, 736), where 640 gave vehicle AP50 /
    AP70 0.526 / 0.191 and 736 gave 0.590 / 0.229 on the validation drives, same weights
    (models/README.md);
    1280x720 -> (384, 672); a square or 4:3 frame fills its rectangle already.
    """
    h, w = frame_hw
    if h <= 0 or w <= 0:
        raise ValueError(f"frame size must be positive, got {frame_hw}")
    gain = imgsz / max(h, w)

    def up(v: float) -> int:
        return max(stride, math.ceil(round(v, 6) / stride) * stride)

    short, long = min(h, w), max(h, w)
    side = up(short * gain)
    # A frame whose short side is a sliver of a stride would grow without bound: at most 1.2x.
    fill = math.floor(round(long * side / short, 6) / stride) * stride
    across = max(up(long * gain), min(fill, up(long * gain * MAX_FILL)))
    return (side, across) if h <= w else (across, side)


def fitted_size(
    frame_hw: tuple[int, int], imgsz: int | tuple[int, int], stride: int = 32
) -> tuple[int, int]:
    """(width, height) `letterbox` resizes a frame of `frame_hw` to before padding it.

    A frame already of this size is only padded: a caller that must resample the frame anyway
    (undistortion) can do it straight to this size and spare the letterbox its resize.
    """
    return _fit(frame_hw, imgsz, stride)[2]


def _fit(
    frame_hw: tuple[int, int], imgsz: int | tuple[int, int], stride: int
) -> tuple[tuple[int, int], float, tuple[int, int]]:
    """((H, W) of the input, gain, (width, height) of the resized frame inside it)."""
    fh, fw = frame_hw
    ih, iw = letterbox_shape((fh, fw), imgsz, stride) if isinstance(imgsz, int) else map(int, imgsz)
    gain = min(ih / fh, iw / fw)
    return (ih, iw), gain, (min(iw, max(1, round(fw * gain))), min(ih, max(1, round(fh * gain))))


def _as_bgr(frame: np.ndarray) -> np.ndarray:
    """Accept (H, W) grey, (H, W, 1), (H, W, 3) BGR and (H, W, 4) BGRA uint8 frames."""
    if frame.dtype != np.uint8:
        raise ValueError(f"frame must be uint8, got {frame.dtype}")
    if frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 1):
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    if frame.ndim == 3 and frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
    if frame.ndim == 3 and frame.shape[2] == 3:
        return frame
    raise ValueError(f"frame must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {frame.shape}")


def letterbox(
    frame_bgr: np.ndarray, imgsz: int | tuple[int, int], stride: int = 32
) -> tuple[np.ndarray, Letterbox]:
    """Resize and pad a uint8 BGR frame into a (1, 3, H, W) float32 RGB 0..1 contiguous tensor.

    `imgsz` int: the stride-multiple rectangle of `letterbox_shape`; (H, W): exactly that size (for
    static-shape models). The frame keeps its aspect ratio; the padding is centred.
    """
    frame = _as_bgr(frame_bgr)
    fh, fw = frame.shape[:2]
    (ih, iw), gain, (nw, nh) = _fit((fh, fw), imgsz, stride)
    left, top = (iw - nw) // 2, (ih - nh) // 2
    if (nw, nh) != (fw, fh):
        frame = cv2.resize(frame, (nw, nh), interpolation=cv2.INTER_LINEAR)

    # One pass per channel: uint8 BGR (HWC) -> float32 RGB (CHW) scaled to 0..1, written straight
    # into the padded tensor; only the pad strips are filled separately.
    tensor = np.empty((1, 3, ih, iw), np.float32)
    pad = np.float32(PAD_VALUE / 255.0)
    tensor[..., :top, :] = pad
    tensor[..., top + nh :, :] = pad
    tensor[..., top : top + nh, :left] = pad
    tensor[..., top : top + nh, left + nw :] = pad
    inside = tensor[0, :, top : top + nh, left : left + nw]  # (3, nh, nw) view
    np.multiply(frame.transpose(2, 0, 1)[::-1], np.float32(1 / 255.0), out=inside)
    return tensor, Letterbox(float(gain), float(left), float(top), (ih, iw), (fh, fw))
