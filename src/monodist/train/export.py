"""PyTorch model -> ONNX file of the monodist contract, verified; optionally a static int8 copy.

The graph is `ExportModel`: the fused network followed by YOLOv7 decoding, with the grids built
from the input's own shape, so one file runs at every (B, H, W) (H, W multiples of 32). Input
`images` float32 (B, 3, H, W) RGB 0..1; output `output` (B, N, 5 + nc) rows (cx, cy, w, h in
input pixels, obj, class scores). NMS stays outside the graph. `monodist.metadata.ModelMetadata`
goes into `metadata_props`.

We use the TorchScript exporter (`torch.onnx.export(..., dynamo=False)`): the default dynamo
exporter of torch >= 2.9 needs onnxscript and has failed on some YOLO graphs, while the traced
graph exports the grids as Shape/Range ops that stay dynamic.

Every export is verified unless told not to: `onnx.checker`, then onnxruntime against the
*unfused* PyTorch model (so the check also proves that BN folding, RepConv re-parameterisation
and implicit folding are exact) on random input at two shapes. The difference measure is, per
output column (cx, cy, w, h, obj, each class), max |onnx - torch| divided by max |torch| of that
column (floor 1e-6), and the report gives the worst column; export fails at 1e-4 or more,
unless PyTorch's own float32 error is at least half as large (see `verify_onnx`). Normalising
per column keeps box coordinates (hundreds of pixels) from hiding errors in the scores (0..1).
"""

from __future__ import annotations

import contextlib
import copy
import io
import statistics
import tempfile
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from monodist.errors import MonodistError, first_line
from monodist.metadata import ModelMetadata, read_props, write_props
from monodist.runtime import import_onnxruntime
from monodist.train.bias_correction import correct_biases
from monodist.train.checkpoint import arch_of, read_checkpoint
from monodist.train.int8_ranges import mse_ranges, quantised_activations
from monodist.train.model import (
    ARCHS,
    STRIDES,
    ModelConfig,
    Yolo,
    build_model,
    decode_outputs,
    model_from_checkpoint,
)

PARITY_TOLERANCE = 1e-4
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
# activation range methods of quantize_int8
CALIBRATIONS = ("entropy", "minmax", "mse", "percentile")


@dataclass(frozen=True)
class Parity:
    """Worst per-column relative difference between onnxruntime and PyTorch at one input."""

    batch: int
    height: int
    width: int
    max_rel_diff: float
    fp32_noise: float | None = None  # PyTorch float32 vs float64, measured only if needed


@dataclass(frozen=True)
class Int8Report:
    """Result of `quantize_int8`: sizes and the speed of both models on the same input."""

    path: Path
    fp32_bytes: int
    int8_bytes: int
    fp32_ms: float  # median latency, batch 1, at timing_hw
    int8_ms: float
    timing_hw: tuple[int, int]
    num_calib_images: int

    @property
    def speedup(self) -> float:
        """fp32 time / int8 time (> 1: int8 is faster)."""
        return self.fp32_ms / self.int8_ms

    @property
    def size_ratio(self) -> float:
        return self.int8_bytes / self.fp32_bytes


@dataclass(frozen=True)
class ExportReport:
    """What `export_onnx` wrote and how well it matches PyTorch."""

    path: Path
    metadata: ModelMetadata
    opset: int
    file_bytes: int
    export_s: float  # tracing, ONNX conversion and writing the file
    verify_s: float
    parity: tuple[Parity, ...]  # empty when verify=False
    int8: Int8Report | None = None


class ExportModel(nn.Module):
    """The exported graph: a (fused) `Yolo` and its decoding; images -> (B, N, 5 + nc)."""

    def __init__(self, model: Yolo) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: Tensor) -> Tensor:
        return decode_outputs(self.model(images), self.model.anchors, self.model.strides)


