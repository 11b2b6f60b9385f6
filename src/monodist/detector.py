"""The ONNX detector: one onnxruntime session, driven by the model's own metadata.

`OnnxDetector(model)(frame_bgr) -> Detections` in frame pixels. Class names, strides and the
default input size come from the metadata `monodist export` writes (`monodist.metadata`); a plain
YOLOv7 ONNX from WongKinYiu's `export.py --grid` (same row layout, usually a fixed 640x640 input)
works too when the class names are given. Providers are named explicitly and checked after the
session is made: asking for CUDA and not getting it is an error, never a quiet CPU run.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from monodist.depth.interval import box_noise
from monodist.detections import Detections
from monodist.errors import MonodistError, first_line
from monodist.metadata import FORMAT, ModelMetadata
from monodist.postprocess import batched_nms, decode
from monodist.preprocess import Letterbox, fitted_size, letterbox
from monodist.runtime import import_onnxruntime, session_options
from monodist.wbf import weighted_boxes_fusion

CUDA = "CUDAExecutionProvider"
CPU = "CPUExecutionProvider"
_BACKENDS = {CPU: "CPU provider", CUDA: "CUDA"}
MAX_NMS = 30_000  # at most this many candidates (best scores) enter NMS, as in YOLOv7


def read_names_file(path: Path) -> tuple[str, ...]:
    """Class names, one per line (darknet `coco.names` style); blank lines are skipped."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MonodistError("names file not found", path=path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MonodistError(f"cannot read names file ({exc})", path=path) from None
    names = tuple(line.strip() for line in text.splitlines() if line.strip())
    if not names:
        raise MonodistError("names file holds no class names", path=path)
    return names


def default_model_path(precision: str = "fp32") -> Path | None:
    """The shipped default detector (`models/default.onnx`, or its int8 copy
    `default-int8.onnx`), or None if not installed."""
    from monodist.models import shipped_model

    return shipped_model("default-int8.onnx" if precision == "int8" else "default.onnx")


def int8_loss_of(model: Path) -> tuple[float, ...] | None:
    """The (AP50, AP70[, Car IDF1]) an int8 model loses to fp32 on validation, from its metadata.

    Read from the file's protobuf, not through an onnxruntime session: `--precision auto`
    asks this at every start on VNNI CPUs, and a session costs 0.17 s against 2 ms.
    """
    try:
        return ModelMetadata.from_props(_metadata_props(Path(model))).int8_loss
    except (KeyError, ValueError, TypeError, IndexError, UnicodeDecodeError):
        return None


def _providers(device: str, available: Sequence[str]) -> tuple[list[Any], bool]:
    """onnxruntime providers for a device name, and whether CUDA is required."""
    name, _, index = device.lower().partition(":")
    if name == "cpu" and not index:
        return [CPU], False
    if name == "auto" and not index:
        return ([CUDA, CPU] if CUDA in available else [CPU]), False
    if name == "cuda" and (not index or index.isdigit()):
        if CUDA not in available:
            raise MonodistError(
                f"device {device!r} asked for, but this onnxruntime has no {CUDA} "
                f"(available: {', '.join(available)}); install onnxruntime-gpu or use --device cpu"
            )
        return [(CUDA, {"device_id": int(index or 0)}), CPU], True
    raise MonodistError(f"unknown device {device!r}; use cpu, openvino, cuda, cuda:N or auto")


def resolve_device(device: str) -> str:
    """ "openvino" where `auto` picks the OpenVINO plugin, else `device` as given.

    auto: CUDA where this onnxruntime has it, else OpenVINO where its plugin is installed and
    the CPU runs it in bf16 (monodist.openvino), else the CPU provider. Resolved before the
    model is chosen, so its precision can follow the device.
    """
    if device.lower() != "auto":
        return device
    ort = import_onnxruntime()
    if CUDA in ort.get_available_providers():
        return device
    from monodist.openvino import for_device

    return "openvino" if for_device(ort, "auto") is not None else device


