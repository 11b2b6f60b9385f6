"""Checkpoints: plain dicts of tensors and config, never pickled modules.

A checkpoint is

    {"state_dict": EMA weights (what export and evaluation use),
     "config": {"model": asdict(ModelConfig), "train": TrainConfig as plain values},
     "names": [class names], "epoch": epochs completed, "metrics": {"mAP50": ..},
     "train_state": {"model": raw weights, "optimizer": .., "ema_updates": int,
                     "scaler": .., "best_fitness": float, "rng": {"torch": .., "cuda": [..]}}}

saved with torch.save and read back with `weights_only=True`, so loading one runs no code and
survives any refactoring of the model classes.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from monodist.errors import MonodistError, first_line

REQUIRED_KEYS = ("state_dict", "config", "names", "epoch")


def save_checkpoint(path: Path, checkpoint: Mapping[str, Any]) -> None:
    """Write atomically (temp file + rename): a crash mid-save never leaves a torn last.pt."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(dict(checkpoint), tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, require_train_state: bool = False) -> dict[str, Any]:
    """A monodist checkpoint, read without unpickling code; MonodistError names the problem."""
    ckpt = read_checkpoint(path)
    missing = [key for key in REQUIRED_KEYS if key not in ckpt]
    if require_train_state and "train_state" not in ckpt:
        missing.append("train_state")
    if missing:
        raise MonodistError(
            f"not a monodist training checkpoint (missing {', '.join(missing)})", path=path
        )
    return ckpt


def load_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Weights from a monodist checkpoint (its EMA state_dict) or from a bare state dict file."""
    ckpt = read_checkpoint(path)
    state = ckpt.get("state_dict", ckpt)
    if not isinstance(state, Mapping) or not state:
        raise MonodistError("holds no state_dict", path=path)
    tensors = {k: v for k, v in state.items() if isinstance(v, torch.Tensor)}
    if not tensors:
        raise MonodistError("state_dict holds no tensors", path=path)
    return tensors


def read_checkpoint(path: Path) -> dict[str, Any]:
    """Any dict saved by torch.save, read weights-only (no code unpickled); MonodistError otherwise.
    `load_checkpoint` also checks it is a monodist training checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise MonodistError("checkpoint not found", path=path)
    with open(path, "rb") as f:
        magic = f.read(4)
    if not (magic.startswith(b"PK\x03\x04") or magic.startswith(b"\x80")):  # zip or pickle
        raise MonodistError("not a torch checkpoint (neither a zip nor a pickle file)", path=path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # unpickling errors come in many types; all mean the same here
        first = first_line(error)
        raise MonodistError(
            f"cannot read as a weights-only torch checkpoint (a pickled model, e.g. an original "
            f"YOLOv7 .pt, must be converted to a state dict first): {first[:200]}",
            path=path,
        ) from None
    if not isinstance(ckpt, dict):
        raise MonodistError(f"checkpoint is a {type(ckpt).__name__}, not a dict", path=path)
    return ckpt


def load_matching(model: nn.Module, state_dict: Mapping[str, torch.Tensor]) -> tuple[int, int]:
    """Copy every tensor whose name and shape match into the model.

    Returns (matched, total tensors of the model). This is how `--init` starts a CBAM-YOLOv7
    from YOLOv7 weights (the CBAM tensors stay random) or a 5-class model from an 80-class one
    (the head's class rows do not match and stay random).
    """
    own = model.state_dict()
    matched = {
        name: tensor
        for name, tensor in state_dict.items()
        if name in own and tuple(own[name].shape) == tuple(tensor.shape)
    }
    model.load_state_dict(matched, strict=False)
    return len(matched), len(own)


def arch_of(ckpt: Mapping[str, Any]) -> str | None:
    config = ckpt.get("config")
    model = config.get("model") if isinstance(config, Mapping) else None
    return model.get("arch") if isinstance(model, Mapping) else None
