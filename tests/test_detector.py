"""OnnxDetector end to end on tiny ONNX graphs made here with onnx.helper.

The fake model ignores the pixels: it emits fixed rows whose (cx, cy, w, h) are fractions of the
input's width and height (so they follow the letterboxed size), objectness and class scores as
given. That is enough to check metadata handling, the letterbox round trip, decoding and NMS.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from monodist.detector import (  # noqa: E402
    OnnxDetector,
    default_model_path,
    model_info,
    read_names_file,
)
from monodist.errors import MonodistError  # noqa: E402
from monodist.metadata import ModelMetadata  # noqa: E402
from monodist.runtime import import_onnxruntime  # noqa: E402

KITTI_FRAME = np.zeros((375, 1242, 3), np.uint8)


def make_model(
    path: Path,
    rows: Sequence[Sequence[float]],
    *,
    names: Sequence[str] | None = ("car", "person"),
    static_hw: tuple[int, int] | None = None,
) -> Path:
    """Write a fake detector: output = rows * (W, H, W, H, 1, ...) of the input tensor's size."""
    table = np.asarray(rows, np.float32)[None]  # (1, K, 5 + nc)
    width = table.shape[-1]
    in_shape = [1, 3, *static_hw] if static_hw else ["batch", 3, "height", "width"]
    graph = helper.make_graph(
        [
            helper.make_node("Shape", ["images"], ["shape"]),
            helper.make_node("Gather", ["shape", "whwh_index"], ["whwh_int"]),
            helper.make_node("Cast", ["whwh_int"], ["whwh"], to=TensorProto.FLOAT),
            helper.make_node("Concat", ["whwh", "ones"], ["scale"], axis=0),
            helper.make_node("Mul", ["rows", "scale"], ["output"]),
        ],
        "fake_yolo",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, in_shape)],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, table.shape[1], width])],
        [
            numpy_helper.from_array(table, "rows"),
            numpy_helper.from_array(np.array([3, 2, 3, 2], np.int64), "whwh_index"),
            numpy_helper.from_array(np.ones(width - 4, np.float32), "ones"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9)
    if names is not None:
        for key, value in ModelMetadata(names=tuple(names), arch="fake").to_props().items():
            model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


# One car in the middle of the input, a quarter of its width and half its height.
CAR = [0.5, 0.5, 0.25, 0.5, 0.9, 0.8, 0.1]


def test_metadata_and_frame_pixels(tmp_path: Path) -> None:
    det = OnnxDetector(make_model(tmp_path / "m.onnx", [CAR]))
    assert det.names == ("car", "person") and det.metadata.arch == "fake"
    assert det.providers == ["CPUExecutionProvider"]
    assert det.input_hw is None and det.imgsz == 640 and det.stride == 32
    dets = det(KITTI_FRAME)
    # The input is 736x224 (not 640x640), so the box is 184x112 input px; gain 736 / 1242.
    gain = 736 / 1242
    assert len(dets) == 1 and dets.class_names == ["car"]
    np.testing.assert_allclose(dets.score, [0.72], rtol=1e-6)
    x1, y1, x2, y2 = dets.xyxy[0]
    assert abs((x1 + x2) / 2 - 621) < 0.5 and abs((y1 + y2) / 2 - 187.5) < 1.0
    assert abs((x2 - x1) - 184 / gain) < 0.5 and abs((y2 - y1) - 112 / gain) < 0.5


def test_boxes_are_clipped_and_padding_boxes_dropped(tmp_path: Path) -> None:
    rows = [
        [0.95, 0.5, 0.3, 0.3, 0.9, 0.9, 0.0],  # runs off the right edge
        [0.5, 0.02, 0.1, 0.02, 0.9, 0.0, 0.9],  # wholly in the top padding (223 of 640 rows)
    ]
    dets = OnnxDetector(make_model(tmp_path / "m.onnx", rows), imgsz=(640, 640))(KITTI_FRAME)
    assert len(dets) == 1 and dets.xyxy[0, 2] == 1242


def test_conf_nms_classes_and_max_det(tmp_path: Path) -> None:
    rows = [
        CAR,
        [0.51, 0.5, 0.25, 0.5, 0.8, 0.8, 0.1],  # overlaps the car, same class: suppressed
        [0.5, 0.5, 0.25, 0.5, 0.9, 0.1, 0.7],  # same place, person: kept
        [0.2, 0.5, 0.1, 0.2, 0.3, 0.5, 0.1],  # score 0.15: below conf
    ]
    path = make_model(tmp_path / "m.onnx", rows)
    dets = OnnxDetector(path)(KITTI_FRAME)
    assert dets.class_names == ["car", "person"]
    np.testing.assert_allclose(dets.score, [0.72, 0.63], rtol=1e-6)
    assert len(OnnxDetector(path, conf=0.1)(KITTI_FRAME)) == 3
    assert OnnxDetector(path, max_det=1)(KITTI_FRAME).class_names == ["car"]
    assert OnnxDetector(path, classes=["Person"])(KITTI_FRAME).class_names == ["person"]
    with pytest.raises(MonodistError, match=r"unknown class 'bus'.*car, person"):
        OnnxDetector(path, classes=["bus"])


def test_detect_at_gives_each_nms_iou_from_one_model_run(tmp_path: Path) -> None:
    # a second car overlapping the first at IoU 0.52: NMS 0.6 keeps both, NMS 0.45 the first
    path = make_model(tmp_path / "m.onnx", [CAR, [0.58, 0.5, 0.25, 0.5, 0.8, 0.8, 0.1]])
    for tta in (False, True):
        detector = OnnxDetector(path, iou=0.6, tta=tta)
        with mock.patch.object(detector, "infer", wraps=detector.infer) as infer:
            loose, strict = detector.detect_at(KITTI_FRAME, (0.6, 0.45))
        assert infer.call_count == 1 + tta
        assert len(loose) == 2 + tta and len(strict) == 1  # tta: the mirror's duplicate too
        for iou, dets in ((0.6, loose), (0.45, strict)):
            alone = OnnxDetector(path, iou=iou, tta=tta)(KITTI_FRAME)
            np.testing.assert_array_equal(dets.xyxy, alone.xyxy)
            np.testing.assert_array_equal(dets.score, alone.score)


def test_tta_fuses_the_mirrored_pass_back_onto_the_frame(tmp_path: Path) -> None:
    # The fake model sees no pixels: on the mirrored input it puts each box where it was, so
    # flipped back it lands at the mirror position. A centred car is where both passes agree.
    centred = OnnxDetector(make_model(tmp_path / "c.onnx", [CAR]), tta=True)(KITTI_FRAME)
    plain = OnnxDetector(make_model(tmp_path / "c.onnx", [CAR]))(KITTI_FRAME)
    assert len(centred) == 1
    np.testing.assert_allclose(centred.xyxy, plain.xyxy, atol=1e-3)
    np.testing.assert_allclose(centred.score, plain.score, rtol=1e-6)

    left = [0.2, 0.5, 0.1, 0.5, 0.9, 0.8, 0.1]  # seen by one pass at x 0.2, by the other at 0.8
    path = make_model(tmp_path / "l.onnx", [left])
    dets = OnnxDetector(path, tta=True)(KITTI_FRAME)
    assert len(dets) == 2
    np.testing.assert_allclose(dets.score, [0.36, 0.36], rtol=1e-6)  # half of 0.72 each
    centres = np.sort((dets.xyxy[:, 0] + dets.xyxy[:, 2]) / 2)
    np.testing.assert_allclose(centres, [1242 * 0.2, 1242 * 0.8], atol=1.0)
    # scores stay above conf: a box that only one pass found is dropped when halved below it
    assert len(OnnxDetector(path, tta=True, conf=0.4)(KITTI_FRAME)) == 0
    assert len(OnnxDetector(path, tta=True, max_det=1)(KITTI_FRAME)) == 1


def test_plain_static_model_with_names_file(tmp_path: Path) -> None:
    path = make_model(tmp_path / "yolov7.onnx", [CAR], names=None, static_hw=(640, 640))
    names_file = tmp_path / "kitti.names"
    names_file.write_text("car\n\nperson\n")
    det = OnnxDetector(path, names=read_names_file(names_file))
    assert det.input_hw == (640, 640) and det.names == ("car", "person")
    assert det.metadata.format == "none"
    dets = det(KITTI_FRAME)
    # At 640x640 the box is 160x320 input px: 320 / gain is taller than the frame, so clipped.
    gain = 640 / 1242
    assert abs((dets.xyxy[0, 2] - dets.xyxy[0, 0]) - 160 / gain) < 0.5
    np.testing.assert_allclose(dets.xyxy[0, [1, 3]], [0, 375])
    with pytest.raises(MonodistError, match="fixed 640x640"):
        OnnxDetector(path, names=("car", "person"), imgsz=320)


def test_model_without_metadata_needs_names(tmp_path: Path) -> None:
    path = make_model(tmp_path / "plain.onnx", [CAR], names=None)
    with pytest.raises(MonodistError, match="--names") as err:
        OnnxDetector(path)
    assert str(path) in str(err.value)


def test_names_count_must_match_output(tmp_path: Path) -> None:
    path = make_model(tmp_path / "m.onnx", [CAR])
    with pytest.raises(MonodistError, match="7 values, but 3 class names") as err:
        OnnxDetector(path, names=("a", "b", "c"))
    assert str(path) in str(err.value)


def test_bad_files(tmp_path: Path) -> None:
    not_onnx = tmp_path / "model.onnx"
    not_onnx.write_bytes(b"this is not a protobuf at all" * 10)
    with pytest.raises(MonodistError, match="cannot load as an ONNX model") as err:
        OnnxDetector(not_onnx)
    assert str(not_onnx) in str(err.value)
    with pytest.raises(MonodistError, match="not found"):
        OnnxDetector(tmp_path / "missing.onnx")


def test_cuda_requested_without_cuda_fails(tmp_path: Path) -> None:
    if "CUDAExecutionProvider" in import_onnxruntime().get_available_providers():
        pytest.skip("this onnxruntime has CUDA")
    path = make_model(tmp_path / "m.onnx", [CAR])
    with pytest.raises(MonodistError, match="CUDAExecutionProvider"):
        OnnxDetector(path, device="cuda")
    with pytest.raises(MonodistError, match="unknown device"):
        OnnxDetector(path, device="tpu")
    assert OnnxDetector(path, device="auto").providers == ["CPUExecutionProvider"]


def test_threads_and_infer(tmp_path: Path) -> None:
    det = OnnxDetector(make_model(tmp_path / "m.onnx", [CAR]), threads=1)
    out = det.infer(np.zeros((1, 3, 224, 640), np.float32))
    np.testing.assert_allclose(out[0, 0, :4], [320, 112, 160, 112])


def test_model_info(tmp_path: Path) -> None:
    info = model_info(make_model(tmp_path / "m.onnx", [CAR]))
    assert info["opset"] == "ai.onnx 17"
    assert info["classes"] == "2: car, person" and info["architecture"] == "fake"
    assert info["metadata.format"] == "monodist-yolo/1"
    assert "height" in info["input"] and "[1, 1, 7]" in info["outputs"]
    plain = model_info(make_model(tmp_path / "p.onnx", [CAR], names=None, static_hw=(640, 640)))
    assert plain["metadata"].startswith("none usable") and "640" in plain["input"]


def test_read_names_file_errors(tmp_path: Path) -> None:
    empty = tmp_path / "empty.names"
    empty.write_text("\n \n")
    with pytest.raises(MonodistError, match="no class names"):
        read_names_file(empty)
    with pytest.raises(MonodistError, match="not found"):
        read_names_file(tmp_path / "missing.names")


def test_default_model_path_exists_or_none() -> None:
    path = default_model_path()
    assert path is None or (path.is_file() and path.suffix == ".onnx")


def test_inference_path_does_not_import_torch() -> None:
    code = (
        "import sys, monodist.detector, monodist.distance, monodist.preprocess, "
        "monodist.postprocess; sys.exit('torch' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_fixed_letterbox_size_for_a_dynamic_model(tmp_path: Path) -> None:
    path = make_model(tmp_path / "m.onnx", [CAR])
    det = OnnxDetector(path, imgsz=(640, 640))
    assert det.letterbox_hw == (640, 640) and det.imgsz == 640
    dets = det(KITTI_FRAME)  # the box is now 160x320 input px
    assert abs((dets.xyxy[0, 2] - dets.xyxy[0, 0]) - 160 * 1242 / 640) < 0.5
    assert OnnxDetector(path, imgsz=320).letterbox_hw is None
    with pytest.raises(MonodistError, match="multiples of the stride"):
        OnnxDetector(path, imgsz=(640, 300))


def test_names_count_checked_at_load_when_the_width_is_symbolic(tmp_path: Path) -> None:
    path = make_model(tmp_path / "m.onnx", [CAR])
    model = onnx.load(str(path))
    model.graph.output[0].type.tensor_type.shape.dim[2].dim_param = "row"  # as torch writes it
    onnx.save(model, str(path))
    assert OnnxDetector(path).names == ("car", "person")
    with pytest.raises(MonodistError, match="7 values, but 1 class names"):
        OnnxDetector(path, names=("car",))
