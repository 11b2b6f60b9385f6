"""Bias correction for int8 weights: the rounding error of a conv's weights, averaged over the
data, is a constant shift of its output, which the float bias can take back.

With per-channel symmetric weights w_q = round(w / s) * s, a conv computes
y_q = (w_q * x) + b = y + (w_q - w) * x, so its mean output per channel moves by
(w_q - w) . E[x], E[x] the mean of each input channel over calibration frames. Subtracting that
from the bias before quantising removes the shift (Nagel et al., "Data-Free Quantization
Through Weight Equalization and Bias Correction", ICCV 2019, the empirical variant). It matters
most with 7-bit weights (`reduce_range`, kept so CPUs without VNNI do not saturate), whose
rounding error is twice that of 8-bit ones: on the shipped detector it took the int8 copy's
loss on the validation drives (worst of object frames and sequence 0002) from 0.018 AP50 /
0.015 AP70 to 0.005 / 0.006 (models/README.md). The weights themselves are untouched, so
onnxruntime quantises them exactly as emulated here.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np


def quantised_weights(w: np.ndarray, reduce_range: bool) -> np.ndarray:
    """The weights as onnxruntime's per-channel symmetric int8 quantiser rounds them
    (dequantised): scale = max |w| of each output channel / qmax, with qmax 64 for the 7-bit
    range (`reduce_range`, integers -64..64) and 127 otherwise."""
    qmax = 64.0 if reduce_range else 127.0
    w = np.asarray(w, np.float64)
    absmax = np.abs(w).reshape(len(w), -1).max(axis=1)
    scale = np.where(absmax > 0, absmax / qmax, 1.0).reshape(-1, *([1] * (w.ndim - 1)))
    return np.clip(np.round(w / scale), -qmax, qmax) * scale


def correct_biases(
    model: Any, inputs: Iterable[np.ndarray], *, reduce_range: bool, skip: Sequence[str] = ()
) -> int:
    """Fold each quantised conv's mean weight-rounding shift into its bias, in place.

    model: an onnx ModelProto with input `images` (the pre-processed float graph that will be
    quantised). inputs: calibration tensors (1, 3, H, W); shapes may differ. skip: names of the
    nodes that stay float. Convs without a bias or with groups are left alone. Returns how many
    biases were corrected.
    """
    from onnx import numpy_helper

    from monodist.runtime import probe_session

    weights = {t.name: t for t in model.graph.initializer}
    skipped = set(skip)
    convs = [
        node
        for node in model.graph.node
        if node.op_type == "Conv"
        and node.name not in skipped
        and len(node.input) == 3
        and node.input[1] in weights
        and node.input[2] in weights
        and all(a.i == 1 for a in node.attribute if a.name == "group")
    ]
    if not convs:
        return 0

    # the float model with every conv input as an extra output, each once, in order
    wanted = list(dict.fromkeys(node.input[0] for node in convs))
    session = probe_session(model, wanted)
    sums: dict[str, np.ndarray] = {}
    count = 0
    for x in inputs:
        for name, value in zip(wanted, session.run(wanted, {"images": x}), strict=True):
            # per-channel mean over the frame: (C,)
            sums[name] = sums.get(name, 0.0) + value.mean(axis=(0, 2, 3), dtype=np.float64)
        count += 1
    if count == 0:
        return 0

    for node in convs:
        w = numpy_helper.to_array(weights[node.input[1]])
        b = numpy_helper.to_array(weights[node.input[2]])
        error = (quantised_weights(w, reduce_range) - w).sum(axis=(2, 3))  # (out, in)
        shift = error @ (sums[node.input[0]] / count)  # (out,)
        corrected = (b.astype(np.float64) - shift).astype(b.dtype)
        weights[node.input[2]].CopyFrom(numpy_helper.from_array(corrected, node.input[2]))
    return len(convs)
