"""Camera intrinsics: the pinhole numbers every distance in monodist depends on.

A distance from a box (Z = fy * H / h) is only as good as fy, so intrinsics are never guessed:
they come from a calibration file (`load_calib`, every format met in practice, detected by
content), from `--fx/--fy/--cx/--cy`, or from a horizontal field of view `--hfov`.
`CalibrationSource` turns those CLI options into intrinsics for each frame (rescaled to the
frame's size), and `Undistorter` removes lens distortion when the calibration carries
coefficients, keeping the same camera matrix so fx/fy still hold for the undistorted frame.

Pixel convention (OpenCV's): pixel centres sit at integer coordinates, so an image of width W
spans -0.5 .. W - 0.5 and its centre is (W - 1) / 2.

This module needs numpy only at import; OpenCV is imported when YAML/XML is parsed or a frame is
undistorted.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from monodist.errors import MonodistError, shorten

_log = logging.getLogger(__name__)

# OpenCV accepts these many distortion coefficients: (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4
# [, tx, ty]]]]).
_DIST_LENGTHS = (4, 5, 8, 12, 14)

# Plausible pinhole numbers. A value outside is a broken or mistyped calibration (wrong units, a
# matrix scaled by 1e6, a corrupt file), and passing it on gives absurd or infinite distances and
# numpy overflow warnings far from the cause, so it is refused where it enters.
MIN_FOCAL_PX = 1.0  # fx = 1 px: a 1000 px wide image would span +-89.9 degrees; no pinhole does
MAX_FOCAL_PX = 1e6  # fx = 1e6 px: a 4000 px wide image spans 0.23 degrees (a telescope)
MAX_PIXELS = 1_000_000  # bound on |cx|, |cy| and on an image side, in pixels
MAX_DIST_COEFF = 1e6  # bound on |coefficient|; real lenses stay within about +-1e3
# --hfov: a pinhole image cannot hold 180 degrees (fx -> 0 there); fisheye views need a fisheye
# calibration, which monodist does not model. 1 degree already gives fx > 1e5 px on a 4K frame.
HFOV_RANGE_DEG = (1.0, 170.0)
# A principal point more than this fraction of the frame from its centre is worth a warning:
# KITTI's sits within 2 %; a calibration of another image size or crop is usually far off.
MAX_CENTRE_OFFSET = 0.25
# The horizontal view a frame's fx may give it: wider than --hfov takes (a scaled calibration
# rounds), but no pinhole lens reaches 180 degrees (fx -> 0) or a fraction of a degree.
FRAME_HFOV_DEG = (0.5, 175.0)


class IntrinsicsError(MonodistError, ValueError):
    """Implausible or malformed intrinsics.

    A MonodistError, so whatever builds intrinsics (a file, a flag, a rescale to a tiny frame)
    gives the user one line, and a ValueError, for code that builds Intrinsics from numbers.
    """


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one camera, in pixels of an image of `image_size` (if known).

    image_size: (width, height) the numbers belong to; None when the file does not say (KITTI
    object calib), in which case they are taken to belong to whatever frame they are used with.
    dist_coeffs: OpenCV order (k1, k2, p1, p2[, k3, ...]); empty means no distortion.
    source: where the numbers came from, e.g. "000001.txt:P2", for messages and logs.

    Construction checks that the numbers are finite and plausible, and raises IntrinsicsError
    (prefixed by `source`) otherwise: MIN_FOCAL_PX <= fx, fy <= MAX_FOCAL_PX (1 px to 1e6 px),
    |cx|, |cy| <= MAX_PIXELS (1e6 px), image sides 1 to MAX_PIXELS, and 4, 5, 8, 12 or 14 finite
    distortion coefficients of magnitude up to MAX_DIST_COEFF (1e6).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    image_size: tuple[int, int] | None = None
    dist_coeffs: tuple[float, ...] = ()
    source: str = ""

    def __post_init__(self) -> None:
        # Coerce numpy scalars to plain floats/ints so instances compare and hash by value.
        set_ = object.__setattr__
        try:
            for name in ("fx", "fy", "cx", "cy"):
                set_(self, name, float(getattr(self, name)))
            dist = tuple(float(v) for v in self.dist_coeffs)
            if self.image_size is not None:
                set_(self, "image_size", _image_size(self.image_size))
        except IntrinsicsError as e:
            raise IntrinsicsError(e.message, path=self.source or None) from None
        except (TypeError, ValueError, OverflowError) as e:
            raise IntrinsicsError(
                f"intrinsics must be numbers ({e})", self.source or None
            ) from None
        set_(self, "dist_coeffs", dist)
        problem = _pinhole_problem(self.fx, self.fy, self.cx, self.cy) or _dist_problem(dist)
        if problem:
            raise IntrinsicsError(problem, path=self.source or None)

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (float64)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero (all zeros means a pinhole camera)."""
        return any(v != 0.0 for v in self.dist_coeffs)

    def scaled_to(self, width: int, height: int) -> Intrinsics:
        """These intrinsics for the same camera with its image resized to `width` x `height`.

        x and y are scaled separately (sx = width / w0, sy = height / h0). With pixel centres at
        integer coordinates, a resize maps u to (u + 0.5) * s - 0.5, so the principal point moves
        that way (up to half a pixel from plain cx * sx). Distortion coefficients act on
        normalised coordinates and do not change. A no-op when `image_size` is unknown or equal.
        """
        size = _image_size((width, height))
        if self.image_size is None or self.image_size == size:
            return self
        sx = size[0] / self.image_size[0]
        sy = size[1] / self.image_size[1]
        try:
            return replace(
                self,
                fx=self.fx * sx,
                fy=self.fy * sy,
                cx=(self.cx + 0.5) * sx - 0.5,
                cy=(self.cy + 0.5) * sy - 0.5,
                image_size=size,
            )
        except IntrinsicsError as e:  # e.g. a 4K calibration on a 2-pixel frame
            w0, h0 = self.image_size
            message = f"rescaled from {w0}x{h0} to {size[0]}x{size[1]}, {e.message}"
            raise IntrinsicsError(message, path=e.path) from None

    @classmethod
    def from_hfov(cls, hfov_deg: float, width: int, height: int) -> Intrinsics:
        """Intrinsics of an ideal camera whose image `width` spans `hfov_deg` degrees.

        fx = (width / 2) / tan(hfov / 2), square pixels (fy = fx), principal point at the image
        centre ((width - 1) / 2, (height - 1) / 2), no distortion. `hfov_deg` must lie in
        HFOV_RANGE_DEG (1 to 170 degrees): near 180 the focal length goes to zero and distances
        to infinity, and such wide views are fisheye images, which a pinhole cannot describe.
        """
        problem = _hfov_problem(hfov_deg)
        if problem:
            raise IntrinsicsError(f"horizontal field of view {problem}")
        w, h = _image_size((width, height))
        f = (w / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(
            fx=f,
            fy=f,
            cx=(w - 1) / 2.0,
            cy=(h - 1) / 2.0,
            image_size=(w, h),
            source=f"--hfov {hfov_deg:g}",
        )


def _hfov_problem(hfov_deg: float) -> str | None:
    """What is wrong with a horizontal field of view, or None (the same text for API and CLI)."""
    lo, hi = HFOV_RANGE_DEG
    if math.isfinite(hfov_deg) and lo <= hfov_deg <= hi:
        return None
    return (
        f"must be between {lo:g} and {hi:g} degrees (a pinhole camera; wider lenses are fisheye "
        f"and need a calibration file), got {hfov_deg:g}"
    )


def _pinhole_problem(fx: float, fy: float, cx: float, cy: float) -> str | None:
    """Why fx, fy, cx, cy cannot be a real camera's, or None when they can."""
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        return f"intrinsics must be finite, got fx={fx:g}, fy={fy:g}, cx={cx:g}, cy={cy:g}"
    if fx <= 0 or fy <= 0:
        return f"focal lengths must be positive, got fx={fx:g}, fy={fy:g}"
    for name, f in (("fx", fx), ("fy", fy)):
        if not MIN_FOCAL_PX <= f <= MAX_FOCAL_PX:
            return (
                f"focal length {name}={f:g} px is implausible: expected {MIN_FOCAL_PX:g} to "
                f"{MAX_FOCAL_PX:,.0f} px (is it in pixels?)"
            )
    if max(abs(cx), abs(cy)) > MAX_PIXELS:
        return (
            f"principal point ({cx:g}, {cy:g}) is implausible: expected within +-{MAX_PIXELS:,} px"
        )
    return None


def _dist_problem(dist: tuple[float, ...]) -> str | None:
    """Why these cannot be OpenCV distortion coefficients, or None when they can."""
    if dist and len(dist) not in _DIST_LENGTHS:
        return f"distortion needs 4, 5, 8, 12 or 14 coefficients (OpenCV order), got {len(dist)}"
    if not all(math.isfinite(v) for v in dist):
        return f"distortion coefficients must be finite, got {', '.join(f'{v:g}' for v in dist)}"
    if any(abs(v) > MAX_DIST_COEFF for v in dist):
        values = ", ".join(f"{v:g}" for v in dist)
        return f"distortion coefficients are implausible (beyond +-{MAX_DIST_COEFF:g}): {values}"
    return None


def _image_size(size: Iterable[Any]) -> tuple[int, int]:
    """(width, height) as two ints from 1 to MAX_PIXELS; raises IntrinsicsError otherwise."""
    values = tuple(size)
    if len(values) != 2:
        raise IntrinsicsError(f"image size must be (width, height), got {len(values)} values")
    out = []
    for v in values:
        try:
            f = float(v)
        except (TypeError, ValueError, OverflowError):
            f = math.nan
        if not (math.isfinite(f) and 1 <= f <= MAX_PIXELS and f == round(f)):
            shown = ", ".join(shorten(str(v)) for v in values)
            raise IntrinsicsError(
                f"image size must be two integers from 1 to {MAX_PIXELS:,}, got ({shown})"
            )
        out.append(round(f))
    return out[0], out[1]


# ----------------------------------------------------------------------------------------------
# Calibration files


def load_calib(path: Path, camera: str = "P2") -> Intrinsics:
    """Intrinsics from a calibration file in any supported format, detected by content.

    Formats: KITTI object / tracking calib (`P0:`..`P3:`, picks `camera`), KITTI raw
    `calib_cam_to_cam.txt` (`P_rect_0i` with `S_rect_0i`, or `K_0i` with `D_0i` for
    unrectified images), a bare 3x4 / 4x4 projection matrix (12 / 16 numbers) or 3x3 camera
    matrix (9 numbers), and OpenCV-style JSON / YAML / XML (`camera_matrix` or `K`, optional
    distortion and image size). `camera` only matters for KITTI files, which hold several
    cameras. Every problem is a `MonodistError` naming the file.
    """
    path = Path(path)
    text = _read_text(path)
    stripped = text.strip()
    if stripped.startswith("{"):
        return _load_json(path, stripped)
    if _is_number(stripped.split(None, 1)[0]):
        return _load_bare(path, stripped)
    entries = _kitti_entries(stripped)
    if entries is not None:
        return _load_kitti(path, entries, camera)
    return _load_filestorage(path, text)


def _read_text(path: Path) -> str:
    if not path.exists():
        raise MonodistError("calibration file not found", path=path)
    if path.is_dir():
        raise MonodistError("expected a calibration file, got a folder", path=path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise MonodistError("calibration file is not text (UTF-8)", path=path) from None
    except OSError as e:
        raise MonodistError(f"cannot read calibration file: {e.strerror}", path=path) from None
    if not text.strip():
        raise MonodistError("calibration file is empty", path=path)
    return text


# A number as calibration files write it. float() also takes "1_000", " 12", non-ASCII digits
# and "infinity"; a file holding those is not what it seems, so they are non-numeric here. nan
# and inf are matched so that they get their own message. No two parts can match the same
# digits (not `\d+\.?\d*`), so a failing match is linear: 20,000 digits and a letter took 15 s
# with the ambiguous form.
_NUMBER = re.compile(
    r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf|infinity)",
    flags=re.IGNORECASE | re.ASCII,
)


def _is_number(token: str) -> bool:
    return _NUMBER.fullmatch(token) is not None


def _listing(names: Iterable[Any], limit: int = 8) -> str:
    """The first `limit` names, shortened, for 'the file has: ...' messages."""
    shown = [shorten(str(n), 24) for n in names]
    more = f" and {len(shown) - limit} more" if len(shown) > limit else ""
    return ", ".join(shown[:limit]) + more or "nothing"


def _numbers(values: Iterable[Any], what: str, path: Path) -> np.ndarray:
    """Values as a float64 array; non-numeric or non-finite values are a MonodistError."""
    out = []
    for v in values:
        f = math.nan
        if isinstance(v, str) and _is_number(v.strip()):
            f = float(v)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            try:
                f = float(v)
            except OverflowError:  # an integer with hundreds of digits (JSON allows it)
                f = math.inf
        else:
            raise MonodistError(f"{what} has a non-numeric value {shorten(repr(v))}", path=path)
        if not math.isfinite(f):
            raise MonodistError(f"{what} has a non-finite value ({shorten(str(v))})", path=path)
        out.append(f)
    return np.array(out, dtype=np.float64)


def _make(path: Path, what: str, **fields: Any) -> Intrinsics:
    """Intrinsics(**fields), with validation errors turned into a MonodistError naming the file."""
    try:
        return Intrinsics(**fields)
    except IntrinsicsError as e:
        raise MonodistError(f"{what} gives invalid intrinsics: {e.message}", path=path) from None


def _from_matrix(
    m: np.ndarray,
    what: str,
    path: Path,
    image_size: tuple[int, int] | None = None,
    dist: tuple[float, ...] = (),
) -> Intrinsics:
    """Intrinsics from a 3x3 camera matrix or a rectified 3x4 projection matrix P = K [I | t].

    The third row must be [0, 0, s(, t)]: anything else means the matrix includes a rotation
    and P[0,0] would not be fx. Scale is normalised by s (P is defined up to scale). Skew
    (m[0,1]) is not modelled: it is warned about when it moves points near the frame's top or
    bottom edge sideways by a pixel or more.
    """
    s = m[2, 2]
    tol = 1e-6 * max(1.0, float(np.abs(m[:, :3]).max()))
    if s == 0 or abs(m[2, 0]) > tol or abs(m[2, 1]) > tol:
        kind = "projection" if m.shape[1] == 4 else "camera"
        raise MonodistError(
            f"{what} is not a pinhole {kind} matrix: its third row must start [0, 0, 1], "
            f"got {m[2].tolist()}",
            path=path,
        )
    with np.errstate(all="ignore"):  # a tiny s overflows: inf is then refused by Intrinsics
        m = m / s
        # x = fx X/Z + skew Y/Z + cx: ignoring skew shifts a point by skew (v - cy) / fy px
        shift = abs(m[0, 1] * m[1, 2] / m[1, 1]) if m[1, 1] else 0.0
    if np.isfinite(shift) and shift >= 1.0:
        _log.warning(
            "%s: %s has skew %.3g px, which monodist does not model: lateral positions near "
            "the frame's top and bottom are off by up to %.1f px",
            path.name, what, m[0, 1], shift,
        )  # fmt: skip
    return _make(
        path,
        what,
        fx=m[0, 0],
        fy=m[1, 1],
        cx=m[0, 2],
        cy=m[1, 2],
        image_size=image_size,
        dist_coeffs=dist,
        source=f"{path.name}:{what}",
    )


def _load_bare(path: Path, text: str) -> Intrinsics:
    """A file holding only numbers: P as 3x4 (12) or 4x4 (16), or K as 3x3 (9), row-major."""
    values = _numbers(text.split(), "the matrix", path)
    shapes = {9: (3, 3), 12: (3, 4), 16: (4, 4)}
    if values.size not in shapes:
        raise MonodistError(
            f"a bare matrix needs 12 (3x4 P), 16 (4x4 P) or 9 (3x3 K) numbers, found {values.size}",
            path=path,
        )
    m = values.reshape(shapes[values.size])[:3]
    intr = _from_matrix(m, "P" if m.shape[1] == 4 else "K", path)
    return replace(intr, source=path.name)


# KITTI lines: a key, then a colon (object, raw) or just whitespace (tracking: `R_rect 0.99 ...`).
_KITTI_LINE = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?::\s*|\s+)(.*)")
_KITTI_KEY = re.compile(
    r"P\d|P_rect_\d\d|[KDSRT]_\d\d|S_rect_\d\d|R_rect_\d\d|R0_rect|R_rect"
    r"|Tr_velo_to_cam|Tr_velo_cam|Tr_imu_to_velo|Tr_imu_velo|Tr_cam_to_road|calib_time"
)


