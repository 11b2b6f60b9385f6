"""Activation ranges for the int8 copy that minimise the rounding error, not the clipping.

onnxruntime's calibrators pick each tensor's range from its histogram alone (min-max, a
percentile, or the KL divergence). A range is a trade: a wider one clips less but rounds
everything more coarsely. Here each range is the one with the least mean squared error over
the calibration frames' values, and where a tensor feeds only LeakyReLUs, the error is measured
after the activation: YOLOv7-tiny quantises every convolution's output before its LeakyReLU,
whose negative side the activation then shrinks tenfold, so negative values may round (and clip)
ten times coarser than positive ones for the same error. A percentile range is symmetric there
(the batch-normalised pre-activations are) and spends half its 256 steps on that side.

The ranges are handed to `quantize_static` as tensor overrides; measured on the shipped
detector in models/README.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

# candidate range ends, as fractions of the sampled extremes
FRACTIONS = np.linspace(0.3, 1.0, 15)
SAMPLES_PER_FRAME = 4000
HISTOGRAM_BINS = 4096  # over the sampled extremes: ~5 bins to the finest candidate step


def quantised_activations(model: Any) -> list[str]:
    """Names of the float tensors a QDQ model quantises (QuantizeLinear inputs, no weights)."""
    constants = {t.name for t in model.graph.initializer}
    return sorted(
        {n.input[0] for n in model.graph.node if n.op_type == "QuantizeLinear"} - constants
    )


def leaky_slopes(model: Any, names: Sequence[str]) -> dict[str, float]:
    """Tensor -> LeakyReLU slope, for the tensors whose every consumer is that LeakyReLU."""
    consumers: dict[str, list[Any]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    slopes = {}
    for name in names:
        nodes = consumers.get(name, [])
        if nodes and all(n.op_type == "LeakyRelu" for n in nodes):
            alphas = {next((a.f for a in n.attribute if a.name == "alpha"), 0.01) for n in nodes}
            if len(alphas) == 1:
                slopes[name] = alphas.pop()
    return slopes


def _uint8_rounded(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """x through uint8 quantisation of [lo, hi] as onnxruntime sets it (0 kept exact)."""
    lo, hi = min(lo, 0.0), max(hi, 0.0)
    scale = (hi - lo) / 255.0 if hi > lo else 1.0
    zero = np.clip(np.round(-lo / scale), 0, 255)
    return (np.clip(np.round(x / scale) + zero, 0, 255) - zero) * scale


def _leaky(x: np.ndarray, slope: float) -> np.ndarray:
    return np.where(x >= 0, x, slope * x)


def mse_range(values: np.ndarray, slope: float | None = None) -> tuple[float, float]:
    """The (lo, hi) among fractions of the extremes with the least squared rounding error.

    With `slope`, the error is that of LeakyReLU(rounded) against LeakyReLU(value). The error
    is summed over a fine histogram of the values (HISTOGRAM_BINS, each bin at its centre)
    rather than over every value: 225 candidate ranges times ~10^6 samples took a second a
    tensor; the histogram takes milliseconds and picked the same range, or one within 0.05 %
    of its error, on the shipped detector's tensors.
    """
    values = np.asarray(values, np.float32).ravel()
    lo0, hi0 = min(float(values.min()), 0.0), max(float(values.max()), 0.0)
    if hi0 <= lo0:
        return lo0, hi0
    counts, edges = np.histogram(values, bins=HISTOGRAM_BINS, range=(lo0, hi0))
    used = counts > 0
    centres = ((edges[:-1] + edges[1:]) * 0.5)[used]
    weight = counts[used].astype(np.float64)
    target = centres if slope is None else _leaky(centres, slope)
    best, best_error = (lo0, hi0), np.inf
    for a in FRACTIONS:
        for b in FRACTIONS:
            rounded = _uint8_rounded(centres, lo0 * a, hi0 * b)
            if slope is not None:
                rounded = _leaky(rounded, slope)
            error = float(np.dot(weight, (rounded - target) ** 2))
            if error < best_error:
                best, best_error = (lo0 * a, hi0 * b), error
    return best


def mse_ranges(
    fp32: Any, names: Sequence[str], inputs: Sequence[np.ndarray], seed: int = 0
) -> dict[str, tuple[float, float]]:
    """(lo, hi) of each tensor in `names` of the float model `fp32` (an `onnx.ModelProto`).

    The values are a random sample of each tensor on every calibration input, with its
    extremes (they set the candidate ranges).
    """
    from monodist.runtime import probe_session

    session = probe_session(fp32, names)
    rng = np.random.default_rng(seed)
    samples: dict[str, list[np.ndarray]] = {name: [] for name in names}
    for x in inputs:
        for name, value in zip(names, session.run(list(names), {"images": x}), strict=True):
            flat = value.ravel()
            picked = flat[rng.integers(0, flat.size, min(SAMPLES_PER_FRAME, flat.size))]
            samples[name].append(np.concatenate([picked, [flat.min(), flat.max()]]))
    slopes = leaky_slopes(fp32, names)
    return {name: mse_range(np.concatenate(samples[name]), slopes.get(name)) for name in names}