def _open_session(
    model: Path, device: str = "cpu", threads: int | None = None, streams: int = 1
) -> Any:
    """One onnxruntime InferenceSession on `device` (see `resolve_device` for auto), with its
    providers checked; `streams` concurrent runs are planned (OpenVINO sets up one stream each)."""
    ort = import_onnxruntime()
    if not model.is_file():
        raise MonodistError("model file not found", path=model)
    device = resolve_device(device)
    openvino = None
    if device.lower() == "openvino":
        from monodist.openvino import EP_NAME, for_device

        openvino = for_device(ort, "openvino")
    available = ort.get_available_providers()
    options = session_options(ort, threads)
    if openvino is not None:
        providers, need_cuda = openvino.configure(options, threads, streams), False
    else:
        providers, need_cuda = _providers(device, available)
    try:
        session = ort.InferenceSession(
            str(model), sess_options=options, providers=providers or None
        )
    except Exception as exc:  # onnxruntime raises its own pybind types (InvalidProtobuf, Fail...)
        raise MonodistError(
            f"cannot load as an ONNX model: {first_line(exc)}", path=model
        ) from None
    if openvino is not None and session.get_providers()[0] != EP_NAME:
        raise MonodistError(
            f"the OpenVINO provider did not take the model (session runs on "
            f"{session.get_providers()}); use --device cpu",
            path=model,
        )
    if need_cuda and session.get_providers()[0] != CUDA:
        raise MonodistError(
            f"{CUDA} failed to load (session runs on {session.get_providers()}); check the "
            "CUDA / cuDNN libraries or use --device cpu",
            path=model,
        )
    return session


def _output_arg(session: Any, model: Path) -> Any:
    """The detection output: the one named `output`, else the first of rank 3."""
    outputs = session.get_outputs()
    for out in outputs:
        if out.name == "output":
            return out
    for out in outputs:
        if len(out.shape) == 3:
            return out
    shapes = ", ".join(f"{o.name} {o.shape}" for o in outputs)
    raise MonodistError(
        f"no (batch, boxes, 5 + classes) output (outputs: {shapes}); export YOLOv7 with --grid",
        path=model,
    )


def _read_metadata(
    session: Any, model: Path, names: Sequence[str] | None, static_hw: tuple[int, int] | None
) -> ModelMetadata:
    """The model's ModelMetadata, or one built from `names` for a model without it."""
    props = dict(session.get_modelmeta().custom_metadata_map)
    if "names" in props:
        try:
            meta = ModelMetadata.from_props(props)
        except (KeyError, ValueError, TypeError) as exc:
            raise MonodistError(f"malformed monodist metadata ({exc})", path=model) from None
        if meta.format != FORMAT:
            raise MonodistError(
                f"model format {meta.format!r} is not supported (expected {FORMAT!r})", path=model
            )
        return meta if names is None else dataclasses.replace(meta, names=tuple(names))
    if names is None:
        raise MonodistError(
            "model has no monodist metadata (class names); pass its names file with --names",
            path=model,
        )
    imgsz = max(static_hw) if static_hw else 640
    return ModelMetadata(names=tuple(names), imgsz=imgsz, arch="unknown", format="none")


def _static_hw(shape: Sequence[Any]) -> tuple[int, int] | None:
    """(H, W) if both are fixed integers in an input shape (B, 3, H, W), else None."""
    h, w = shape[2], shape[3]
    return (h, w) if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0 else None