def _kitti_entries(text: str) -> dict[str, list[list[str]]] | None:
    """KITTI `key: values` lines as {key: [tokens per occurrence]}, or None if not KITTI.

    It is KITTI when every line is `key[:] values` with plain values (no YAML brackets, tags or
    nested maps) and at least one key is a KITTI matrix name.
    """
    entries: dict[str, list[list[str]]] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        match = _KITTI_LINE.fullmatch(line)
        if match is None:
            return None
        key, value = match.groups()
        if not value or value[0] in "[{!&*|>'\"":
            return None
        entries.setdefault(key, []).append(value.split())
    if not any(_KITTI_KEY.fullmatch(key) for key in entries):
        return None
    return entries


def _camera_index(camera: str, path: Path) -> tuple[str, int]:
    """('P' | 'K', index) from a camera name: P2, P_rect_02 (rectified) or K_02 (unrectified)."""
    match = re.fullmatch(r"(?:(P)(?:_rect_)?|(K)_)0?(\d)", camera.strip(), flags=re.IGNORECASE)
    if match is None:
        raise MonodistError(
            f"unknown camera {camera!r}: use P0..P3 (KITTI object/tracking), "
            "P_rect_00..P_rect_03 or K_00..K_03 (KITTI raw)",
            path=path,
        )
    kind = "P" if match.group(1) else "K"
    return kind, int(match.group(3))


