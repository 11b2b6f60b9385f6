"""Letterbox: input shapes, tensor layout and the exact way back to frame pixels."""

from __future__ import annotations

import numpy as np
import pytest

from monodist.preprocess import PAD_VALUE, Letterbox, letterbox, letterbox_shape


@pytest.mark.parametrize(
    ("frame_hw", "expected"),
    [
        # KITTI: 193.2 rows round up to 224, and the frame widens to fill them: 741.9 -> 736
        ((375, 1242), (224, 736)),
        ((720, 1280), (384, 672)),  # 360 -> 384 rows, 682.7 -> 672 columns
        ((1280, 720), (672, 384)),  # portrait
        ((480, 640), (480, 640)),  # 4:3 fills its rectangle already
        ((640, 640), (640, 640)),
        ((1, 1), (640, 640)),
        ((1, 5000), (32, 768)),  # never below one stride, never widened beyond MAX_FILL
    ],
)
def test_letterbox_shape(frame_hw: tuple[int, int], expected: tuple[int, int]) -> None:
    assert letterbox_shape(frame_hw, 640) == expected


def test_letterbox_shape_rounds_to_the_stride() -> None:
    assert letterbox_shape((375, 1242), 650) == (224, 736)
    assert letterbox_shape((375, 1242), 320, stride=64) == (128, 384)
    assert letterbox_shape((375, 1242), 1248) == (384, 1248)  # 1271.8 fills to 1248 only


def test_letterbox_fills_the_rounded_rectangle() -> None:
    """The frame scaled to the rectangle's short side leaves at most a stride of padding."""
    for hw in [(375, 1242), (720, 1280), (1080, 1920), (1080, 2560), (370, 1224)]:
        _, box = letterbox(np.zeros((*hw, 3), np.uint8), 640)
        assert box.pad_x < 16 and box.pad_y < 16, (hw, box)


def test_letterbox_tensor_layout_and_padding() -> None:
    frame = np.zeros((375, 1242, 3), np.uint8)
    frame[..., 0] = 255  # pure blue in BGR
    frame[..., 1] = 51
    tensor, box = letterbox(frame, 640)
    assert tensor.shape == (1, 3, 224, 736)
    assert tensor.dtype == np.float32 and tensor.flags.c_contiguous
    assert box.input_hw == (224, 736) and box.frame_hw == (375, 1242)
    assert box.pad_x == 0 and box.pad_y == 1  # 375 * 736 / 1242 = 222 rows, (224 - 222) // 2
    inside = tensor[0, :, 1 : 1 + 222, :]
    np.testing.assert_allclose(inside[0], 0.0)  # R
    np.testing.assert_allclose(inside[1], 0.2, atol=1e-6)  # G
    np.testing.assert_allclose(inside[2], 1.0)  # B: channels are RGB
    pad = np.float32(PAD_VALUE / 255)
    assert (tensor[0, :, :1] == pad).all() and (tensor[0, :, 1 + 222 :] == pad).all()


def test_letterbox_fixed_shape_pads_to_exactly_that_size() -> None:
    frame = np.full((375, 1242, 3), 200, np.uint8)
    tensor, box = letterbox(frame, (640, 640))
    assert tensor.shape == (1, 3, 640, 640)
    assert box.pad_y == (640 - 193) // 2 and box.pad_x == 0
    assert np.isclose(tensor[0, 0, 320, 320], 200 / 255)
    assert np.isclose(tensor[0, 0, 10, 320], PAD_VALUE / 255)


def test_letterbox_same_size_frame_keeps_pixels() -> None:
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (224, 640, 3), dtype=np.uint8)
    tensor, box = letterbox(frame, 640)
    assert box.scale == 1.0 and box.pad_x == 0 and box.pad_y == 0
    np.testing.assert_allclose(tensor[0], frame[..., ::-1].transpose(2, 0, 1) / 255, atol=1e-6)


@pytest.mark.parametrize(
    "frame",
    [np.zeros((1, 1, 3), np.uint8), np.zeros((50, 80), np.uint8), np.zeros((50, 80, 4), np.uint8)],
    ids=["1x1", "grey 2-D", "BGRA"],
)
def test_letterbox_odd_frames(frame: np.ndarray) -> None:
    tensor, box = letterbox(frame, 320)
    assert tensor.shape[:2] == (1, 3) and box.frame_hw == frame.shape[:2]


def test_letterbox_rejects_float_frames() -> None:
    with pytest.raises(ValueError, match="uint8"):
        letterbox(np.zeros((10, 10, 3), np.float32), 320)


@pytest.mark.parametrize("imgsz", [640, (640, 640), 320])
def test_to_frame_inverts_the_mapping(imgsz: int | tuple[int, int]) -> None:
    _, box = letterbox(np.zeros((375, 1242, 3), np.uint8), imgsz)
    boxes = np.array([[0, 0, 1242, 375], [100.5, 20.25, 300.75, 200], [600, 150, 601, 151]])
    np.testing.assert_allclose(box.to_frame(box.to_input(boxes)), boxes, atol=1e-3)


def test_to_frame_maps_the_image_region_to_the_whole_frame() -> None:
    _, box = letterbox(np.zeros((375, 1242, 3), np.uint8), 640)
    region = np.array([[0, box.pad_y, 1242 * box.scale, box.pad_y + 375 * box.scale]])
    np.testing.assert_allclose(box.to_frame(region), [[0, 0, 1242, 375]], atol=1e-3)


def test_to_frame_clips_to_the_frame() -> None:
    box = Letterbox(scale=0.5, pad_x=0.0, pad_y=10.0, input_hw=(224, 640), frame_hw=(375, 1242))
    out = box.to_frame(np.array([[-20, 0, 700, 300]]))
    np.testing.assert_allclose(out, [[0, 0, 1242, 375]])
    assert box.to_frame(np.zeros((0, 4))).shape == (0, 4)
