"""Turn an exported monodist ONNX detector back into a training checkpoint for `--init`.

The export folds each batch norm into its convolution, so the fused weights go into the conv and
the batch norm is set to the identity (weight 1, bias = the fused bias, mean 0, var 1 - eps):
the unfused network computes exactly what the ONNX graph does. Used once, to start the default
detector's training from the previous shipped model instead of random weights.

Usage: python benchmarks/onnx_to_init.py models/default.onnx /work/cache/default_init.pt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import onnx
import torch
from onnx import numpy_helper

from monodist.train.checkpoint import save_checkpoint
from monodist.train.model import ModelConfig, build_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("onnx", type=Path)
    parser.add_argument("out", type=Path)
    args = parser.parse_args()
    graph = onnx.load(str(args.onnx))
    meta = {p.key: json.loads(p.value) for p in graph.metadata_props}
    weights = {
        i.name.removeprefix("model."): torch.from_numpy(numpy_helper.to_array(i).copy())
        for i in graph.graph.initializer
    }
    model = build_model(ModelConfig(meta["arch"], len(meta["names"])))
    state = model.state_dict()
    filled = 0
    for name, module in model.named_modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            conv = name.removesuffix("bn") + "conv"
            state[f"{conv}.weight"] = weights[f"{conv}.weight"]
            state[f"{name}.weight"] = torch.ones_like(state[f"{name}.weight"])
            state[f"{name}.bias"] = weights[f"{conv}.bias"]
            state[f"{name}.running_mean"] = torch.zeros_like(state[f"{name}.running_mean"])
            state[f"{name}.running_var"] = torch.full_like(
                state[f"{name}.running_var"], 1 - module.eps
            )
            filled += 2
    for name in state:
        if name in weights and state[name].shape == weights[name].shape:
            state[name] = weights[name]
            filled += 1
    model.load_state_dict(state)
    save_checkpoint(args.out, {"state_dict": model.state_dict(), "names": meta["names"]})
    print(f"{args.out}: {filled} tensors from {args.onnx}")


if __name__ == "__main__":
    main()