class OnnxDetector:
    """Run a YOLO-style ONNX detector on BGR frames; one session for the detector's life.

    model: path of the .onnx. names: class names overriding (or, for a model without monodist
    metadata, supplying) the model's. imgsz: size of the letterboxed input
    (`monodist.preprocess.letterbox_shape`; default from the metadata), or a fixed (H, W) every
    frame is letterboxed to (multiples of the stride); a fixed-shape model always runs at its
    shape. conf / iou: score threshold and NMS IoU. classes: keep only these class names.
    threads: onnxruntime intra-op threads (default: onnxruntime's choice, all cores). device:
    cpu, openvino, cuda, cuda:N or auto. streams: frames the caller runs through the model at
    once (OpenVINO gives each a stream of its own). max_det: most boxes per frame, best first.
    tta: also run the mirrored frame and fuse the two passes' boxes (`flip_fused`): twice the
    model time, for tighter boxes and better distances (models/README.md).
    """

    def __init__(
        self,
        model: Path,
        *,
        names: Sequence[str] | None = None,
        imgsz: int | tuple[int, int] | None = None,
        conf: float = 0.25,
        iou: float = 0.45,
        classes: Sequence[str] | None = None,
        threads: int | None = None,
        device: str = "cpu",
        streams: int = 1,
        max_det: int = 300,
        tta: bool = False,
    ) -> None:
        model = Path(model)
        if not 0.0 <= conf <= 1.0 or not 0.0 <= iou <= 1.0:
            raise MonodistError(f"conf and iou must lie in [0, 1], got conf {conf}, iou {iou}")
        if max_det < 1:
            raise MonodistError(f"max_det must be at least 1, got {max_det}")
        self.model_path = model
        self._session = _open_session(model, device, threads, streams)
        self._box_noise = box_noise()  # monodist.depth.interval.BoxNoise, read once
        self.providers: list[str] = list(self._session.get_providers())
        # what runs the model, for the run summary: 'CPU provider', 'OpenVINO bf16', 'CUDA'
        self.backend = _BACKENDS.get(self.providers[0], self.providers[0])
        if self.providers[0] == "OpenVINOExecutionProvider":
            from monodist.openvino import load

            self.backend = load(import_onnxruntime()).label()

        inp = self._session.get_inputs()[0]
        if len(inp.shape) != 4:
            raise MonodistError(f"input {inp.name} {inp.shape} is not (B, 3, H, W)", path=model)
        self.input_hw: tuple[int, int] | None = _static_hw(inp.shape)
        self._input_name = inp.name
        self._input_dtype = np.float16 if inp.type == "tensor(float16)" else np.float32
        out = _output_arg(self._session, model)
        self._output_name = out.name

        self.metadata = _read_metadata(self._session, model, names, self.input_hw)
        self.names: tuple[str, ...] = self.metadata.names
        self.stride = max(self.metadata.strides)
        self.imgsz, self.letterbox_hw = self._input_size(imgsz)
        width = out.shape[-1]
        if not isinstance(width, int):
            # The graph leaves the row width symbolic: learn it from one tiny run (a few ms), so
            # a wrong names file fails here rather than on the first frame.
            hw = self.input_hw or (self.stride, self.stride)
            width = self.infer(np.zeros((1, 3, *hw), np.float32)).shape[-1]
        self._check_width(width)
        self.conf, self.iou, self.max_det, self.tta = conf, iou, max_det, tta
        self.class_ids = None if classes is None else self._class_ids(classes)

    def _input_size(
        self, imgsz: int | tuple[int, int] | None
    ) -> tuple[int, tuple[int, int] | None]:
        """(long side, fixed (H, W) or None) the frames are letterboxed to."""
        fixed = None if imgsz is None or isinstance(imgsz, int) else (int(imgsz[0]), int(imgsz[1]))
        if self.input_hw:
            fits = fixed == self.input_hw if fixed else imgsz in (None, max(self.input_hw))
            if not fits:
                raise MonodistError(
                    f"model has a fixed {self.input_hw[1]}x{self.input_hw[0]} input; "
                    f"imgsz {imgsz} cannot be used",
                    path=self.model_path,
                )
            return max(self.input_hw), self.input_hw
        if fixed is not None:
            if min(fixed) <= 0 or fixed[0] % self.stride or fixed[1] % self.stride:
                raise MonodistError(
                    f"input size {fixed[1]}x{fixed[0]} must be positive multiples of the "
                    f"stride {self.stride}",
                    path=self.model_path,
                )
            return max(fixed), fixed
        if imgsz is not None and imgsz <= 0:
            raise MonodistError(f"imgsz must be positive, got {imgsz}", path=self.model_path)
        return imgsz or self.metadata.imgsz, None

    def _check_width(self, width: Any) -> None:
        """The output's row width must be 5 + number of names (a dynamic width passes)."""
        if isinstance(width, int) and width != 5 + len(self.names):
            raise MonodistError(
                f"output rows have {width} values, but {len(self.names)} class names need "
                f"{5 + len(self.names)} (5 + classes); wrong names file?",
                path=self.model_path,
            )

    def _class_ids(self, classes: Sequence[str]) -> np.ndarray:
        """Indices of the class names to keep (case-insensitive)."""
        lookup = {name.lower(): i for i, name in enumerate(self.names)}
        unknown = [c for c in classes if c.lower() not in lookup]
        if unknown:
            raise MonodistError(
                f"unknown class {', '.join(map(repr, unknown))}; the model's classes: "
                f"{', '.join(self.names)}",
                path=self.model_path,
            )
        return np.array(sorted({lookup[c.lower()] for c in classes}), np.int64)

    def fitted_size(self, frame_hw: tuple[int, int]) -> tuple[int, int]:
        """(width, height) a frame of `frame_hw` is resized to before it is padded for the model:
        a frame handed over at that size skips the resize (see `monodist.preprocess`)."""
        return fitted_size(frame_hw, self.letterbox_hw or self.imgsz, self.stride)

    def infer(self, tensor: np.ndarray) -> np.ndarray:
        """The raw session run: (1, 3, H, W) float32 -> (1, N, 5 + nc) rows."""
        if tensor.dtype != self._input_dtype:
            tensor = tensor.astype(self._input_dtype)
        return self._session.run([self._output_name], {self._input_name: tensor})[0]

    def __call__(self, frame_bgr: np.ndarray) -> Detections:
        """One (H, W, 3) uint8 BGR frame -> its boxes in frame pixels, clipped to the frame."""
        return self.detect_tensor(*self.preprocess(frame_bgr))

    def detect_at(self, frame_bgr: np.ndarray, ious: Sequence[float]) -> list[Detections]:
        """The frame's boxes after NMS at each IoU of `ious`, from one model run.

        `monodist eval` ranks every box at NMS 0.6 for AP and scores distances and tracks on the
        boxes `detect` would give (NMS 0.45): a looser NMS keeps near-duplicate boxes that start
        tracks of their own, so tracks scored on AP's boxes are not the tracks users get.
        """
        return self._detect_tensor_at(*self.preprocess(frame_bgr), ious)

    def preprocess(self, frame_bgr: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """The frame letterboxed into this model's input tensor, and how (no model run: the
        detect loop does this in its reader thread, for the next frame, while the model runs)."""
        return letterbox(frame_bgr, self.letterbox_hw or self.imgsz, self.stride)

    def detect_tensor(self, tensor: np.ndarray, box: Letterbox) -> Detections:
        """The boxes of a `preprocess`ed frame, in frame pixels, clipped to the frame."""
        return self._detect_tensor_at(tensor, box, (self.iou,))[0]

    def _detect_tensor_at(
        self, tensor: np.ndarray, box: Letterbox, ious: Sequence[float]
    ) -> list[Detections]:
        plain = self._candidates(tensor)  # network pixels
        # the padding is centred, so the mirrored tensor is the mirrored frame's letterbox (to a
        # pixel); its boxes are flipped back in the same tensor's pixels, exactly
        mirrored = self._candidates(np.ascontiguousarray(tensor[..., ::-1])) if self.tta else None
        return [self._finish(plain, mirrored, box, iou) for iou in ious]

    def _finish(
        self, plain: Boxes, mirrored: Boxes | None, box: Letterbox, iou: float
    ) -> Detections:
        """NMS at `iou` (and the flip fusion), in frame pixels, clipped to the frame."""
        xyxy, score, class_id = self._nms(plain, iou)
        if mirrored is not None:
            fused = flip_fused(
                (xyxy, score, class_id), self._nms(mirrored, iou), box.input_hw[1], self.max_det
            )
            sure = fused[1] >= self.conf  # a box of one pass only has half its score
            xyxy, score, class_id = (a[sure] for a in fused)
        boxes = box.to_frame(xyxy)
        # Boxes that lay wholly in the padding collapse to zero size when clipped: drop them.
        real = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        dets = Detections(boxes[real], score[real], class_id[real], self.names)
        if self._box_noise is None:
            return dets
        # how much the box's own error adds to its depth's, from its height in network pixels
        noise = self._box_noise.log_std(dets.height * box.scale)
        return dets.with_data(box_log_std=noise.astype(np.float32))

    def _candidates(self, tensor: np.ndarray) -> Boxes:
        """One model run on a letterboxed (1, 3, H, W) tensor: its boxes above conf, before NMS."""
        rows = self.infer(tensor)[0]  # (N, 5 + nc)
        self._check_width(rows.shape[-1])
        rows = rows.astype(np.float32, copy=False)  # fp16 models
        xyxy, score, class_id = decode(rows, self.conf, len(self.names))
        if self.class_ids is not None:
            wanted = np.isin(class_id, self.class_ids)
            xyxy, score, class_id = xyxy[wanted], score[wanted], class_id[wanted]
        if len(score) > MAX_NMS:
            best = np.argpartition(-score, MAX_NMS)[:MAX_NMS]
            xyxy, score, class_id = xyxy[best], score[best], class_id[best]
        return xyxy, score, class_id

    def _nms(self, boxes: Boxes, iou: float) -> Boxes:
        """The boxes NMS at `iou` keeps, best first, at most max_det."""
        xyxy, score, class_id = boxes
        keep = batched_nms(xyxy, score, class_id, iou)[: self.max_det]
        return xyxy[keep], score[keep], class_id[keep]


Boxes = tuple[np.ndarray, np.ndarray, np.ndarray]  # (N, 4) xyxy, (N,) score, (N,) class id

TTA_IOU = 0.55  # boxes of the two passes closer than this are one object (WBF's usual value)


def flip_fused(plain: Boxes, mirrored: Boxes, width: int, max_det: int) -> Boxes:
    """The boxes of a frame and of its mirror image (`width` pixels wide) as one list, best
    `max_det` first.

    The mirrored pass's boxes are flipped back, then each object's two boxes are averaged,
    weighted by score (weighted boxes fusion, `monodist.wbf`); a box only one pass found keeps
    half its score. The network's errors on an image and on its mirror are partly independent,
    so their mean box is tighter: on the validation drives Car AbsRel on matches 0.107 -> 0.101
    and sequence 0002 vehicle AP50 0.539 -> 0.568 with the shipped model (models/README.md).
    """
    back = mirrored[0].copy()
    back[:, [0, 2]] = width - mirrored[0][:, [2, 0]]
    fused = weighted_boxes_fusion(
        [plain[0], back], [plain[1], mirrored[1]], [plain[2], mirrored[2]], iou_thr=TTA_IOU
    )
    n = min(len(fused), max_det)
    return fused.xyxy[:n].astype(np.float32), fused.score[:n], fused.label[:n]


def _protobuf_fields(data: memoryview) -> dict[int, list[int | memoryview]]:
    """Top-level fields of a protobuf message: field number -> values (varints or bytes).

    Just enough protobuf to read ModelProto's opset_import and metadata_props without the onnx
    package, which is not a runtime dependency. A memoryview, so skipping the graph (megabytes)
    copies nothing.
    """
    fields: dict[int, list[int | memoryview]] = {}
    pos, end = 0, len(data)

    def varint() -> int:
        nonlocal pos
        value = shift = 0
        while True:
            byte = data[pos]
            pos += 1
            value |= (byte & 0x7F) << shift
            if byte < 0x80:
                return value
            shift += 7

    while pos < end:
        key = varint()
        number, wire = key >> 3, key & 7
        if wire == 0:
            value: int | memoryview = varint()
        elif wire == 1:
            value, pos = data[pos : pos + 8], pos + 8
        elif wire == 2:
            size = varint()
            value, pos = data[pos : pos + size], pos + size
        elif wire == 5:
            value, pos = data[pos : pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        fields.setdefault(number, []).append(value)
    return fields


def _opsets(model: Path) -> str:
    """The model's opset imports, e.g. 'ai.onnx 17' (ModelProto field 8)."""
    try:
        opsets = []
        for raw in _protobuf_fields(memoryview(model.read_bytes())).get(8, []):
            entry = _protobuf_fields(raw) if isinstance(raw, memoryview) else {}
            domain = entry.get(1, [memoryview(b"")])[0]
            domain = bytes(domain).decode() if isinstance(domain, memoryview) else str(domain)
            opsets.append(f"{domain or 'ai.onnx'} {entry.get(2, ['?'])[0]}")
        return ", ".join(opsets) or "unknown"
    except (ValueError, IndexError, UnicodeDecodeError):
        return "unknown"


def _metadata_props(model: Path) -> dict[str, str]:
    """The model's metadata_props (ModelProto field 14: key 1, value 2)."""

    def text(entry: dict[int, list[int | memoryview]], number: int) -> str:
        value = entry.get(number, [memoryview(b"")])[0]
        if not isinstance(value, memoryview):
            raise ValueError(f"metadata field {number} is not a string")
        return bytes(value).decode()

    props = {}
    for raw in _protobuf_fields(memoryview(model.read_bytes())).get(14, []):
        entry = _protobuf_fields(raw) if isinstance(raw, memoryview) else {}
        props[text(entry, 1)] = text(entry, 2)
    return props


def model_info(path: Path) -> dict[str, str]:
    """What `monodist info MODEL` prints: architecture, classes, input size, opset, shapes,
    every metadata entry and the file size. Works for models without monodist metadata too."""
    path = Path(path)
    session = _open_session(path)
    inp = session.get_inputs()[0]
    outs = session.get_outputs()
    meta = session.get_modelmeta()
    props = dict(meta.custom_metadata_map)
    static_hw = _static_hw(inp.shape) if len(inp.shape) == 4 else None
    info = {
        "file": str(path),
        "file size": f"{path.stat().st_size:,} bytes ({path.stat().st_size / 1e6:.1f} MB)",
        "producer": meta.producer_name or "unknown",
        "opset": _opsets(path),
        "input": f"{inp.name} {inp.type} {inp.shape}",
        "outputs": "; ".join(f"{o.name} {o.type} {o.shape}" for o in outs),
    }
    try:
        parsed = _read_metadata(session, path, None, static_hw)
    except MonodistError as exc:
        info["metadata"] = f"none usable ({exc.message})"
    else:
        info["architecture"] = parsed.arch
        info["classes"] = f"{len(parsed.names)}: {', '.join(parsed.names)}"
        info["input size"] = (
            f"fixed {static_hw[1]}x{static_hw[0]}"
            if static_hw
            else f"dynamic, default long side {parsed.imgsz}"
        )
        info["strides"] = ", ".join(map(str, parsed.strides))
    for key, value in sorted(props.items()):
        try:
            shown = json.loads(value)
        except ValueError:
            shown = value
        info[f"metadata.{key}"] = shown if isinstance(shown, str) else json.dumps(shown)
    return info
