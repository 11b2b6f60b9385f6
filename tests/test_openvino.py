"""The OpenVINO execution provider: device choice (cpu / openvino / auto), a missing or broken
plugin, its settings, the fp32 model under it, and detect's boxes under the real plugin (where
the extra is installed, as CI installs it) against the CPU provider's."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from monodist import openvino
from monodist.ap import box_iou
from monodist.cli import app
from monodist.cli.common import model_path, resolve_device
from monodist.cli.options import Device, Precision
from monodist.errors import MonodistError
from monodist.runtime import import_onnxruntime

KITTI = Path(__file__).parent / "data" / "kitti"


def fake_cpu(capabilities: str) -> openvino.OpenVinoCpu:
    return openvino.OpenVinoCpu(("device",), "Test CPU", frozenset(capabilities.split()))


def broken(installed: bool):
    def load(ort):
        raise openvino.OpenVinoUnavailable("the OpenVINO plugin cannot load: test", installed)

    return load


def test_openvino_without_the_plugin_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "onnxruntime_ep_openvino", None)  # import fails
    ort = import_onnxruntime()  # nor is it built in (as in onnxruntime-openvino)
    monkeypatch.setattr(ort, "get_available_providers", lambda: [openvino.CPU_EP])
    openvino.load.cache_clear()
    try:
        with pytest.raises(MonodistError, match=r"pip install 'monodist\[openvino\]'") as err:
            openvino.for_device(ort, "openvino")
        assert err.value.exit_code == 2
        assert openvino.for_device(ort, "auto") is None  # silently the CPU
    finally:
        openvino.load.cache_clear()


def test_a_broken_plugin(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(openvino, "load", broken(installed=True))
    with pytest.raises(MonodistError, match="cannot load: test"):
        openvino.for_device(import_onnxruntime(), "openvino")
    openvino._notice_once.cache_clear()
    with caplog.at_level(logging.WARNING):
        assert openvino.for_device(import_onnxruntime(), "auto") is None
        assert openvino.for_device(import_onnxruntime(), "auto") is None  # asked again
    assert caplog.text.count("cannot load: test; --device auto uses the CPU provider") == 1


def test_a_cpu_the_plugin_does_not_serve_is_named() -> None:
    def cpu_of(vendor: str) -> list[SimpleNamespace]:  # onnxruntime's devices on that CPU
        return [
            SimpleNamespace(device=SimpleNamespace(type="OrtHardwareDeviceType.CPU", vendor=vendor))
        ]

    reason = openvino._no_device_reason(cpu_of("AMD"))
    assert reason.startswith("the OpenVINO plugin lists no device for this AMD CPU (it skips")
    assert "onnxruntime-openvino in place of onnxruntime" in reason  # what does run there
    assert openvino._no_device_reason(cpu_of("Intel")) == "the OpenVINO plugin found no CPU device"


def test_auto_takes_openvino_only_where_it_runs_bf16(monkeypatch: pytest.MonkeyPatch) -> None:
    ort = import_onnxruntime()
    monkeypatch.setattr(openvino, "load", lambda ort: fake_cpu("WINOGRAD FP32 INT8 EXPORT_IMPORT"))
    assert openvino.for_device(ort, "auto") is None
    assert openvino.for_device(ort, "openvino").precision == "fp32"  # asked for: given
    monkeypatch.setattr(openvino, "load", lambda ort: fake_cpu("FP32 BF16 INT8"))
    found = openvino.for_device(ort, "auto")
    assert found is not None and found.label() == "OpenVINO bf16"
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        assert resolve_device(Device.auto) == "openvino"
    # on OpenVINO, auto precision takes the fp32 model (it runs bf16 there, faster than int8)
    path, chosen = model_path(None, Precision.auto, "openvino")
    assert path.name == "default.onnx" and chosen == "fp32 (OpenVINO)"


def test_settings_go_through_the_load_config(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("MONODIST_CACHE", str(tmp_path))
    calls = []

    class Options:
        def add_provider_for_devices(self, devices, options) -> None:
            calls.append((devices, options))

    assert fake_cpu("FP32 BF16").configure(Options(), threads=2) == []  # the plugin: in options
    ((devices, options),) = calls
    assert devices == ["device"]
    config = json.loads(options["load_config"])["CPU"]
    assert config == {
        "INFERENCE_PRECISION_HINT": "bf16",
        "INFERENCE_NUM_THREADS": "2",
        "CACHE_DIR": str(tmp_path / "openvino"),
    }
    fake_cpu("FP32").configure(Options(), threads=None, streams=2)
    config = json.loads(calls[1][1]["load_config"])["CPU"]
    assert config["INFERENCE_PRECISION_HINT"] == "f32" and config["NUM_STREAMS"] == "2"
    assert "INFERENCE_NUM_THREADS" not in config  # OpenVINO's choice: every core


def test_the_provider_built_into_onnxruntime_openvino(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Intel's onnxruntime-openvino build has the provider inside (no plugin, no device list):
    found by name, bf16 from the CPU's flags, settings in the provider's own options."""
    from monodist.cpu import CpuFeatures

    monkeypatch.setenv("MONODIST_CACHE", str(tmp_path))

    class BuiltIn:  # the onnxruntime module of that build, as far as load() asks
        @staticmethod
        def get_available_providers() -> list[str]:
            return [openvino.EP_NAME, openvino.CPU_EP]

    ort = BuiltIn()
    for flags, precision in (("avx2 avx512f avx512_bf16", "bf16"), ("avx2 avx512f", "fp32")):
        cpu = CpuFeatures("AMD EPYC 9R14", frozenset(flags.split()))
        monkeypatch.setattr(openvino, "cpu_features", lambda cpu=cpu: cpu)
        openvino.load.cache_clear()
        try:
            found = openvino.load(ort)
        finally:
            openvino.load.cache_clear()
        assert found.devices == () and found.name == "AMD EPYC 9R14"
        assert found.precision == precision
        assert (openvino.for_device(ort, "auto") is None) == (precision == "fp32")
    providers = found.configure(object(), threads=2, streams=2)  # options untouched
    (name, options), cpu_fallback = providers
    assert (name, options["device_type"], cpu_fallback) == (
        openvino.EP_NAME, "CPU", openvino.CPU_EP,
    )  # fmt: skip
    config = json.loads(options["load_config"])["CPU"]
    assert config["NUM_STREAMS"] == "2" and config["INFERENCE_NUM_THREADS"] == "2"


