"""ONNX export: parity with PyTorch, dynamic shapes, metadata, int8, bad checkpoints."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from monodist.errors import MonodistError
from monodist.metadata import ModelMetadata
from monodist.runtime import import_onnxruntime
from monodist.train import export
from monodist.train.export import (
    PARITY_TOLERANCE,
    ExportReport,
    export_from_checkpoint,
    export_onnx,
    quantize_int8,
)
from monodist.train.model import ModelConfig, build_model, calibrate_batch_norm, decode_outputs

NAMES = ("car", "van", "truck")
KITTI_IMAGES = sorted((Path(__file__).parent / "data" / "kitti_train" / "image_2").glob("*.png"))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> ExportReport:
    """A random cbam-yolov7-tiny with real BN statistics (so outputs vary), exported once."""
    torch.manual_seed(0)
    model = build_model(ModelConfig("cbam-yolov7-tiny", len(NAMES)))
    calibrate_batch_norm(model, torch.rand(2, 3, 256, 256))
    path = tmp_path_factory.mktemp("export") / "model.onnx"
    # imgsz 320 keeps the parity runs cheap; the graph itself is the same at every size
    return export_onnx(model, path, names=NAMES, imgsz=320, training_data="unit test")


def _session(path: Path):
    ort = import_onnxruntime()
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_export_parity_at_two_shapes(exported: ExportReport) -> None:
    assert [(p.batch, p.height, p.width) for p in exported.parity] == [
        (1, 320, 320),
        (2, 192, 640),
    ]
    assert all(p.max_rel_diff < PARITY_TOLERANCE for p in exported.parity)
    # not trivially equal: the model's outputs depend on the input (BN statistics are real)
    assert all(p.max_rel_diff > 0 for p in exported.parity)
    onnx.checker.check_model(str(exported.path))


@pytest.mark.parametrize(("batch", "h", "w"), [(1, 224, 640), (2, 320, 320), (1, 96, 160)])
def test_dynamic_shapes(exported: ExportReport, batch: int, h: int, w: int) -> None:
    session = _session(exported.path)
    assert [i.name for i in session.get_inputs()] == ["images"]
    assert [o.name for o in session.get_outputs()] == ["output"]
    x = np.random.default_rng(0).random((batch, 3, h, w), dtype=np.float32)
    (out,) = session.run(["output"], {"images": x})
    n = sum(3 * (h // s) * (w // s) for s in (8, 16, 32))
    assert out.shape == (batch, n, 5 + len(NAMES))
    assert np.isfinite(out).all()
    assert out[..., 4:].min() >= 0 and out[..., 4:].max() <= 1  # sigmoids in the graph
    # centres lie on the grid of their level (at most 1.5 strides outside the image)
    assert (out[..., 0] > -48).all() and (out[..., 0] < w + 48).all()
    assert out[..., 1].std() > 0.2 * h  # rows spread over the whole image


def test_metadata_round_trip(exported: ExportReport) -> None:
    props = _session(exported.path).get_modelmeta().custom_metadata_map
    meta = ModelMetadata.from_props(props)
    assert meta == exported.metadata
    assert meta.names == NAMES
    assert meta.arch == "cbam-yolov7-tiny"
    assert meta.strides == (8, 16, 32)
    assert meta.imgsz == 320
    assert meta.training_data == "unit test"
    assert meta.monodist_version


def test_int8_export(exported: ExportReport, tmp_path: Path) -> None:
    assert KITTI_IMAGES, "KITTI fixture images missing"
    report = quantize_int8(exported.path, tmp_path / "model-int8.onnx", KITTI_IMAGES, timing_runs=1)
    assert report.num_calib_images == len(KITTI_IMAGES)
    assert report.int8_bytes < 0.35 * report.fp32_bytes
    assert report.fp32_ms > 0 and report.int8_ms > 0
    props = _session(report.path).get_modelmeta().custom_metadata_map
    assert ModelMetadata.from_props(props) == exported.metadata

    fp32, int8 = _outputs(exported.path, report.path, 640)
    assert int8.shape == fp32.shape
    # loosely close: every column (box, objectness, classes) strongly correlated with fp32
    corr = _column_correlations(fp32, int8)
    assert min(corr) > 0.6, corr
    assert np.median(np.abs(int8[0, :, :2] - fp32[0, :, :2])) < 8  # centres, input pixels


def _outputs(fp32: Path, int8: Path, imgsz: int) -> tuple[np.ndarray, np.ndarray]:
    """Both models' outputs on the first KITTI fixture frame, letterboxed at imgsz."""
    import cv2

    from monodist.preprocess import letterbox

    x, _ = letterbox(cv2.imread(str(KITTI_IMAGES[0])), imgsz)
    (a,), (b,) = (_session(path).run(["output"], {"images": x}) for path in (fp32, int8))
    return a, b