def _load_kitti(path: Path, entries: dict[str, list[list[str]]], camera: str) -> Intrinsics:
    """Pick one camera from a KITTI object, tracking or raw cam-to-cam file.

    Rectified cameras: object/tracking `P<i>` or raw `P_rect_0<i>` (image size from
    `S_rect_0<i>`, raw only). Rectified images have no distortion, so raw `D_0<i>` is *not*
    applied to them. Unrectified raw cameras: `K_0<i>` with `D_0<i>` and `S_0<i>`.
    """
    kind, i = _camera_index(camera, path)
    if kind == "P":
        candidates = (f"P{i}", f"P_rect_0{i}")
        key = next((k for k in candidates if k in entries), None)
        if key is None:
            raise MonodistError(
                f"no {' or '.join(candidates)} in the calibration file "
                f"(it has: {_listing(entries)})",
                path=path,
            )
        size_key, dist_key, shape = f"S_rect_0{i}", None, (3, 4)
    else:
        key = f"K_0{i}"
        if key not in entries:
            raise MonodistError(
                f"no {key} in the calibration file (it has: {_listing(entries)})", path=path
            )
        size_key, dist_key, shape = f"S_0{i}", f"D_0{i}", (3, 3)

    m = _kitti_values(entries, key, path, shape[0] * shape[1]).reshape(shape)
    size = None
    if size_key in entries:
        s = _kitti_values(entries, size_key, path, 2)
        try:
            size = _image_size(s)
        except IntrinsicsError as e:
            raise MonodistError(f"{size_key}: {e.message}", path=path) from None
    dist: tuple[float, ...] = ()
    if dist_key is not None and dist_key in entries:
        dist = tuple(_numbers(_only(entries, dist_key, path), dist_key, path).tolist())
    return _from_matrix(m, key, path, image_size=size, dist=dist)