def detect_rows(tmp_path: Path, device: str) -> tuple[list[dict[str, str]], str]:
    import csv

    out = tmp_path / device
    result = CliRunner().invoke(
        app, ["detect", str(KITTI / "image_2"), "--calib", str(KITTI / "calib"), "--out",
              str(out), "--no-frames", "--device", device],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    with (out / "detections.csv").open(newline="") as f:
        return list(csv.DictReader(f)), result.output


def test_detect_on_the_openvino_plugin_finds_the_cpu_providers_boxes(
    tmp_path: Path, openvino_unavailable: Exception | None
) -> None:
    if openvino_unavailable is not None:  # e.g. an AMD CPU: one line saying so, exit 2
        result = CliRunner().invoke(
            app, ["detect", str(KITTI / "image_2"), "--calib", str(KITTI / "calib"), "--out",
                  str(tmp_path / "out"), "--device", "openvino"],
        )  # fmt: skip
        assert result.exit_code == 2
        (line,) = result.output.strip().splitlines()
        assert line.endswith(f"--device openvino: {openvino_unavailable}")
        return
    cpu, _ = detect_rows(tmp_path, "cpu")
    ov, output = detect_rows(tmp_path, "openvino")
    assert "OpenVINO" in output  # the summary names what ran the model
    box = lambda rows: np.array([[float(r[k]) for k in ("x1", "y1", "x2", "y2")] for r in rows])  # noqa: E731
    sure = [r for r in cpu if float(r["score"]) >= 0.4]
    assert sure
    # every confident CPU box has its OpenVINO twin (bf16 on some CPUs: not bit-identical)
    iou = box_iou(box(sure), box(ov))
    assert (iou.max(axis=1) > 0.9).all()
    twins = iou.argmax(axis=1)
    for r, j in zip(sure, twins, strict=True):
        assert abs(float(ov[j]["score"]) - float(r["score"])) < 0.03
        assert float(ov[j]["distance_m"]) == pytest.approx(float(r["distance_m"]), rel=0.02)