def _column_correlations(fp32: np.ndarray, int8: np.ndarray) -> list[float]:
    return [np.corrcoef(fp32[0, :, c], int8[0, :, c])[0, 1] for c in range(fp32.shape[-1])]


def test_int8_mse_ranges_reach_the_graph(exported: ExportReport, tmp_path: Path) -> None:
    """calibration="mse": each convolution's output, which only its LeakyReLU reads, gets a
    lopsided range (percentile ranges there are symmetric: zero point ~128)."""

    def quantised(calibration: str) -> Path:
        return quantize_int8(
            exported.path, tmp_path / f"{calibration}.onnx", KITTI_IMAGES, imgsz=320,
            timing_runs=1, calibration=calibration, bias_correction=False,
        ).path  # fmt: skip

    def pre_activation_zero_points(path: Path) -> list[int]:
        graph = onnx.load(str(path))
        stored = {t.name: onnx.numpy_helper.to_array(t) for t in graph.graph.initializer}
        return [
            int(stored[n.input[2]])
            for n in graph.graph.node
            if n.op_type == "QuantizeLinear" and n.input[0].endswith("/conv/Conv_output_0")
        ]

    mse_model = quantised("mse")
    mse = pre_activation_zero_points(mse_model)
    percentile = pre_activation_zero_points(quantised("percentile"))
    assert len(mse) == len(percentile) > 40
    assert np.median(mse) < np.median(percentile) - 5
    corr = _column_correlations(*_outputs(exported.path, mse_model, 320))
    assert min(corr) > 0.6, corr


def test_int8_calibrates_on_frames_of_different_shapes(
    exported: ExportReport, tmp_path: Path
) -> None:
    # a KITTI frame letterboxes to 640x224, a 16:9 frame to 640x384: the histogram methods
    # must see them one at a time instead of stacking their activations
    import cv2

    wide = tmp_path / "wide.jpg"
    cv2.imwrite(str(wide), cv2.resize(cv2.imread(str(KITTI_IMAGES[0])), (640, 360)))
    images = [KITTI_IMAGES[0], wide]
    for method in ("percentile", "entropy"):
        report = quantize_int8(
            exported.path, tmp_path / f"{method}.onnx", images, timing_runs=1, calibration=method
        )
        assert report.num_calib_images == 2
        (out,) = _session(report.path).run(
            ["output"], {"images": np.zeros((1, 3, 384, 640), np.float32)}
        )
        assert np.isfinite(out).all()
    with pytest.raises(MonodistError, match="unknown calibration 'kl'"):
        quantize_int8(exported.path, tmp_path / "x.onnx", images, calibration="kl")


def test_failed_verification_raises_and_leaves_no_file(tmp_path: Path, monkeypatch) -> None:
    def off_by_one_percent(self, images: torch.Tensor) -> torch.Tensor:
        return 1.01 * decode_outputs(self.model(images), self.model.anchors, self.model.strides)

    monkeypatch.setattr(export.ExportModel, "forward", off_by_one_percent)
    model = build_model(ModelConfig("yolov7-tiny", 1))
    out = tmp_path / "bad.onnx"
    with pytest.raises(MonodistError, match="differs from PyTorch") as err:
        export_onnx(model, out, names=["car"], imgsz=64)
    assert err.value.path == str(out)
    assert list(tmp_path.iterdir()) == []


def _save_checkpoint(path: Path, arch: str, num_classes: int, **extra: object) -> None:
    model = build_model(ModelConfig(arch, num_classes))
    torch.save(
        {"config": {"model": asdict(model.config)}, "state_dict": model.state_dict(), **extra},
        path,
    )


def test_export_from_checkpoint_reads_names(tmp_path: Path, monkeypatch) -> None:
    # export_onnx itself is covered by the fixture; here only what reaches it from a checkpoint
    calls = []
    monkeypatch.setattr(export, "export_onnx", lambda model, out, **kw: calls.append((model, kw)))
    ckpt = tmp_path / "best.pt"
    _save_checkpoint(ckpt, "yolov7-tiny", 2, names=["car", "person"], training_data="kitti")
    saved = torch.load(ckpt, weights_only=True)["state_dict"]
    export_from_checkpoint(ckpt, "yolov7-tiny", tmp_path / "m.onnx", imgsz=320)
    ((model, kwargs),) = calls
    assert model.config == ModelConfig("yolov7-tiny", 2)
    torch.testing.assert_close(model.state_dict(), saved)
    assert kwargs["names"] == ("car", "person")
    assert kwargs["training_data"] == "kitti"
    assert kwargs["imgsz"] == 320


