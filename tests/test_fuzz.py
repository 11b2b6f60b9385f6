"""Fuzzing every parser that reads a user's file: calibration, KITTI labels, the batch manifest.

The project's rule for hostile input: the parser returns a valid result or raises a
`MonodistError` (one line naming the file); never another exception (ValueError, IndexError,
KeyError, UnicodeDecodeError, cv2.error, RecursionError, ...) and never a warning (numpy's
overflow warnings are how a silently infinite distance starts), so warnings are errors here.

Inputs are of two kinds: random bytes and "token soups" close to each format's syntax, and
mutations of the real fixture files (truncated at a random offset, bytes flipped, inserted or
deleted, numbers replaced by nan / inf / 1e308 / -0 / huge integers, lines duplicated, which
duplicates keys). The runs are derandomized, so CI sees the same cases every time; set
MONODIST_FUZZ_EXAMPLES=N for N fresh random cases per test (a longer soak run).
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from monodist import kitti
from monodist.batch.manifest import STATUSES, read_manifest, write_summary
from monodist.camera import (
    HFOV_RANGE_DEG,
    MAX_DIST_COEFF,
    MAX_FOCAL_PX,
    MAX_PIXELS,
    MIN_FOCAL_PX,
    CalibrationSource,
    Intrinsics,
    load_calib,
)
from monodist.errors import MonodistError

DATA = Path(__file__).parent / "data"
_SOAK = os.environ.get("MONODIST_FUZZ_EXAMPLES")
FUZZ = settings(
    max_examples=int(_SOAK) if _SOAK else 120,
    deadline=None,
    derandomize=not _SOAK,  # CI: the same cases on every run, never a flaky failure
    database=None,  # derandomized cases need no example database (.hypothesis/ ignores itself)
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One folder for the whole module: each example overwrites the same files."""
    return tmp_path_factory.mktemp("fuzz")


def _hostile(
    parse: Callable[[Path], Any], path: Path, data: bytes, named: Sequence[Path] = ()
) -> Any:
    """parse(path) on a file holding `data`: its result, or None after a proper MonodistError.

    The error must name `path` (or one of `named`, for a parser of whole folders). Anything
    else fails the test: another exception propagates, and warnings raise.
    """
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            result = parse(path)
        except MonodistError as error:
            _assert_one_line(error, (path, *named))
            event("MonodistError")  # --hypothesis-show-statistics: how deep the cases get
            return None
    event("parsed")
    return result


def _assert_one_line(error: MonodistError, paths: Sequence[Path]) -> None:
    message = str(error)
    assert error.path in [str(p) for p in paths], message
    assert "\n" not in message and "\r" not in message, message
    assert len(message) < 600, message  # a line, not a dump of the file


# ---------------------------------------------------------------------------------------------
# Strategies: mutations of real files, token soups


NASTY_NUMBERS: tuple[bytes, ...] = (
    b"nan", b"NaN", b"-nan", b"inf", b"-inf", b"Infinity", b"1e308", b"-1e308", b"1e309",
    b"-0", b"-0.0", b"0", b"0.0", b"1e-320", b"4.9e-324", b"1e-300", b"9" * 25, b"9" * 400,
    b"9" * 5000, b"-" + b"9" * 400, b"1_000", b"0x1F", b"1e", b".", b"--1", b"\xd9\xa3",
    b"1e1000000", b"true", b"null", b"0.5", b"2e6", b"-700", b"1e-5", b"1000001", b"1e6",
)  # fmt: skip
_NUMBER = re.compile(rb"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?")


def _truncate(draw: st.DrawFn, data: bytes) -> bytes:
    return data[: draw(st.integers(0, len(data)))]


def _flip(draw: st.DrawFn, data: bytes) -> bytes:
    if not data:
        return data
    at = draw(st.integers(0, len(data) - 1))
    return data[:at] + bytes([draw(st.integers(0, 255))]) + data[at + 1 :]


_TEXT = st.text(st.characters(codec="utf-8"), min_size=1, max_size=8).map(str.encode)


def _insert(draw: st.DrawFn, data: bytes) -> bytes:
    """Random bytes, or (as often) random UTF-8 text, which gets past the text decoding."""
    at = draw(st.integers(0, len(data)))
    return data[:at] + draw(st.binary(min_size=1, max_size=8) | _TEXT) + data[at:]


def _delete(draw: st.DrawFn, data: bytes) -> bytes:
    start = draw(st.integers(0, len(data)))
    return data[:start] + data[start + draw(st.integers(1, 64)) :]