def export_onnx(
    model: Yolo,
    output: Path,
    *,
    names: Sequence[str],
    imgsz: int = 640,
    opset: int = 17,
    training_data: str = "",
    verify: bool = True,
) -> ExportReport:
    """Fuse a copy of `model`, export it with decoding to `output`, and verify it.

    `model` itself is left unfused and in its original train/eval mode. Raises MonodistError
    when names do not fit the model, or when verification fails.
    """
    from monodist import __version__

    output = Path(output)
    names = tuple(str(n) for n in names)
    if len(names) != model.config.num_classes:
        raise MonodistError(
            f"{len(names)} class names given for a model with {model.config.num_classes} classes",
            path=output,
        )
    if imgsz <= 0 or imgsz % max(STRIDES):
        raise MonodistError(f"imgsz must be a positive multiple of {max(STRIDES)}, got {imgsz}")
    metadata = ModelMetadata(
        names=names,
        strides=STRIDES,
        imgsz=imgsz,
        arch=model.config.arch,
        normalization="rgb/255",
        training_data=training_data,
        monodist_version=__version__,
    )

    start = time.perf_counter()
    fused = copy.deepcopy(model).float().cpu().fuse()
    wrapper = ExportModel(fused).eval()
    output.parent.mkdir(parents=True, exist_ok=True)
    # written under a temporary name and moved into place only once verified, so a failed
    # export never leaves a file that looks usable
    partial = output.with_name(output.name + ".partial")
    try:
        _trace_to_onnx(wrapper, partial, imgsz, opset)
        write_props(partial, metadata.to_props())
        export_s = time.perf_counter() - start
        start = time.perf_counter()
        try:
            parity = verify_onnx(partial, model, parity_shapes(imgsz)) if verify else ()
        except MonodistError as exc:
            raise MonodistError(exc.message, path=output) from None
        verify_s = time.perf_counter() - start if verify else 0.0
        partial.replace(output)
    finally:
        partial.unlink(missing_ok=True)
    return ExportReport(
        path=output,
        metadata=metadata,
        opset=opset,
        file_bytes=output.stat().st_size,
        export_s=export_s,
        verify_s=verify_s,
        parity=parity,
    )


def _trace_to_onnx(wrapper: ExportModel, path: Path, imgsz: int, opset: int) -> None:
    with warnings.catch_warnings(), torch.no_grad():
        # The TorchScript exporter is deprecated in favour of dynamo and says so; tracer warnings
        # about shape-derived Python ints are expected (the grids are traced as Shape ops).
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper,
            (torch.zeros(1, 3, imgsz, imgsz),),
            str(path),
            input_names=["images"],
            output_names=["output"],
            dynamic_axes={
                "images": {0: "batch", 2: "height", 3: "width"},
                "output": {0: "batch", 1: "boxes"},
            },
            opset_version=opset,
            do_constant_folding=True,
            dynamo=False,
        )


def parity_shapes(imgsz: int) -> tuple[tuple[int, int, int], ...]:
    """(batch, H, W) checked after export: a square and a dashcam-like rectangle, batch 2.

    For imgsz 640: (1, 640, 640) and (2, 384, 1248), the second with proportions of KITTI.
    """

    def to32(v: float) -> int:
        return max(32, round(v / 32) * 32)

    return ((1, imgsz, imgsz), (2, to32(imgsz * 0.6), to32(imgsz * 1.95)))


def verify_onnx(
    path: Path, model: Yolo, shapes: Sequence[tuple[int, int, int]], seed: int = 0
) -> tuple[Parity, ...]:
    """Check the file with onnx.checker and compare onnxruntime with PyTorch at `shapes`.

    Raises MonodistError when the file is invalid or a difference is too large: at least
    PARITY_TOLERANCE and more than twice PyTorch's own float32 error (`Parity.fp32_noise`,
    measured against a float64 run only when the tolerance is exceeded). The second condition
    keeps ill-conditioned models (random or barely trained full yolov7 amplifies float32
    rounding to ~1e-3) from failing an export that is in fact exact.
    """
    import onnx

    try:
        onnx.checker.check_model(str(path))
    except onnx.checker.ValidationError as exc:
        raise MonodistError(f"exported ONNX is invalid: {first_line(exc)}", path) from None
    session = _session(path)
    generator = torch.Generator().manual_seed(seed)
    was_training = model.training
    model.eval()
    results = []
    try:
        for batch, h, w in shapes:
            x = torch.rand(batch, 3, h, w, generator=generator)
            expected = _decoded(model, x)
            (got,) = session.run(["output"], {"images": x.numpy()})
            if got.shape != expected.shape:
                raise MonodistError(
                    f"ONNX output shape {got.shape} != PyTorch {expected.shape} at {h}x{w}", path
                )
            diff = max_relative_difference(got, expected)
            noise = None
            if not diff < PARITY_TOLERANCE:
                reference64 = _decoded(copy.deepcopy(model).double(), x)
                noise = max_relative_difference(expected, reference64)
                if not diff <= 2.0 * noise:
                    raise MonodistError(
                        f"ONNX output differs from PyTorch at {batch}x3x{h}x{w}: max relative "
                        f"difference {diff:.2e} >= {PARITY_TOLERANCE:.0e} and > 2 x PyTorch's "
                        f"own float32 error {noise:.2e}",
                        path,
                    )
            results.append(Parity(batch, h, w, diff, noise))
    finally:
        model.train(was_training)
    return tuple(results)


