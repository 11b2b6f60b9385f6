"""Drawing boxes and distances on frames.

`BoxAnnotator` is configured once and then `annotate(frame, detections) -> frame` (a new array;
the input is never drawn on). Each box is coloured by its distance, red when near through
yellow to green when far, grey when the distance is unknown; its label reads
"car 0.87 12.3 m". With tracking, the label starts with the track id and ends with the time to
collision ("#4 car 0.87 12.3 m TTC 3.1 s"); an in-path vehicle in `caution` is drawn orange and
in `danger` red and thicker, and a danger puts a red banner across the top of the frame. Line
width and font size follow the frame size, so labels stay readable on a 1242x375 KITTI frame and
on a 1920x1080 dashcam frame alike.
"""

from __future__ import annotations

import colorsys
import math

import numpy as np

from monodist.detections import Detections

Color = tuple[int, int, int]  # B, G, R
UNKNOWN_COLOR: Color = (160, 160, 160)
WARNING_COLORS: dict[int, Color] = {1: (0, 165, 255), 2: (0, 0, 255)}  # caution orange, danger red


def distance_color(distance_m: float, near_m: float = 5.0, far_m: float = 50.0) -> Color:
    """BGR colour of a distance: red at `near_m` or closer, green at `far_m` or beyond.

    The hue runs linearly in log-distance (doubling the distance moves the colour by the same
    amount anywhere in the range), through yellow; NaN gives grey.
    """
    if not math.isfinite(distance_m):
        return UNKNOWN_COLOR
    d = min(max(distance_m, near_m), far_m)
    t = math.log(d / near_m) / math.log(far_m / near_m)
    r, g, b = colorsys.hsv_to_rgb(t / 3.0, 1.0, 1.0)  # hue 0 (red) .. 1/3 (green)
    return int(b * 255), int(g * 255), int(r * 255)


def _text_color(background: Color) -> Color:
    b, g, r = background
    luma = 0.114 * b + 0.587 * g + 0.299 * r
    return (0, 0, 0) if luma > 110 else (255, 255, 255)


# An interval wider than this share of its distance says little: the label shows "~18 m?"
# instead of a +- (a 90 % interval of 12-24 m around 18 m is already +-33 %).
UNCERTAIN_REL_WIDTH = 0.7


def distance_text(distance_m: float, lo_m: float = math.nan, hi_m: float = math.nan) -> str:
    """'12.3 m +-1.1' (half the 90 % interval), '~18 m?' when the interval is very wide, or
    '12.3 m' without one; '' without a distance."""
    if not math.isfinite(distance_m):
        return ""
    if math.isnan(lo_m) or math.isnan(hi_m):
        return f"{distance_m:.1f} m"
    width = hi_m - lo_m
    if not width <= UNCERTAIN_REL_WIDTH * distance_m:  # inf: unbounded
        return f"~{distance_m:.0f} m?"
    return f"{distance_m:.1f} m +-{width / 2:.1f}"


def box_label(
    name: str,
    score: float,
    distance_m: float,
    track_id: int | None = None,
    ttc_s: float = math.nan,
    distance_lo_m: float = math.nan,
    distance_hi_m: float = math.nan,
) -> str:
    """'car 0.87 12.3 m +-1.1' ('car 0.87' without a distance; '#4 car ...' with a track id;
    '... TTC 3.1 s' with a time to collision; see `distance_text` for the interval)."""
    label = f"{name} {score:.2f}"
    text = distance_text(distance_m, distance_lo_m, distance_hi_m)
    if text:
        label += f" {text}"
    if track_id is not None and track_id >= 0:
        label = f"#{track_id} {label}"
    if math.isfinite(ttc_s):
        label += f" TTC {ttc_s:.1f} s"
    return label