def _only(entries: dict[str, list[list[str]]], key: str, path: Path) -> list[str]:
    if len(entries[key]) > 1:
        raise MonodistError(
            f"{key} appears {len(entries[key])} times (which one holds?)", path=path
        )
    return entries[key][0]


def _kitti_values(entries: dict[str, list[list[str]]], key: str, path: Path, n: int) -> np.ndarray:
    values = _numbers(_only(entries, key, path), key, path)
    if values.size != n:
        raise MonodistError(f"{key} has {values.size} values, expected {n}", path=path)
    return values


# OpenCV-style mappings (JSON, YAML, XML). Names seen in OpenCV samples, ROS camera_info,
# ROS 2 CameraInfo messages (k, d), nuScenes (camera_intrinsic) and hand-written files.
_K_KEYS = ("camera_matrix", "K", "k", "camera_intrinsic", "cameraMatrix", "intrinsic_matrix")
_D_KEYS = ("dist_coeffs", "distortion_coefficients", "D", "d", "distCoeffs", "dist")
# Distortion models that are OpenCV's pinhole model (cv2.undistort); fisheye models are not.
_PINHOLE_MODELS = ("plumb_bob", "rational_polynomial", "radtan", "radial-tangential", "opencv")


# Mappings deeper than this are no calibration (a matrix is a list of lists inside a map).
_MAX_DEPTH = 16