@torch.no_grad()
def _decoded(model: Yolo, x: Tensor) -> np.ndarray:
    """PyTorch reference: decoded output of `model` (in its dtype and device) as float64."""
    param = next(model.parameters())
    raw = model(x.to(param.device, param.dtype))
    return decode_outputs(raw, model.anchors, model.strides).double().cpu().numpy()


def max_relative_difference(got: np.ndarray, expected: np.ndarray, eps: float = 1e-6) -> float:
    """Per last-axis column: max |got - expected| / max |expected| (floor eps); the worst column."""
    got = got.reshape(-1, got.shape[-1]).astype(np.float64)
    expected = expected.reshape(-1, expected.shape[-1]).astype(np.float64)
    scale = np.maximum(np.abs(expected).max(axis=0), eps)
    return float((np.abs(got - expected).max(axis=0) / scale).max())


def quantize_int8(
    fp32_path: Path,
    output: Path,
    calib_images: Sequence[Path],
    imgsz: int = 640,
    *,
    timing_runs: int = 7,
    reduce_range: bool = True,
    calibration: str = "mse",
    bias_correction: bool = False,
) -> Int8Report:
    """Static QDQ int8 copy of an exported model, calibrated on letterboxed images.

    Activations are uint8 and weights int8 per channel (int8 activations run slower than fp32 on
    x86 CPUs without VNNI), with 7-bit weight range (`reduce_range`): CPUs without VNNI add
    pairs of u8 x s8 products in 16 bits (`vpmaddubsw`), which overflow with 8-bit weights and
    made the int8 model differ from fp32 there (objectness correlation 0.51 in the export test on
    a Skylake-class Xeon); 2 * 255 * 63 fits, so the model computes the same on every x86 CPU.
    `reduce_range=False` gives the 8-bit layout, for comparing the two
    (benchmarks/int8_layouts.py).
    Activation ranges (`calibration`): "mse" (the default; `monodist.train.int8_ranges`) gives
    each tensor the range of least squared rounding error, measured after the LeakyReLU where
    one follows, and came closest to fp32 on the shipped detector; "entropy" (onnxruntime's
    KL-divergence thresholds), "minmax" (each tensor's extremes) and "percentile" (its
    99.999th percentile) are onnxruntime's own (models/README.md has the figures). Every method
    sees one image at a time, so calibration images may differ in shape.
    Kept float: the box decoding tail and the three 1x1 head convs (uint8
    box coordinates would be ~5 px coarse at 1248 px, and those convs are a tiny share of the
    work), the CBAM modules (nodes under `/cbam/`): onnxruntime has no uint8 kernels for
    their reductions, so quantising them only adds Q/DQ pairs (measured 5 % slower on
    cbam-yolov7-tiny, and twice the fp32 time when CBAM also sat at stride 2), and the two
    stem convs (`/backbone/stem/`): the largest single loss of signal-to-quantisation-noise
    (32 -> 26 dB after them on the shipped detector, the output reaches ~10 dB), for ~8 % of
    the work. `bias_correction` folds each quantised conv's mean weight-rounding shift into its
    float bias first (`monodist.train.bias_correction`; off by default: it cost the shipped
    detector AP). Metadata is
    copied from the fp32 model. Both models are timed (median of `timing_runs` after a warm-up,
    interleaved) on the first calibration image.
    """
    import onnx

    if calibration not in CALIBRATIONS:
        raise MonodistError(
            f"unknown calibration {calibration!r}, expected one of {', '.join(CALIBRATIONS)}"
        )
    ort = import_onnxruntime()
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    fp32_path, output = Path(fp32_path), Path(output)
    inputs = [_load_letterboxed(Path(p), imgsz) for p in calib_images]
    if not inputs:
        raise MonodistError("int8 quantisation needs at least one calibration image", fp32_path)

    class Reader(CalibrationDataReader):
        # __len__ and set_range let onnxruntime calibrate in slices (CalibStridedMinMax, which
        # despite its name serves every method): one image per slice, so the histogram
        # methods never stack activations of different shapes.
        def __init__(self, frames: Sequence[np.ndarray]) -> None:
            self.frames = frames
            self.set_range(0, len(frames))

        def __len__(self) -> int:
            return len(self.frames)

        def set_range(self, start_index: int, end_index: int) -> None:
            self._it: Iterator[np.ndarray] = iter(self.frames[start_index:end_index])

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self._it, None)
            return None if x is None else {"images": x}

    def quantise(
        source: Path, target: Path, frames: Sequence[np.ndarray], method: str,
        overrides: Mapping[str, tuple[float, float]], keep_float: list[str],
    ) -> None:  # fmt: skip
        # onnxruntime's histogram calibrators print their bin counts: keep stdout for our lines
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            quantize_static(
                str(source),
                str(target),
                Reader(frames),
                quant_format=QuantFormat.QDQ,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                per_channel=True,
                reduce_range=reduce_range,  # 7-bit weights: no 16-bit saturation without VNNI
                nodes_to_exclude=keep_float,
                calibrate_method={
                    "entropy": CalibrationMethod.Entropy,
                    "minmax": CalibrationMethod.MinMax,
                    "percentile": CalibrationMethod.Percentile,
                }[method],
                extra_options={
                    "CalibStridedMinMax": 1,
                    "CalibPercentile": 99.999,
                    "TensorQuantOverrides": {
                        name: [{"rmin": np.array(lo, np.float32), "rmax": np.array(hi, np.float32)}]
                        for name, (lo, hi) in overrides.items()
                    },
                },
            )

    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="monodist-int8-") as tmp:
        pre = Path(tmp) / "pre.onnx"
        # shape inference + graph optimisation, as onnxruntime recommends before quantisation;
        # its symbolic shape inference gives up on the dynamic grid ops, ONNX's own suffices
        quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
        graph = onnx.load(str(pre))
        keep_float = _float_tail(graph) + [
            n.name for n in graph.graph.node if "/cbam/" in n.name or "/backbone/stem/" in n.name
        ]
        if bias_correction:
            correct_biases(graph, inputs, reduce_range=reduce_range, skip=keep_float)
            onnx.save(graph, str(pre))
        if calibration == "mse":
            # a first pass on one frame names the tensors onnxruntime quantises; every one of
            # them then gets its range from us, so the final pass calibrates on one frame too
            first = Path(tmp) / "first.onnx"
            quantise(pre, first, inputs[:1], "minmax", {}, keep_float)
            names = quantised_activations(onnx.load(str(first)))
            ranges = mse_ranges(graph, names, inputs)
            quantise(pre, output, inputs[:1], "minmax", ranges, keep_float)
        else:
            quantise(pre, output, inputs, calibration, {}, keep_float)
    write_props(output, read_props(fp32_path))

    x = inputs[0]
    fp32_ms, int8_ms = _median_ms([_session(fp32_path, ort), _session(output, ort)], x, timing_runs)
    return Int8Report(
        path=output,
        fp32_bytes=fp32_path.stat().st_size,
        int8_bytes=output.stat().st_size,
        fp32_ms=fp32_ms,
        int8_ms=int8_ms,
        timing_hw=(int(x.shape[2]), int(x.shape[3])),
        num_calib_images=len(inputs),
    )