def _renumber(draw: st.DrawFn, data: bytes) -> bytes:
    """Some numbers (or, one time in four, all of them) replaced by nasty ones."""
    spans = [m.span() for m in _NUMBER.finditer(data)]
    if not spans:
        return data
    if draw(st.integers(0, 3)) == 0:
        chosen = set(range(len(spans)))
    else:
        chosen = set(draw(st.lists(st.integers(0, len(spans) - 1), min_size=1, max_size=6)))
    out, last = [], 0
    for i, (start, end) in enumerate(spans):
        if i in chosen:
            out += [data[last:start], draw(st.sampled_from(NASTY_NUMBERS))]
            last = end
    return b"".join([*out, data[last:]])


def _duplicate_line(draw: st.DrawFn, data: bytes) -> bytes:
    """A line copied elsewhere: a duplicate key (P2 twice, "K" twice) or a repeated record."""
    lines = data.splitlines(keepends=True)
    if not lines:
        return data
    line = draw(st.sampled_from(lines))
    at = draw(st.integers(0, len(lines)))
    return b"".join([*lines[:at], line if line.endswith(b"\n") else line + b"\n", *lines[at:]])


_MUTATIONS = (_truncate, _flip, _insert, _delete, _renumber, _renumber, _duplicate_line)


def mutated(seeds: Sequence[bytes]) -> st.SearchStrategy[bytes]:
    """A real file with one to four mutations."""

    @st.composite
    def build(draw: st.DrawFn) -> bytes:
        data = draw(st.sampled_from(seeds))
        for _ in range(draw(st.integers(1, 4))):
            data = draw(st.sampled_from(_MUTATIONS))(draw, data)
        return data

    return build()


def soup(tokens: Sequence[str]) -> st.SearchStrategy[bytes]:
    """Files made of a format's own tokens in random order: they get past the format sniffing."""
    return st.lists(st.sampled_from(tokens), max_size=80).map(lambda t: "".join(t).encode())


# ---------------------------------------------------------------------------------------------
# Calibration files (camera.load_calib)