def test_bad_checkpoints_raise_monodist_error(tmp_path: Path) -> None:
    out = tmp_path / "m.onnx"
    missing = tmp_path / "missing.pt"
    with pytest.raises(MonodistError, match="checkpoint not found") as err:
        export_from_checkpoint(missing, "yolov7-tiny", out)
    assert err.value.path == str(missing)

    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a zip archive, not a pickle")
    with pytest.raises(MonodistError, match="not a torch checkpoint") as err:
        export_from_checkpoint(corrupt, None, out)
    assert err.value.path == str(corrupt)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(b"PK\x03\x04" + b"\x00" * 60)  # a zip header, then nothing
    with pytest.raises(MonodistError, match="weights-only torch checkpoint"):
        export_from_checkpoint(cut, None, out)

    other = tmp_path / "tiny.pt"
    _save_checkpoint(other, "yolov7-tiny", 2, names=["a", "b"])
    with pytest.raises(MonodistError, match="holds a yolov7-tiny model, not cbam-yolov7-tiny"):
        export_from_checkpoint(other, "cbam-yolov7-tiny", out)

    nameless = tmp_path / "nameless.pt"
    _save_checkpoint(nameless, "yolov7-tiny", 2)
    with pytest.raises(MonodistError, match="no class names"):
        export_from_checkpoint(nameless, None, out)

    with pytest.raises(MonodistError, match="calibration images"):
        export_from_checkpoint(other, None, out, int8=True)
    assert not out.exists()  # every failure above happened before anything was written


def test_bias_correction_assumes_the_weights_onnxruntime_stores(
    exported: ExportReport, tmp_path: Path
) -> None:
    from onnx import numpy_helper

    from monodist.train.bias_correction import quantised_weights

    plain = quantize_int8(
        exported.path, tmp_path / "plain.onnx", KITTI_IMAGES, timing_runs=1, bias_correction=False
    )

    # the weights onnxruntime stores are the ones the correction assumed (7-bit, per channel)
    def tensors(path: Path) -> dict[str, np.ndarray]:
        return {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}

    stored, fp32 = tensors(plain.path), tensors(exported.path)
    name = "model.backbone.stage2.chain.0.conv.weight"
    scale = stored[f"{name}_scale"].reshape(-1, 1, 1, 1)
    assert np.abs(stored[f"{name}_quantized"]).max() <= 64
    np.testing.assert_allclose(
        stored[f"{name}_quantized"] * scale, quantised_weights(fp32[name], True), atol=1e-6
    )
    # the stem convs stay float
    assert "model.backbone.stem.0.conv.weight_quantized" not in stored


def test_bias_correction_takes_back_the_mean_shift_of_rounded_weights() -> None:
    """A conv with its weights rounded as onnxruntime rounds them (7-bit, per channel) moves its
    mean output over the calibration inputs; the corrected bias takes that shift back exactly.
    (Through a whole network the nonlinearities blur this: there the figure that counts is the
    validation AP of the shipped copy, models/README.md.)"""
    from onnx import TensorProto, helper, numpy_helper

    from monodist.train.bias_correction import correct_biases, quantised_weights

    rng = np.random.default_rng(0)
    w = rng.normal(0, 0.3, (8, 3, 1, 1)).astype(np.float32)
    b = rng.normal(0, 0.1, 8).astype(np.float32)
    inputs = [rng.uniform(0, 1, (1, 3, 16, 24)).astype(np.float32) for _ in range(4)]

    def model(weight: np.ndarray, bias: np.ndarray) -> onnx.ModelProto:
        graph = helper.make_graph(
            [helper.make_node("Conv", ["images", "w", "b"], ["output"], name="conv")],
            "one_conv",
            [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, None, None])],
            [helper.make_tensor_value_info("output", TensorProto.FLOAT, None)],
            [numpy_helper.from_array(weight, "w"), numpy_helper.from_array(bias, "b")],
        )
        return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])

    def mean_output(m: onnx.ModelProto) -> np.ndarray:
        ort = import_onnxruntime()
        session = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
        return np.mean([session.run(None, {"images": x})[0] for x in inputs], axis=(0, 1, 3, 4))

    corrected = model(w, b)
    assert correct_biases(corrected, inputs, reduce_range=True) == 1
    b_corrected = numpy_helper.to_array(corrected.graph.initializer[1])
    w_q = quantised_weights(w, True).astype(np.float32)
    ref = mean_output(model(w, b))
    assert np.abs(mean_output(model(w_q, b)) - ref).max() > 1e-3  # rounding moves the mean ...
    np.testing.assert_allclose(mean_output(model(w_q, b_corrected)), ref, atol=1e-5)  # ... back