def export_from_checkpoint(
    weights: Path | None,
    arch: str | None,
    output: Path,
    *,
    imgsz: int = 640,
    opset: int = 17,
    int8: bool = False,
    calib_images: Path | None = None,
    calibration: str = "mse",
    num_classes: int | None = None,
    names: Sequence[str] | None = None,
    training_data: str | None = None,
    verify: bool = True,
) -> ExportReport:
    """`monodist export`: a checkpoint (or, without one, random weights of `arch`) to ONNX.

    Checkpoint: `{"config": {"model": asdict(ModelConfig)}, "state_dict": ...}` plus optional
    `names` (class names, also looked up as config["data"]["names"]) and `training_data`.
    Explicit `names` / `training_data` win. Random weights (seed 0) are for smoke tests of the
    runtime; they need `arch` and `names` or `num_classes`. With `int8`, the quantised copy is
    written next to `output` as `<stem>-int8.onnx`, calibrated on the images in `calib_images`
    (a folder or one file) with the `calibration` method of `quantize_int8`. Raises
    MonodistError on any bad input, naming the file.
    """
    calib = _calibration_images(calib_images) if int8 else []
    if weights is None:
        if arch is None:
            raise MonodistError("give a checkpoint or an --arch for random weights")
        if arch not in ARCHS:
            raise MonodistError(f"unknown arch {arch!r}, expected one of {', '.join(ARCHS)}")
        nc = len(names) if names else (num_classes or 5)
        with torch.random.fork_rng():
            torch.manual_seed(0)
            model = build_model(ModelConfig(arch, nc))
        names = tuple(names) if names else tuple(f"class{i}" for i in range(nc))
        training_data = training_data or "none (random weights)"
    else:
        ckpt = read_checkpoint(Path(weights))
        ckpt_arch = arch_of(ckpt)
        if arch is not None and ckpt_arch is not None and ckpt_arch != arch:
            raise MonodistError(f"checkpoint holds a {ckpt_arch} model, not {arch}", path=weights)
        model = model_from_checkpoint(ckpt, source=weights)
        names = tuple(names) if names else _checkpoint_names(ckpt)
        if not names:
            raise MonodistError("checkpoint has no class names; pass them explicitly", weights)
        if training_data is None:
            training_data = str(ckpt.get("training_data", ""))
    report = export_onnx(
        model,
        Path(output),
        names=names,
        imgsz=imgsz,
        opset=opset,
        training_data=training_data or "",
        verify=verify,
    )
    if int8:
        out = Path(output)
        report = replace(
            report, int8=quantize_int8(out, int8_path(out), calib, imgsz, calibration=calibration)
        )
    return report


