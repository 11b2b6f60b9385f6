"""Frame sources: images, folders, globs and videos, and every kind of bad input."""

from __future__ import annotations

import logging
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from monodist.errors import MonodistError
from monodist.io.sources import (
    ImageSequenceSource,
    ImageSource,
    VideoSource,
    natural_key,
    open_source,
    read_image,
    to_bgr8,
    valid_fps,
)

DATA = Path(__file__).parent / "data" / "kitti"
KITTI_PNG = DATA / "image_2" / "000001.png"


@pytest.fixture(scope="module")
def kitti_small() -> np.ndarray:
    """The KITTI fixture frame at a quarter of its size (310x94), for quick videos."""
    image = cv2.imread(str(KITTI_PNG))
    return cv2.resize(image, (310, 94), interpolation=cv2.INTER_AREA)


def write_video(path: Path, frame: np.ndarray, n: int, fps: float = 10.0) -> Path:
    """A short video of the frame shifting right by 4 px per frame (mp4v or MJPG by suffix)."""
    fourcc = cv2.VideoWriter_fourcc(*("MJPG" if path.suffix == ".avi" else "mp4v"))
    h, w = frame.shape[:2]
    writer = cv2.VideoWriter(str(path), fourcc, fps, (w, h))
    assert writer.isOpened()
    for i in range(n):
        writer.write(np.roll(frame, 4 * i, axis=1))
    writer.release()
    return path


def test_natural_sort() -> None:
    names = ["img10.png", "img2.png", "IMG1.png", "img1b.png"]
    ordered = sorted((Path(n) for n in names), key=natural_key)
    assert [p.name for p in ordered] == ["IMG1.png", "img1b.png", "img2.png", "img10.png"]


def test_single_image() -> None:
    source = open_source(KITTI_PNG)
    assert isinstance(source, ImageSource)
    assert (source.kind, source.stem, source.name) == ("image", "000001", str(KITTI_PNG))
    frames = list(source)
    assert len(frames) == 1
    frame = frames[0]
    assert frame.image.shape == (375, 1242, 3) and frame.image.dtype == np.uint8
    assert (frame.index, frame.time_s, frame.path) == (0, 0.0, KITTI_PNG)
    assert source.frames_read == 1 and not source.cut_short


def test_folder_is_a_sequence_in_natural_order(tmp_path: Path) -> None:
    folder = tmp_path / "seq"
    folder.mkdir()
    for name in ["f10.png", "f2.png", "f1.png", "notes.txt"]:
        if name.endswith(".png"):
            shutil.copy(KITTI_PNG, folder / name)
        else:
            (folder / name).write_text("not an image")
    source = open_source(folder, fps=5.0)
    assert isinstance(source, ImageSequenceSource)
    assert (source.kind, source.stem, source.fps) == ("images", "seq", 5.0)
    assert source.expected_frames() == 3
    frames = list(source)
    assert [f.path.name for f in frames] == ["f1.png", "f2.png", "f10.png"]
    assert [f.index for f in frames] == [0, 1, 2]
    assert [f.time_s for f in frames] == [0.0, 0.2, 0.4]


def test_folder_stride_and_max_frames(tmp_path: Path) -> None:
    for i in range(5):
        shutil.copy(KITTI_PNG, tmp_path / f"{i:06d}.png")
    source = open_source(tmp_path, vid_stride=2)
    assert [f.index for f in source] == [0, 2, 4]  # decoded frame numbers, not 0, 1, 2
    assert [f.time_s for f in open_source(tmp_path, vid_stride=2)] == [0.0, 0.2, 0.4]
    capped = open_source(tmp_path, vid_stride=2, max_frames=2)
    assert capped.expected_frames() == 2
    assert [f.index for f in capped] == [0, 2]


def test_glob(tmp_path: Path) -> None:
    folder = tmp_path / "shots"
    folder.mkdir()
    for i in (3, 1, 2):
        shutil.copy(KITTI_PNG, folder / f"a{i}.png")
    shutil.copy(KITTI_PNG, folder / "b1.png")
    source = open_source(str(folder / "a*.png"))
    assert source.kind == "images" and source.stem == "shots"
    assert [f.path.name for f in source] == ["a1.png", "a2.png", "a3.png"]
    with pytest.raises(MonodistError, match="no image files match"):
        open_source(str(folder / "z*.png"))


