"""Shared fixtures. The environment is made offline first: onnxruntime and Ray never phone home."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ["ORT_DISABLE_TELEMETRY"] = "1"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"  # Ray (batch --engine ray) must not phone home either

KITTI_NAMES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """torch's OpenMP threads spin-wait; next to onnxruntime's pool or other processes on 2 cores
    that makes small convolutions 10-50x slower, so torch tests run on one thread."""
    pytest.importorskip("torch")
    with _torch_threads(1):
        yield


@pytest.fixture(scope="session")
def openvino_unavailable() -> Exception | None:
    """Why the real OpenVINO plugin cannot run here (not installed, or no device: it skips
    non-Intel CPUs), or None where it can: its tests run on it or check the error."""
    from monodist import openvino
    from monodist.runtime import import_onnxruntime

    try:
        openvino.load(import_onnxruntime())
    except openvino.OpenVinoUnavailable as exc:
        return exc
    return None


@pytest.fixture(scope="session")
def random_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A randomly initialised cbam-yolov7-tiny (5 KITTI classes) exported by `monodist export`'s
    library function: the real graph `detect` runs, with weights that find nothing meaningful."""
    torch = pytest.importorskip("torch")
    from monodist.train.export import export_onnx
    from monodist.train.model import ModelConfig, build_model

    with _torch_threads(1):  # see one_torch_thread
        torch.manual_seed(0)
        model = build_model(ModelConfig("cbam-yolov7-tiny", len(KITTI_NAMES)))
        path = tmp_path_factory.mktemp("random_model") / "cbam-yolov7-tiny-random.onnx"
        export_onnx(
            model, path, names=KITTI_NAMES, imgsz=640, training_data="random init", verify=False
        )
    return path