class _DuplicateKey(Exception):
    """A key given twice in one JSON object (json.loads would silently keep the last)."""


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _load_json(path: Path, text: str) -> Intrinsics:
    try:
        data = json.loads(text, object_pairs_hook=_unique_keys)
    except _DuplicateKey as e:
        raise MonodistError(
            f"key '{shorten(str(e))}' appears twice (which one holds?)", path
        ) from None
    except json.JSONDecodeError as e:
        raise MonodistError(f"invalid JSON: {e.msg} (line {e.lineno})", path=path) from None
    except (ValueError, RecursionError) as e:  # a 5000-digit number; arrays nested 1000 deep
        raise MonodistError(f"invalid JSON: {shorten(str(e), 80)}", path=path) from None
    if not isinstance(data, dict):
        raise MonodistError("JSON calibration must be an object", path=path)
    return _from_mapping(path, data)


def _load_filestorage(path: Path, text: str) -> Intrinsics:
    """YAML (OpenCV `%YAML` with `!!opencv-matrix`, ROS camera_info, plain) or OpenCV XML."""
    import cv2

    unknown = (
        "unknown calibration format: expected KITTI lines (P2: 12 numbers), a line of 12 or 16 "
        "numbers, or OpenCV YAML/JSON with camera_matrix"
    )
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError):
        # cv2 reports parse errors as cv2.error, or as SystemError from the constructor.
        raise MonodistError(unknown, path=path) from None
    try:
        root = fs.root()
        if not (fs.isOpened() and root.isMap()):
            raise MonodistError(unknown, path=path)
        data = _node_to_python(root, path)
    except cv2.error:
        raise MonodistError(unknown, path=path) from None
    finally:
        fs.release()
    return _from_mapping(path, data)


def _node_to_python(node: Any, path: Path, depth: int = 0) -> Any:
    """A cv2.FileNode as plain dict / list / float / int / str.

    A key twice in one map is an error (cv2 keeps both and getNode would pick one silently),
    and so is nesting deeper than _MAX_DEPTH (no calibration is; it bounds the recursion).
    """
    if depth > _MAX_DEPTH:
        raise MonodistError(f"nested more than {_MAX_DEPTH} levels deep", path=path)
    if node.isMap():
        out: dict[str, Any] = {}
        names = node.keys()  # a FileNode is not iterable
        for key in names:
            if key in out:
                raise MonodistError(f"key '{shorten(key)}' appears twice (which one holds?)", path)
            out[key] = _node_to_python(node.getNode(key), path, depth + 1)
        return out
    if node.isSeq():
        return [_node_to_python(node.at(i), path, depth + 1) for i in range(node.size())]
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    return None


def _flatten(value: Any) -> list[Any]:
    """The leaves of nested lists, in order (iterative: deep JSON must not exhaust the stack)."""
    out: list[Any] = []
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, (list, tuple)):
            stack.extend(reversed(item))
        else:
            out.append(item)
    return out


def _matrix_values(value: Any, what: str, path: Path) -> np.ndarray:
    """Numbers of a matrix given as a (nested) list or as OpenCV's {"rows", "cols", "data"}."""
    if isinstance(value, Mapping):
        if "data" not in value:
            raise MonodistError(f"{what} has no 'data'", path=path)
        values = _numbers(_flatten(value["data"]), what, path)
        rows, cols = value.get("rows"), value.get("cols")
        if rows is not None and cols is not None:
            shape = _numbers([rows, cols], f"{what} rows/cols", path)
            if not all(1 <= n <= 16 and n == round(n) for n in shape):
                raise MonodistError(
                    f"{what} rows/cols must be integers from 1 to 16, got "
                    f"{shorten(str(rows))}x{shorten(str(cols))}",
                    path=path,
                )
            if round(shape[0]) * round(shape[1]) != values.size:
                raise MonodistError(
                    f"{what} says {round(shape[0])}x{round(shape[1])} but has {values.size} values",
                    path=path,
                )
        return values
    return _numbers(_flatten(value), what, path)