def _filestorage(name: str, write: Callable[[cv2.FileStorage], None]) -> bytes:
    fs = cv2.FileStorage(name, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    write(fs)
    return fs.releaseAndGetString().encode()


def _opencv(fs: cv2.FileStorage) -> None:
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", np.array([[1000.0, 0, 640.5], [0, 1001.0, 360.25], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[-0.2, 0.05, 0.001, -0.002, 0.0]]))


ROS_YAML = (
    b"image_width: 640\nimage_height: 480\ncamera_name: front\n"
    b"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [600.5, 0, 320.1, 0, 601.2, 240.3, 0, 0, 1]\n"
    b"distortion_model: plumb_bob\n"
    b"distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.1, 0.02, 0, 0, 0]\n"
)
CALIB_SEEDS: tuple[bytes, ...] = (
    *(p.read_bytes() for p in sorted((DATA / "calib").glob("*")) if p.suffix != ".md"),
    _filestorage(".yml", _opencv),
    _filestorage(".xml", _opencv),
    ROS_YAML,
    b"700 0 640 0 700 360 0 0 1\n",
    json.dumps({"fx": 700, "fy": 700, "cx": 640, "cy": 360, "D": [0.1, 0, 0, 0]}).encode(),
)
CALIB_TOKENS = (
    "P0:", "P2:", "P_rect_02:", "S_rect_02:", "K_00:", "D_00:", "S_00:", "R0_rect:", "R_rect",
    "calib_time:", "K", '"K"', "camera_matrix", '"camera_matrix"', '"dist_coeffs"', '"D"',
    '"image_size"', "image_width:", "image_height:", "rows:", "cols:", "data:", "dt: d",
    "!!opencv-matrix", "%YAML:1.0", "---", '<?xml version="1.0"?>', "<opencv_storage>",
    "</opencv_storage>", '<K type_id="opencv-matrix">', "</K>", "<data>", "</data>", "{", "}",
    "[", "]", ",", ":", " ", "\n", "  ", "0", "1", "-1", "721.5", "609.5", "1e-9", "1e308",
    "nan", "inf", "-0", "9" * 30, '"x"', "null", "true", '"fx"', '"fy"', '"cx"', '"cy"', "#",
    "\ufeff", "\r\n", "\t", '"distortion_model"', '"equidistant"',
)  # fmt: skip
CAMERAS = st.sampled_from(["P2", "P0", "P3", "P_rect_02", "K_00", "K_02"])


def _assert_valid_intrinsics(intr: Intrinsics) -> None:
    assert isinstance(intr, Intrinsics)
    assert MIN_FOCAL_PX <= intr.fx <= MAX_FOCAL_PX and MIN_FOCAL_PX <= intr.fy <= MAX_FOCAL_PX
    assert abs(intr.cx) <= MAX_PIXELS and abs(intr.cy) <= MAX_PIXELS
    assert all(math.isfinite(d) and abs(d) <= MAX_DIST_COEFF for d in intr.dist_coeffs)
    if intr.image_size is not None:
        assert all(type(v) is int and 1 <= v <= MAX_PIXELS for v in intr.image_size)
    assert np.isfinite(intr.K).all()


def _check_calib(work: Path, data: bytes, camera: str, name: str = "calib.txt") -> None:
    intr = _hostile(lambda p: load_calib(p, camera), work / name, data)
    if intr is not None:
        _assert_valid_intrinsics(intr)


@FUZZ
@given(data=mutated(CALIB_SEEDS), camera=CAMERAS)
def test_calib_mutated_fixtures(work: Path, data: bytes, camera: str) -> None:
    _check_calib(work, data, camera)


@FUZZ
@given(data=soup(CALIB_TOKENS), camera=CAMERAS)
def test_calib_token_soup(work: Path, data: bytes, camera: str) -> None:
    _check_calib(work, data, camera, "calib.yaml")


@FUZZ
@given(data=st.binary(max_size=300) | st.text(max_size=200).map(str.encode), camera=CAMERAS)
def test_calib_random_bytes(work: Path, data: bytes, camera: str) -> None:
    _check_calib(work, data, camera)


FLOATS = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([0.5, 1e6, 1e7, -0.0])


@FUZZ
@given(fx=FLOATS, fy=FLOATS, cx=FLOATS, cy=FLOATS, dist=st.lists(FLOATS, max_size=14))
def test_intrinsics_accepts_only_plausible_numbers(
    fx: float, fy: float, cx: float, cy: float, dist: list[float]
) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            intr = Intrinsics(fx, fy, cx, cy, dist_coeffs=tuple(dist), source="x.txt:P2")
        except MonodistError as error:
            assert "\n" not in str(error) and str(error).startswith("x.txt:P2")
            return
    _assert_valid_intrinsics(intr)


@FUZZ
@given(
    hfov=FLOATS | st.floats(0, 180),
    fx=st.none() | FLOATS,
    size=st.tuples(st.integers(1, 20_000), st.integers(1, 20_000)),
)
def test_cli_intrinsics_never_give_absurd_numbers(
    hfov: float, fx: float | None, size: tuple[int, int]
) -> None:
    """--hfov and --fx: a MonodistError up front, or plausible intrinsics for every frame."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            source = CalibrationSource.from_options(hfov=None if fx is not None else hfov, fx=fx)
            intr = source.for_frame(None, *size)
        except MonodistError as error:
            assert "\n" not in str(error)
            return
    _assert_valid_intrinsics(intr)
    if fx is None:
        assert HFOV_RANGE_DEG[0] <= hfov <= HFOV_RANGE_DEG[1]


# ---------------------------------------------------------------------------------------------
# KITTI labels (kitti.read_labels, kitti.read_tracking_labels, kitti.labelled_frames)


def _head(path: Path, lines: int) -> bytes:
    return b"".join(path.read_bytes().splitlines(keepends=True)[:lines])


LABEL_SEEDS: tuple[bytes, ...] = (
    *(p.read_bytes() for p in sorted((DATA / "kitti_train" / "label_2").glob("*.txt"))),
    b"Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57 0.875\n",
)
TRACKING = DATA / "kitti_tracking"
TRACKING_SEEDS: tuple[bytes, ...] = (_head(TRACKING / "label_02" / "0006.txt", 30),)
LABEL_TOKENS = (
    "Car", "DontCare", "Pedestrian", " ", " ", " ", "\n", "\t", "0", "1", "-1", "0.00", "3",
    "-10", "387.63", "1e308", "nan", "inf", "-0", "9" * 30, "x", "\ufeff", "\r", "\x00",
)  # fmt: skip


def _assert_valid_object(obj: kitti.KittiObject) -> None:
    assert obj.type and not any(c.isspace() for c in obj.type)
    assert type(obj.occluded) is int
    numbers = [obj.truncated, obj.alpha, *obj.bbox, *obj.dimensions, *obj.location]
    numbers += [obj.rotation_y] + ([] if obj.score is None else [obj.score])
    assert all(math.isfinite(v) and abs(v) <= kitti.MAX_LABEL_VALUE for v in numbers)


def _check_labels(work: Path, data: bytes) -> None:
    objects = _hostile(kitti.read_labels, work / "000001.txt", data)
    for obj in objects or ():
        _assert_valid_object(obj)


def _check_tracking(work: Path, data: bytes) -> None:
    frames = _hostile(kitti.read_tracking_labels, work / "0006.txt", data)
    for frame, rows in (frames or {}).items():
        assert type(frame) is int and 0 <= frame <= kitti.MAX_TRACKING_FRAME
        for track, obj in rows:
            assert type(track) is int and -1 <= track <= kitti.MAX_TRACK_ID
            _assert_valid_object(obj)


@FUZZ
@given(data=mutated(LABEL_SEEDS))
def test_labels_mutated_fixtures(work: Path, data: bytes) -> None:
    _check_labels(work, data)


@FUZZ
@given(data=soup(LABEL_TOKENS) | st.binary(max_size=200))
def test_labels_random(work: Path, data: bytes) -> None:
    _check_labels(work, data)


@FUZZ
@given(data=mutated(TRACKING_SEEDS) | soup(LABEL_TOKENS) | st.binary(max_size=200))
def test_tracking_labels(work: Path, data: bytes) -> None:
    _check_tracking(work, data)


@pytest.fixture(scope="module")
def tracking_root(work: Path) -> Path:
    """A KITTI tracking folder whose one label file the test overwrites."""
    root = work / "tracking"
    (root / "label_02").mkdir(parents=True)
    (root / "calib").mkdir()
    (root / "calib" / "0006.txt").write_bytes((TRACKING / "calib" / "0006.txt").read_bytes())
    return root


@FUZZ
@given(data=mutated(TRACKING_SEEDS))
def test_tracking_folder_frames(tracking_root: Path, data: bytes) -> None:
    """The frames of a tracking folder: a huge frame number must not build a huge range."""
    label = tracking_root / "label_02" / "0006.txt"

    def frames_of(_label: Path) -> list[kitti.LabelledFrame]:
        return kitti.labelled_frames(tracking_root)

    frames = _hostile(frames_of, label, data, named=[label.parent])
    assert frames is None or len(frames) <= kitti.MAX_TRACKING_FRAME + 1


# ---------------------------------------------------------------------------------------------
# The batch manifest (batch.manifest.read_manifest)


def _manifest_line(path: str, status: str, **extra: Any) -> str:
    entry = {"path": path, "kind": "video", "size": 1229371, "mtime": 1797203103.5}
    entry |= {"status": status, "error": "", "frames": 40, "boxes": 142, "seconds": 5.75}
    entry |= {"closest_vehicle_m": 10.21, "collision_warnings": 1, "min_ttc_s": 2.5}
    entry |= {"warnings": ["a JPEG without end marker"], "outputs": [f"{path}/detections.csv"]}
    return json.dumps(entry | extra) + "\n"


MANIFEST_SEEDS: tuple[bytes, ...] = (
    (
        _manifest_line("cam1/clip0001.mp4", "done")
        + _manifest_line("cam1/seq", "failed", error="folder holds no images or videos")
        + _manifest_line("cam2/a.mp4", "skipped", closest_vehicle_m=None, min_ttc_s=None)
        + _manifest_line("cam2/seq", "partial", skipped_frames=1, skipped=["b_empty.png"])
        + _manifest_line("cam1/clip0001.mp4", "done", frames=41)
    ).encode(),
    b'{"path": "a", "status": "done"}\n{"path": "b", "st',
)
MANIFEST_TOKENS = (
    "{", "}", "[", "]", ",", ":", " ", "\n", '"path"', '"status"', '"done"', '"failed"',
    '"skipped"', '"partial"', '"frames"', '"seconds"', '"warnings"', '"a.mp4"', "1", "-1",
    "1e308", "NaN", "Infinity", "null", "true", "9" * 5000, '"\\ud800"', "\u2028", "\x85",
)  # fmt: skip


def _check_manifest(work: Path, data: bytes) -> None:
    out = work / "batch"
    out.mkdir(exist_ok=True)
    entries = _hostile(lambda _p: read_manifest(out), out / "manifest.jsonl", data)
    if entries is None:
        return
    for path, entry in entries.items():
        assert isinstance(path, str) and entry["path"] == path
        assert entry["status"] in STATUSES
    # The runner hands these entries to the summary as they are (skipped inputs repeat them).
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_summary(out, entries.values())


@FUZZ
@given(data=mutated(MANIFEST_SEEDS))
def test_manifest_mutated(work: Path, data: bytes) -> None:
    _check_manifest(work, data)


@FUZZ
@given(data=soup(MANIFEST_TOKENS) | st.binary(max_size=200))
def test_manifest_random(work: Path, data: bytes) -> None:
    _check_manifest(work, data)