def int8_path(output: Path) -> Path:
    """Where `--int8` writes the int8 copy of `output`: STEM-int8.onnx beside it."""
    return output.with_name(f"{output.stem}-int8{output.suffix or '.onnx'}")


def _checkpoint_names(ckpt: dict[str, Any]) -> tuple[str, ...]:
    names = ckpt.get("names")
    config = ckpt.get("config")
    if not names and isinstance(config, dict):
        data = config.get("data")
        names = data.get("names") if isinstance(data, dict) else None
    return tuple(str(n) for n in names) if names else ()


def _calibration_images(source: Path | None) -> list[Path]:
    if source is None:
        raise MonodistError("int8 export needs calibration images (a folder of images)")
    source = Path(source)
    if source.is_file():
        return [source]
    if not source.is_dir():
        raise MonodistError("calibration images not found", path=source)
    images = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise MonodistError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in folder", path=source)
    return images


def _load_letterboxed(path: Path, imgsz: int) -> np.ndarray:
    import cv2

    from monodist.preprocess import letterbox

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise MonodistError("cannot read image", path=path)
    tensor, _ = letterbox(image, imgsz, max(STRIDES))
    return tensor


def _float_tail(model: Any) -> list[str]:
    """Names of the nodes from the last convolutions (included) to the output.

    Walks back from the graph output and stops at Conv nodes, which are kept too: that is the
    three head convs and the whole decoding (sigmoids, grids, anchors, concat).
    """
    producer = {out: node for node in model.graph.node for out in node.output}
    tail: dict[str, Any] = {}
    stack = [o.name for o in model.graph.output]
    while stack:
        node = producer.get(stack.pop())
        if node is None or node.name in tail:
            continue
        tail[node.name] = node
        if node.op_type != "Conv":
            stack.extend(node.input)
    return list(tail)


def _session(path: Path, ort: Any = None) -> Any:
    ort = ort or import_onnxruntime()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    if session.get_providers()[0] != "CPUExecutionProvider":
        raise MonodistError(f"onnxruntime chose {session.get_providers()}", path=path)
    return session


def _median_ms(sessions: Sequence[Any], x: np.ndarray, runs: int) -> list[float]:
    """Median latency of each session on `x`; runs interleaved so load changes hit all alike."""
    times: list[list[float]] = [[] for _ in sessions]
    for session in sessions:
        session.run(None, {"images": x})  # warm-up: allocations, kernel selection
    for _ in range(max(1, runs)):
        for session, record in zip(sessions, times, strict=True):
            start = time.perf_counter()
            session.run(None, {"images": x})
            record.append((time.perf_counter() - start) * 1000.0)
    return [statistics.median(record) for record in times]