def _one_key(data: Mapping[str, Any], keys: tuple[str, ...], path: Path) -> str | None:
    """The one of `keys` the mapping uses (aliases such as K / camera_matrix), None if none.

    Two aliases with different values are an error: which one the user meant is a guess.
    """
    present = [k for k in keys if k in data]
    for other in present[1:]:
        if data[other] != data[present[0]]:
            raise MonodistError(
                f"both {present[0]} and {other} are given, with different values", path=path
            )
    return present[0] if present else None


def _from_mapping(path: Path, data: Mapping[str, Any]) -> Intrinsics:
    """Intrinsics from a parsed JSON / YAML / XML mapping."""
    k_key = _one_key(data, _K_KEYS, path)
    if k_key is not None:
        k = _matrix_values(data[k_key], k_key, path)
        if k.size != 9:
            raise MonodistError(f"{k_key} has {k.size} values, expected 9 (3x3)", path=path)
        matrix = k.reshape(3, 3)
        what = k_key
    elif all(name in data for name in ("fx", "fy", "cx", "cy")):
        fx, fy, cx, cy = _numbers([data[n] for n in ("fx", "fy", "cx", "cy")], "fx/fy/cx/cy", path)
        matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        what = "fx/fy/cx/cy"
    else:
        raise MonodistError(
            f"no camera matrix: expected one of {', '.join(_K_KEYS)} (or fx, fy, cx, cy); "
            f"the file has: {_listing(data)}",
            path=path,
        )

    model = data.get("distortion_model")
    if isinstance(model, str) and model and model.lower() not in _PINHOLE_MODELS:
        raise MonodistError(
            f"distortion_model '{shorten(model)}' is not supported: monodist undistorts with "
            f"OpenCV's pinhole model ({', '.join(_PINHOLE_MODELS)})",
            path=path,
        )
    d_key = _one_key(data, _D_KEYS, path)
    dist = () if d_key is None else tuple(_matrix_values(data[d_key], d_key, path).tolist())

    size = None
    try:
        if "image_size" in data:
            size = _image_size(_numbers(_flatten(data["image_size"]), "image_size", path))
        else:  # ROS camera_info YAML: image_width/height; ROS 2 CameraInfo, flat JSON: width/height
            for w, h in (("image_width", "image_height"), ("width", "height")):
                if w in data and h in data:
                    size = _image_size(_numbers([data[w], data[h]], f"{w}/{h}", path))
                    break
    except IntrinsicsError as e:
        raise MonodistError(e.message, path=path) from None
    return _from_matrix(matrix, what, path, image_size=size, dist=dist)


# ----------------------------------------------------------------------------------------------
# Per-frame resolution from CLI options

_NO_INTRINSICS = (
    "no camera intrinsics: pass --calib FILE, --fx ..., or --hfov DEG; "
    "distances without intrinsics are meaningless"
)


