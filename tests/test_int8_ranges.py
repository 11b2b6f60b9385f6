"""int8 activation ranges by least squared error, measured after the LeakyReLU they feed."""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper

from monodist.train.int8_ranges import (
    FRACTIONS,
    _leaky,
    _uint8_rounded,
    leaky_slopes,
    mse_range,
    quantised_activations,
)


def _error(values: np.ndarray, lo: float, hi: float, slope: float | None = None) -> float:
    rounded = _uint8_rounded(values, lo, hi)
    if slope is None:
        return float(np.mean((rounded - values) ** 2))
    return float(np.mean((_leaky(rounded, slope) - _leaky(values, slope)) ** 2))


def test_uint8_rounding_keeps_zero_and_clips_at_the_range() -> None:
    x = np.array([-1.0, 0.0, 0.5, 2.0, 9.0], np.float32)
    y = _uint8_rounded(x, -1.0, 3.0)
    step = 4.0 / 255
    assert y[1] == 0.0  # zero (padding, the LeakyReLU's knee) stays exact
    assert np.all(np.abs(y[:4] - x[:4]) <= 0.5 * step + 1e-6)
    assert abs(y[4] - 3.0) <= step  # clipped at the top of the range


def test_before_a_leaky_relu_the_negative_side_is_cut_harder() -> None:
    # batch-normalised pre-activations are symmetric; after LeakyReLU(0.1) their negative half
    # is ten times smaller, so the range that serves the activation's output is lopsided
    values = np.random.default_rng(1).normal(0.0, 1.0, 50_000).astype(np.float32)
    lo, hi = mse_range(values, slope=0.1)
    plain_lo, plain_hi = mse_range(values)
    assert -lo < 0.8 * hi
    assert abs(plain_lo + plain_hi) < 0.2 * plain_hi  # without the activation: symmetric
    assert _error(values, lo, hi, 0.1) < _error(values, plain_lo, plain_hi, 0.1)


def test_the_histogram_picks_a_range_as_good_as_every_value_would() -> None:
    # a heavy-tailed pre-activation: the histogram's centres stand in for the values
    rng = np.random.default_rng(2)
    values = np.concatenate([rng.normal(0, 1, 40_000), rng.standard_t(2, 2_000) * 3])
    values = values.astype(np.float32)
    lo0, hi0 = float(values.min()), float(values.max())
    for slope in (None, 0.1):
        exact = min(_error(values, lo0 * a, hi0 * b, slope) for a in FRACTIONS for b in FRACTIONS)
        assert _error(values, *mse_range(values, slope), slope) <= 1.001 * exact
    assert mse_range(np.zeros(100, np.float32)) == (0.0, 0.0)  # a dead channel's tensor


def _float_graph() -> onnx.ModelProto:
    """x -> Conv -> c -> LeakyRelu(0.1) -> a, and x -> Conv -> d -> LeakyRelu(0.2) and Relu."""
    w = helper.make_tensor("w", TensorProto.FLOAT, [1, 1, 1, 1], [1.0])
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["c"]),
        helper.make_node("LeakyRelu", ["c"], ["a"], alpha=0.1),
        helper.make_node("Conv", ["x", "w"], ["d"]),
        helper.make_node("LeakyRelu", ["d"], ["e"], alpha=0.2),
        helper.make_node("Relu", ["d"], ["r"]),
    ]
    io = [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in "xaer"]
    return helper.make_model(helper.make_graph(nodes, "g", io[:1], io[1:], initializer=[w]))


def test_leaky_slopes_only_where_every_consumer_is_a_leaky_relu() -> None:
    slopes = leaky_slopes(_float_graph(), ["c", "d", "a"])
    assert slopes == {"c": np.float32(0.1)}


def test_quantised_activations_are_the_q_inputs_but_the_weights() -> None:
    w = helper.make_tensor("w", TensorProto.FLOAT, [1, 1, 1, 1], [1.0])
    s = helper.make_tensor("s", TensorProto.FLOAT, [], [0.1])
    z = helper.make_tensor("z", TensorProto.UINT8, [], [0])
    nodes = [
        helper.make_node("QuantizeLinear", ["x", "s", "z"], ["x8"]),
        helper.make_node("DequantizeLinear", ["x8", "s", "z"], ["xq"]),
        helper.make_node("QuantizeLinear", ["w", "s", "z"], ["w8"]),
        helper.make_node("DequantizeLinear", ["w8", "s", "z"], ["wq"]),
        helper.make_node("Conv", ["xq", "wq"], ["y"]),
    ]
    io = [helper.make_tensor_value_info(n, TensorProto.FLOAT, None) for n in "xy"]
    graph = helper.make_graph(nodes, "g", io[:1], io[1:], initializer=[w, s, z])
    assert quantised_activations(helper.make_model(graph)) == ["x"]
