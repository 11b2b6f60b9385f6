"""The contract between `monodist export` (torch side) and the ONNX detector (runtime side).

An exported monodist model has one input `images`, float32 (B, 3, H, W), RGB scaled to 0..1,
H and W multiples of the largest stride; and one output `output`, float32 (B, N, 5 + nc), each
row (cx, cy, w, h in input pixels, objectness, nc class scores), sigmoids already applied. NMS is
not in the graph. The ONNX `metadata_props` carry the keys below, values as JSON text.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

FORMAT = "monodist-yolo/1"


@dataclass(frozen=True)
class ModelMetadata:
    """What the runtime needs to know about an exported model, read from its metadata."""

    names: tuple[str, ...]
    strides: tuple[int, ...] = (8, 16, 32)
    imgsz: int = 640  # default long side of the letterboxed input
    arch: str = "unknown"
    normalization: str = "rgb/255"  # RGB channel order, pixel values divided by 255
    training_data: str = ""
    monodist_version: str = ""
    format: str = FORMAT
    # int8 copies only: (AP50, AP70) that fp32 scores above this model on the validation frames
    # it was shipped with, and where a labelled sequence was among them, the Car IDF1 its
    # tracks lose as a third value; None where nobody measured it. `--precision auto` reads it.
    int8_loss: tuple[float, ...] | None = None

    def to_props(self) -> dict[str, str]:
        """Metadata as ONNX `metadata_props` strings (JSON encoded)."""
        return {key: json.dumps(value) for key, value in asdict(self).items()}

    @classmethod
    def from_props(cls, props: dict[str, str]) -> ModelMetadata:
        """Parse `metadata_props`; raises KeyError / ValueError on missing or malformed keys."""
        values = {key: json.loads(props[key]) for key in cls.__dataclass_fields__ if key in props}
        if "names" not in values:
            raise KeyError("names")
        values["names"] = tuple(str(n) for n in values["names"])
        if "strides" in values:
            values["strides"] = tuple(int(s) for s in values["strides"])
        if values.get("int8_loss") is not None:
            loss = tuple(float(v) for v in values["int8_loss"])
            if len(loss) not in (2, 3):
                raise ValueError(f"int8_loss has {len(loss)} values, not 2 or 3")
            values["int8_loss"] = loss
        return cls(**values)


def write_props(path: Path, props: dict[str, str]) -> None:
    """Replace the `metadata_props` of the ONNX file at `path` with `props` (in place; graph
    and weights unchanged). Needs the `onnx` package (the train extra)."""
    import onnx

    model = onnx.load(str(path))
    del model.metadata_props[:]
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))


def read_props(path: Path) -> dict[str, str]:
    """The `metadata_props` of the ONNX file at `path` (needs `onnx`)."""
    import onnx

    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