class CalibrationSource:
    """Intrinsics for each frame, from whichever of --calib / --fx.. / --hfov the user gave.

    `for_frame` returns intrinsics in the frame's own pixels: a calibration made for another
    image size is rescaled (`Intrinsics.scaled_to`), and intrinsics without a known size are
    taken to belong to the frame. Parsed files are cached, so a file is read once per run.
    """

    def __init__(
        self, resolve: Callable[[Path | None, int, int], Intrinsics], description: str
    ) -> None:
        # resolve(image_path, width, height) -> intrinsics as calibrated (any image size);
        # for_frame rescales them to the frame.
        self._resolve = resolve
        self.description = description
        self._undistorters: dict[Intrinsics, Undistorter] = {}
        self._warned: set[tuple[str, tuple[int, int]]] = set()

    @classmethod
    def fixed(cls, intrinsics: Intrinsics) -> CalibrationSource:
        """The same intrinsics for every frame (rescaled to each frame's size)."""
        return cls(lambda _path, _w, _h: intrinsics, intrinsics.source or "fixed intrinsics")

    @classmethod
    def from_options(
        cls,
        calib: Path | None = None,
        camera: str = "P2",
        fx: float | None = None,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        hfov: float | None = None,
    ) -> CalibrationSource:
        """Build from the CLI options; conflicting or missing options are a MonodistError.

        --calib FILE: one calibration for all frames (parsed now, so errors come before any
        frame). --calib DIR: DIR/<image stem>.txt for each image (KITTI object folders carry one
        calib per frame). --fx [--fy] [--cx --cy]: fy defaults to fx, cx/cy to the frame centre.
        --hfov DEG: an ideal camera with that horizontal field of view, HFOV_RANGE_DEG (1 to 170
        degrees). Focal lengths and principal points are held to Intrinsics' bounds here, so a
        bad flag fails before the first frame.
        """
        manual = {"--fx": fx, "--fy": fy, "--cx": cx, "--cy": cy}
        given = [flag for flag, v in manual.items() if v is not None]
        if calib is not None:
            if given or hfov is not None:
                flags = ", ".join([*given, *(["--hfov"] if hfov is not None else [])])
                raise MonodistError(f"pass either --calib or {flags}, not both")
            return cls._from_calib_path(Path(calib), camera)
        if hfov is not None:
            if given:
                raise MonodistError(f"pass either --hfov or {', '.join(given)}, not both")
            problem = _hfov_problem(hfov)
            if problem:
                raise MonodistError(f"--hfov {problem}")
            return cls(lambda _path, w, h: Intrinsics.from_hfov(hfov, w, h), f"--hfov {hfov:g}")
        if fx is None:
            if given:
                raise MonodistError(f"{', '.join(given)} need --fx (the focal length in pixels)")
            raise MonodistError(_NO_INTRINSICS)
        for flag, v in manual.items():
            if v is not None and not math.isfinite(v):
                raise MonodistError(f"{flag} must be a finite number, got {v}")
        for flag, v in (("--fx", fx), ("--fy", fy)):
            if v is not None and not MIN_FOCAL_PX <= v <= MAX_FOCAL_PX:
                raise MonodistError(
                    f"{flag} must be a positive focal length in pixels, from {MIN_FOCAL_PX:g} to "
                    f"{MAX_FOCAL_PX:,.0f}, got {v:g}"
                )
        for flag, v in (("--cx", cx), ("--cy", cy)):
            if v is not None and abs(v) > MAX_PIXELS:
                raise MonodistError(f"{flag} must be within +-{MAX_PIXELS:,} px, got {v:g}")
        if (cx is None) != (cy is None):
            raise MonodistError("pass --cx and --cy together (or neither, for the frame centre)")
        fy_ = fx if fy is None else fy
        description = " ".join(f"{flag} {v:g}" for flag, v in manual.items() if v is not None)

        def manual_intrinsics(_path: Path | None, w: int, h: int) -> Intrinsics:
            # Flags are in the frame's own pixels: no image size to rescale from.
            cx_ = (w - 1) / 2.0 if cx is None else cx
            cy_ = (h - 1) / 2.0 if cy is None else cy
            return Intrinsics(fx, fy_, cx_, cy_, image_size=(w, h), source=description)

        return cls(manual_intrinsics, description)

    @classmethod
    def _from_calib_path(cls, calib: Path, camera: str) -> CalibrationSource:
        if calib.is_dir():
            _camera_index(camera, calib)  # a bad --camera fails now, not at the first frame
            cache: dict[Path, Intrinsics] = {}

            def per_image(image_path: Path | None, _w: int, _h: int) -> Intrinsics:
                if image_path is None:
                    raise MonodistError(
                        "--calib DIR gives one calibration per image file, but these frames "
                        "have no file name (a video?): pass --calib FILE",
                        path=calib,
                    )
                expected = calib / f"{Path(image_path).stem}.txt"
                if expected not in cache:
                    if not expected.is_file():
                        raise MonodistError(
                            f"no calibration for image {Path(image_path).name}: "
                            f"expected {expected.name} in the calibration folder",
                            path=expected,
                        )
                    cache[expected] = load_calib(expected, camera)
                return cache[expected]

            return cls(per_image, f"{calib}/<image stem>.txt ({camera})")
        if not calib.exists():
            raise MonodistError("calibration file or folder not found", path=calib)
        intr = load_calib(calib, camera)
        return cls(lambda _path, _w, _h: intr, intr.source)

    def for_frame(self, image_path: Path | None, width: int, height: int) -> Intrinsics:
        """Intrinsics for a frame of `width` x `height` pixels (image_size set to that size).

        image_path: the image file the frame came from (needed by --calib DIR), None for video.
        """
        size = _image_size((width, height))
        intr = self._resolve(image_path, *size)
        if intr.image_size is None:
            intr = replace(intr, image_size=size)
        else:
            if intr.image_size != size:
                self._warn_aspect(intr.source, intr.image_size, size)
            intr = intr.scaled_to(*size)
        self._check_fits(intr, size)
        return intr

    def _check_fits(self, intr: Intrinsics, size: tuple[int, int]) -> None:
        """Refuse intrinsics that cannot belong to this frame, warn (once) of doubtful ones.

        Every distance is f * H / h or comes from rays through (cx, cy): a principal point
        frames away from the frame (cy = -17285 on a 375 px frame) or a field of view no
        pinhole lens has (fx = 1 px: 180 degrees) gave distances of 1e19 m or 0 m, not an error.
        A principal point outside the frame or far from its centre is usually a calibration of
        another image size or crop (KITTI's P2 on a 1280x720 video, or on a quarter-size copy
        of a KITTI frame): distances follow it, so it is said.
        """
        width, height = size
        hfov = math.degrees(2 * math.atan(width / (2 * intr.fx)))
        where = f"{intr.source}: " if intr.source else ""
        if not (-width <= intr.cx <= 2 * width and -height <= intr.cy <= 2 * height):
            raise MonodistError(
                f"{where}principal point ({intr.cx:.1f}, {intr.cy:.1f}) lies far outside the "
                f"{width}x{height} frame: intrinsics of another camera or image size"
            )
        if not FRAME_HFOV_DEG[0] <= hfov <= FRAME_HFOV_DEG[1]:
            raise MonodistError(
                f"{where}fx {intr.fx:g} gives the {width} px wide frame a {hfov:.2f} degree "
                f"view: no pinhole camera has that; intrinsics of another image size?"
            )
        off_x, off_y = abs(intr.cx / width - 0.5), abs(intr.cy / height - 0.5)
        if max(off_x, off_y) > MAX_CENTRE_OFFSET and (intr.source, size) not in self._warned:
            self._warned.add((intr.source, size))
            _log.warning(
                "%sprincipal point (%.0f, %.0f) is far from the centre of the %dx%d frame: "
                "are these intrinsics for this camera and image size? Distances depend on it",
                where,
                intr.cx,
                intr.cy,
                width,
                height,
            )

    def prepare_frame(
        self, frame: np.ndarray, image_path: Path | None = None, size: tuple[int, int] | None = None
    ) -> tuple[np.ndarray, Intrinsics]:
        """(frame, intrinsics) ready for detection and distance.

        The frame is undistorted when the calibration has distortion coefficients; the returned
        intrinsics describe the returned frame (no distortion left). size: (width, height) to
        undistort straight into, when the frame is to be shrunk anyway (for the network): one
        remap of the small frame instead of a remap of the whole one and a resize. A frame with
        nothing to undistort comes back as it is, at its own size, whatever `size` says.
        """
        height, width = frame.shape[:2]
        intr = self.for_frame(image_path, width, height)
        if not intr.has_distortion:
            return frame, intr
        undistort = self._undistorters.get(intr)
        if undistort is None:
            if len(self._undistorters) >= 8:  # bound memory: each holds maps of a frame's size
                self._undistorters.pop(next(iter(self._undistorters)))
            undistort = self._undistorters[intr] = Undistorter(intr)
        out = undistort(frame, size)
        return out, replace(intr, dist_coeffs=()).scaled_to(out.shape[1], out.shape[0])

    def _warn_aspect(self, source: str, calib: tuple[int, int], frame: tuple[int, int]) -> None:
        sx, sy = frame[0] / calib[0], frame[1] / calib[1]
        if abs(sx / sy - 1.0) <= 0.01 or (source, frame) in self._warned:
            return
        self._warned.add((source, frame))
        _log.warning(
            "%s: intrinsics are for %dx%d frames but this one is %dx%d (aspect ratio differs: "
            "sx=%.3f, sy=%.3f); rescaling each axis, which is wrong if the frame was cropped",
            source,
            *calib,
            *frame,
            sx,
            sy,
        )