class BoxAnnotator:
    """Draws each box with its label, coloured by distance.

    thickness / font_scale: fixed values, or None to scale with the frame (about 2 px and 0.6 on
    a 1280x720 frame). near_m / far_m: the distances that get pure red and pure green.
    """

    def __init__(
        self,
        *,
        thickness: int | None = None,
        font_scale: float | None = None,
        near_m: float = 5.0,
        far_m: float = 50.0,
        labels: bool = True,
    ) -> None:
        if not 0 < near_m < far_m:
            raise ValueError(f"need 0 < near_m < far_m, got {near_m}, {far_m}")
        self.thickness = thickness
        self.font_scale = font_scale
        self.near_m = near_m
        self.far_m = far_m
        self.labels = labels

    def _sizes(self, height: int, width: int) -> tuple[int, float]:
        size = math.sqrt(height * width)  # 960 for 1280x720, 682 for KITTI 1242x375
        thickness = self.thickness or max(1, round(size / 500))
        font_scale = self.font_scale or max(0.35, size / 1500)
        return thickness, font_scale

    def annotate(self, frame: np.ndarray, detections: Detections) -> np.ndarray:
        """A copy of the (H, W, 3) uint8 BGR frame with the detections drawn on it."""
        import cv2

        scene = frame.copy()
        h, w = scene.shape[:2]
        thickness, font_scale = self._sizes(h, w)
        font = cv2.FONT_HERSHEY_SIMPLEX
        text_thickness = max(1, thickness - 1)
        track_ids = detections.data.get("track_id")
        warning = detections.data.get("warning", np.zeros(len(detections), np.int64))
        ttc = detections.data.get("ttc_s", np.full(len(detections), np.nan))
        lo, hi = detections.distance_lo_m, detections.distance_hi_m
        # Draw far boxes first so near ones (which matter more) end up on top.
        order = np.argsort(-np.nan_to_num(detections.distance_m, nan=np.inf), kind="stable")
        for i in order:
            x1, y1, x2, y2 = (round(float(v)) for v in detections.xyxy[i])
            distance = float(detections.distance_m[i])
            level = int(warning[i])
            color = WARNING_COLORS.get(level) or distance_color(distance, self.near_m, self.far_m)
            line = thickness * (2 if level == 2 else 1)
            cv2.rectangle(scene, (x1, y1), (x2, y2), color, line)  # axis-aligned: no AA
            if not self.labels:
                continue
            track = None if track_ids is None else int(track_ids[i])
            name = detections.names[detections.class_id[i]]
            label = box_label(
                name, float(detections.score[i]), distance, track, float(ttc[i]),
                float(lo[i]), float(hi[i]),
            )  # fmt: skip
            (tw, th), baseline = cv2.getTextSize(label, font, font_scale, text_thickness)
            pad = max(1, thickness)
            box_h = th + baseline + 2 * pad
            # Above the box when there is room, else just inside its top edge.
            top = y1 - box_h if y1 - box_h >= 0 else y1
            left = min(max(x1, 0), max(0, w - tw - 2 * pad))
            cv2.rectangle(scene, (left, top), (left + tw + 2 * pad, top + box_h), color, -1)
            cv2.putText(
                scene,
                label,
                (left + pad, top + pad + th),
                font,
                font_scale,
                _text_color(color),
                text_thickness,
                cv2.LINE_AA,
            )
        danger = warning == 2
        if danger.any():
            self._banner(scene, float(np.nanmin(np.where(danger, ttc, np.nan))), font_scale)
        return scene

    def _banner(self, scene: np.ndarray, ttc_s: float, font_scale: float) -> None:
        """A red band across the top: 'COLLISION WARNING  TTC 1.8 s'."""
        import cv2

        text = "COLLISION WARNING" + (f"  TTC {ttc_s:.1f} s" if math.isfinite(ttc_s) else "")
        scale = font_scale * 1.4
        weight = max(2, round(scale * 2))
        (tw, th), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, weight)
        band = th + baseline + 2 * max(4, th // 3)
        overlay = scene.copy()
        cv2.rectangle(overlay, (0, 0), (scene.shape[1], band), WARNING_COLORS[2], -1)
        cv2.addWeighted(overlay, 0.75, scene, 0.25, 0, dst=scene)
        x = max(0, (scene.shape[1] - tw) // 2)
        y = (band + th) // 2
        white = (255, 255, 255)
        cv2.putText(
            scene, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, white, weight, cv2.LINE_AA
        )

    __call__ = annotate