def test_video_frames_index_and_time(tmp_path: Path, kitti_small: np.ndarray) -> None:
    path = write_video(tmp_path / "clip.mp4", kitti_small, 12, fps=10.0)
    source = open_source(path)
    assert isinstance(source, VideoSource)
    assert (source.kind, source.stem, source.fps, source.header_frames) == ("video", "clip", 10, 12)
    frames = list(source)
    assert len(frames) == 12
    assert frames[0].image.shape == (94, 310, 3) and frames[0].image.dtype == np.uint8
    assert [f.index for f in frames] == list(range(12))
    assert frames[5].time_s == pytest.approx(0.5)
    assert all(f.path is None for f in frames)
    assert not source.cut_short

    strided = open_source(path, vid_stride=3, max_frames=3)
    assert strided.expected_frames() == 3
    assert [(f.index, f.time_s) for f in strided] == [(0, 0.0), (3, 0.3), (6, 0.6)]
    assert not strided.cut_short  # stopped by --max-frames, not by the file
    assert strided.output_fps == pytest.approx(10 / 3)


def test_variable_rate_video_frames_keep_their_own_times(tmp_path: Path) -> None:
    # a recording that paused (a phone's, a dashcam's that dropped frames): the header's
    # average rate would put every frame after the first pause at the wrong time
    from fractions import Fraction

    import av

    stamps_ms = [0, 100, 200, 300, 1300, 1400, 1500, 2500]
    path = tmp_path / "vfr.mp4"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        stream.time_base = Fraction(1, 1000)
        for i, ms in enumerate(stamps_ms):
            frame = av.VideoFrame.from_ndarray(np.full((48, 64, 3), i * 20, np.uint8), "bgr24")
            frame.pts, frame.time_base = ms, Fraction(1, 1000)
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    times = [f.time_s for f in open_source(path)]
    np.testing.assert_allclose(times, np.array(stamps_ms) / 1000, atol=1e-6)
    strided = [(f.index, f.time_s) for f in open_source(path, vid_stride=4)]
    assert strided == [(0, 0.0), (4, pytest.approx(1.3))]


def test_frame_clock_falls_back_to_the_header_rate_and_always_increases() -> None:
    from monodist.io.sources import _FrameClock

    clock = _FrameClock(fps=10.0)
    stamps = [5.0, 5.1, float("nan"), 5.25, 5.25, 5.6]  # from 5 s; one missing, one repeated
    times = [clock(i, t) for i, t in enumerate(stamps)]
    assert times == pytest.approx([0.0, 0.1, 0.2, 0.25, 0.35, 0.6], abs=1e-9)
    assert np.all(np.diff(times) > 0)


def test_truncated_video_keeps_decoded_frames(
    tmp_path: Path, kitti_small: np.ndarray, caplog: pytest.LogCaptureFixture
) -> None:
    # MJPG AVI: the header (frame count 20) comes first, so half a file still opens.
    full = write_video(tmp_path / "full.avi", kitti_small, 20)
    data = full.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    source = open_source(cut)
    assert source.header_frames == 20
    with caplog.at_level(logging.WARNING, logger="monodist"):
        frames = list(source)
    assert 0 < len(frames) < 20
    assert source.frames_read == len(frames)
    assert source.cut_short
    assert source.cut_reason == f"decoded {len(frames)} of 20 frames"
    assert "cut.avi" in caplog.text and "ended early" in caplog.text


def test_broken_header_fps_falls_back(
    tmp_path: Path, kitti_small: np.ndarray, caplog: pytest.LogCaptureFixture
) -> None:
    # An AVI whose stream says 1 frame per 1e6 s (scale 1e6, rate 1): FFmpeg reports 1e-6 fps.
    data = bytearray(write_video(tmp_path / "ok.avi", kitti_small, 4).read_bytes())
    strh = data.find(b"strh") + 8
    data[strh + 20 : strh + 28] = struct.pack("<II", 1_000_000, 1)  # dwScale, dwRate
    data[data.find(b"avih") + 8 : data.find(b"avih") + 12] = struct.pack("<I", 0)
    broken = tmp_path / "broken.avi"
    broken.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="monodist"):
        source = open_source(broken, fps=7.5)
    assert source.fps == 7.5
    assert "broken.avi" in caplog.text and "--fps 7.5" in caplog.text
    assert [f.time_s for f in source] == pytest.approx([0, 1 / 7.5, 2 / 7.5, 3 / 7.5])


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf"), 90000.0])
def test_valid_fps_rejects_nonsense(value: float) -> None:
    assert valid_fps(value, 10.0, "x.mp4") == 10.0
    assert valid_fps(29.97, 10.0, "x.mp4") == 29.97


# ---------------------------------------------------------------------------------------------
# Bad input: one MonodistError naming the file.


def _error(spec: Path | str, **kwargs: object) -> MonodistError:
    with pytest.raises(MonodistError) as info:
        list(open_source(spec, **kwargs))  # type: ignore[arg-type]
    assert info.value.path is not None and Path(spec).name in str(info.value)
    assert "\n" not in str(info.value)
    return info.value


def test_missing_path(tmp_path: Path) -> None:
    assert "no such file" in str(_error(tmp_path / "nothere.png"))


def test_unsupported_extension(tmp_path: Path) -> None:
    path = tmp_path / "frame.gif"
    path.write_bytes(b"GIF89a")
    assert "unsupported file type '.gif'" in str(_error(path))


def test_empty_image(tmp_path: Path) -> None:
    path = tmp_path / "empty.png"
    path.touch()
    assert "empty" in str(_error(path))


def test_random_bytes_png(tmp_path: Path) -> None:
    path = tmp_path / "noise.png"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    assert "cannot be decoded" in str(_error(path))


def test_truncated_png(tmp_path: Path) -> None:
    data = KITTI_PNG.read_bytes()
    path = tmp_path / "half.png"
    path.write_bytes(data[: len(data) // 2])
    assert "truncated" in str(_error(path))


def test_truncated_jpeg(tmp_path: Path) -> None:
    _, data = cv2.imencode(".jpg", cv2.imread(str(KITTI_PNG)))
    path = tmp_path / "cut.jpg"
    path.write_bytes(data.tobytes()[:-2])  # only the end marker missing
    if cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_COLOR) is None:
        assert "JPEG file is truncated" in str(_error(path))  # OpenCV 5: nothing decodes
    else:
        assert read_image(path).shape == (375, 1242, 3)  # kept, with a warning


def test_text_named_mp4(tmp_path: Path) -> None:
    path = tmp_path / "notes.mp4"
    path.write_text("this is not a video\n" * 50)
    assert "not a video" in str(_error(path))


def test_empty_video(tmp_path: Path) -> None:
    path = tmp_path / "empty.mp4"
    path.touch()
    assert "empty" in str(_error(path))


def test_folder_without_images(tmp_path: Path) -> None:
    (tmp_path / "readme.txt").write_text("nothing to see")
    assert "no image files" in str(_error(tmp_path))


def damaged_sequence(folder: Path, n: int = 10, bad: dict[int, bytes] | None = None) -> Path:
    """`n` copies of the KITTI frame as 000000.png ...; the files in `bad` get those bytes
    (default: the 4th truncated to half, the 6th empty, the 8th random bytes)."""
    folder.mkdir(parents=True, exist_ok=True)
    data = KITTI_PNG.read_bytes()
    rng = np.random.default_rng(0)
    bad = bad if bad is not None else {
        3: data[: len(data) // 2], 5: b"", 7: rng.integers(0, 256, 5000, np.uint8).tobytes()
    }  # fmt: skip
    for i in range(n):
        (folder / f"{i:06d}.png").write_bytes(bad.get(i, data))
    return folder


def test_damaged_images_inside_a_folder_are_skipped_and_named(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    source = open_source(damaged_sequence(tmp_path / "seq"))
    with caplog.at_level(logging.WARNING, logger="monodist"):
        frames = list(source)
    # the good frames keep their own numbers and times: tracking sees the gaps
    assert [f.index for f in frames] == [0, 1, 2, 4, 6, 8, 9]
    assert [f.time_s for f in frames] == pytest.approx([0, 0.1, 0.2, 0.4, 0.6, 0.8, 0.9])
    assert [Path(p).name for p in source.skipped] == ["000003.png", "000005.png", "000007.png"]
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 3 and all("frame skipped" in w for w in warnings)
    assert "truncated" in warnings[0] and "empty" in warnings[1]
    assert source.is_time_sequence()
    again = list(source)  # a second pass starts its bookkeeping afresh
    assert len(again) == 7 and len(source.skipped) == 3


def test_max_frames_counts_decoded_frames_only(tmp_path: Path) -> None:
    source = open_source(damaged_sequence(tmp_path / "seq"), max_frames=5)
    assert [f.index for f in source] == [0, 1, 2, 4, 6]


def test_a_folder_none_of_whose_images_decodes_fails(tmp_path: Path) -> None:
    folder = damaged_sequence(tmp_path / "seq", 3, {0: b"", 1: b"x", 2: b"\x89PNG"})
    with pytest.raises(MonodistError, match="none of its 3 images could be decoded"):
        list(open_source(folder))


def test_an_image_above_the_pixel_limit_is_refused_from_its_header(tmp_path: Path) -> None:
    """A PNG whose header says 20,000 x 20,000 (1.2 GB decoded) is refused before decoding."""
    path = tmp_path / "bomb.png"
    _, data = cv2.imencode(".png", np.zeros((20_000, 1, 3), np.uint8))  # header edited below
    raw = bytearray(data.tobytes())
    raw[16:24] = struct.pack(">II", 20_000, 20_000)  # the IHDR's width and height
    path.write_bytes(bytes(raw))
    with pytest.raises(MonodistError, match=r"20000x20000 pixels \(400 megapixels\).*limit of 100"):
        read_image(path)
    assert read_image(KITTI_PNG, max_pixels=1242 * 375).shape == (375, 1242, 3)
    with pytest.raises(MonodistError, match=r"1242x375 pixels.*limit of 0\.4"):
        read_image(KITTI_PNG, max_pixels=400_000)
    with pytest.raises(MonodistError, match="--max-megapixels"):
        open_source(KITTI_PNG, max_pixels=0)


def test_a_video_above_the_pixel_limit_is_refused(tmp_path: Path, kitti_small: np.ndarray) -> None:
    path = write_video(tmp_path / "clip.avi", kitti_small, 3)
    with pytest.raises(MonodistError, match="310x94 pixels"):
        open_source(path, max_pixels=20_000)
    assert len(list(open_source(path, max_pixels=30_000))) == 3


def test_bad_options() -> None:
    with pytest.raises(MonodistError, match="--fps"):
        open_source(KITTI_PNG, fps=0)
    with pytest.raises(MonodistError, match="--vid-stride"):
        open_source(KITTI_PNG, vid_stride=0)


# ---------------------------------------------------------------------------------------------
# Unusual but valid images: converted to 8-bit BGR.


def test_grey_rgba_16bit_and_tiny_images(tmp_path: Path) -> None:
    bgr = cv2.imread(str(KITTI_PNG))[:40, :60]
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    cases = {
        "grey.png": grey,
        "rgba.png": cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA),
        "deep.png": bgr.astype(np.uint16) * 257,  # 16-bit full range
        "deep_grey.png": grey.astype(np.uint16) * 257,
        "one.png": np.full((1, 1, 3), 200, np.uint8),
        "grey.jpg": grey,
    }
    for name, image in cases.items():
        assert cv2.imwrite(str(tmp_path / name), image)
        out = read_image(tmp_path / name)
        assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3, name
        assert out.shape[:2] == image.shape[:2], name
    np.testing.assert_array_equal(read_image(tmp_path / "deep.png"), bgr)
    np.testing.assert_array_equal(read_image(tmp_path / "rgba.png"), bgr)
    np.testing.assert_array_equal(read_image(tmp_path / "grey.png")[..., 1], grey)
    assert read_image(tmp_path / "one.png").tolist() == [[[200, 200, 200]]]


def test_to_bgr8_float_and_two_channel() -> None:
    out = to_bgr8(np.array([[0.0, 0.5, 1.0]], np.float32))
    assert out.shape == (1, 3, 3) and out[0, :, 0].tolist() == [0, 128, 255]
    grey_alpha = np.stack([np.full((2, 2), 9, np.uint8), np.full((2, 2), 255, np.uint8)], -1)
    assert to_bgr8(grey_alpha).tolist() == [[[9, 9, 9]] * 2] * 2