# ----------------------------------------------------------------------------------------------
# Undistortion


class Undistorter:
    """Removes lens distortion so frames fit the pinhole model the distance step assumes.

    The new camera matrix is the original K (not cv2.getOptimalNewCameraMatrix), so fx, fy, cx,
    cy stay valid for the undistorted frame and distances use the calibrated focal length. The
    price: with barrel distortion (most dashcams) a strip of the original border falls outside
    the output; with pincushion distortion the output corners are black. Remap tables are built
    once per frame size (cv2.initUndistortRectifyMap) and applied with cv2.remap per frame.
    An identity (returns the frame itself) when there are no non-zero coefficients.
    """

    def __init__(self, intrinsics: Intrinsics) -> None:
        self.intrinsics = intrinsics
        # (frame size, output size) -> (map1, map2) in OpenCV's fixed-point CV_16SC2 format
        # (fast remap); sizes are (width, height).
        self._maps: dict[tuple[tuple[int, int], tuple[int, int]], tuple[np.ndarray, ...]] = {}

    @property
    def active(self) -> bool:
        return self.intrinsics.has_distortion

    def __call__(self, frame: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
        """The undistorted frame (same dtype and channels), at its own size or at `size`
        (width, height): the pinhole camera of the output is the frame's, scaled to it."""
        if not self.active:
            return frame
        import cv2

        height, width = frame.shape[:2]
        out_size = (width, height) if size is None else (int(size[0]), int(size[1]))
        maps = self._maps.get(((width, height), out_size))
        if maps is None:
            intr = self.intrinsics.scaled_to(width, height)
            k = intr.K
            dist = np.array(intr.dist_coeffs, dtype=np.float64)
            k_out = replace(intr, dist_coeffs=(), image_size=(width, height)).scaled_to(*out_size).K
            maps = cv2.initUndistortRectifyMap(k, dist, None, k_out, out_size, cv2.CV_16SC2)
            self._maps[((width, height), out_size)] = maps
        return cv2.remap(
            frame, maps[0], maps[1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )
