"""The OpenVINO execution provider, an optional extra (`pip install 'monodist[openvino]'`).

It comes two ways, and the model goes in and out through the onnxruntime API either way, so
nothing else in monodist changes:
- Intel's `onnxruntime-ep-openvino` package (MIT) is a plugin for the plain onnxruntime: its
  library is registered once per process (`register_execution_provider_library`) and a session
  picks its CPU device with `SessionOptions.add_provider_for_devices`. Its 1.7-1.8 releases list
  no device on AMD CPUs (their device factory skips non-Intel hardware).
- Intel's `onnxruntime-openvino` package (MIT) is onnxruntime itself built with the provider
  (and OpenVINO) inside, installed in place of `onnxruntime`; a session names the provider in
  its providers list. It runs on AMD CPUs too.
Settings go through OpenVINO's `load_config` either way: threads, inference precision,
streams (frames in the model at once) and a compiled-model cache.

Why optional and why not always: on CPUs with native bf16 (AVX-512 BF16, AMX) OpenVINO runs the
fp32 model in bf16, 1.5-1.7x faster than the CPU provider's fp32 on a Zen 4 EPYC (2.7x in issue
20's probe) with validation AP within 0.005 of fp32's; without bf16 it runs fp32 at about the
CPU provider's speed (1.0-1.2x on a Skylake-class Xeon, measured), so `--device auto` takes it
only where the CPU has bf16, and the wheels (53-84 MB) are not forced on anyone.
"""

from __future__ import annotations

import functools
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from monodist.cpu import cpu_features
from monodist.errors import MonodistError

_log = logging.getLogger(__name__)

EP_NAME = "OpenVINOExecutionProvider"
CPU_EP = "CPUExecutionProvider"
INSTALL_HINT = "pip install 'monodist[openvino]'"
BUILT_IN_HINT = "onnxruntime-openvino in place of onnxruntime runs it there (README, Set-up)"


class OpenVinoUnavailable(Exception):
    """The plugin is not installed (`installed` False) or cannot load here (why in the text)."""

    def __init__(self, reason: str, installed: bool) -> None:
        super().__init__(reason)
        self.installed = installed


@dataclass(frozen=True)
class OpenVinoCpu:
    """OpenVINO's CPU device and what it can do: the plugin's OrtEpDevice handles (none where the
    provider is built into onnxruntime) and the capabilities OpenVINO reports (the plugin) or the
    CPU's flags give (built in: that build has no device query)."""

    devices: tuple[Any, ...]
    name: str
    capabilities: frozenset[str]

    @property
    def bf16(self) -> bool:
        return "BF16" in self.capabilities

    @property
    def precision(self) -> str:
        """What the fp32 model runs in: bf16 where the CPU has it (OpenVINO's default there)."""
        return "bf16" if self.bf16 else "fp32"

    def label(self) -> str:
        return f"OpenVINO {self.precision}"

    def configure(self, options: Any, threads: int | None, streams: int = 1) -> list[Any]:
        """Select this device for a session, with its threads, precision, streams and model
        cache: the session's providers list (empty for the plugin, whose device goes into
        `options`).

        `streams` > 1: that many concurrent runs of the session each get a stream of their own
        (OpenVINO's NUM_STREAMS; the threads are shared among them), as `detect` runs two frames
        at once (monodist.cpu.model_streams).
        """
        config = {"INFERENCE_PRECISION_HINT": "bf16" if self.bf16 else "f32"}
        if threads is not None:
            config["INFERENCE_NUM_THREADS"] = str(threads)
        if streams > 1:
            config["NUM_STREAMS"] = str(streams)
        cache = cache_dir()
        if cache is not None:
            config["CACHE_DIR"] = str(cache)
        load_config = json.dumps({"CPU": config})
        if not self.devices:  # built into onnxruntime: the provider's own options
            return [(EP_NAME, {"device_type": "CPU", "load_config": load_config}), CPU_EP]
        options.add_provider_for_devices(list(self.devices), {"load_config": load_config})
        return []


def cache_dir() -> Path | None:
    """Where compiled models are cached (start-up 1.5 s -> well under 1 s on a second run):
    $MONODIST_CACHE or ~/.cache/monodist, then openvino/; None if it cannot be made."""
    root = os.environ.get("MONODIST_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "monodist"
    )
    path = Path(root) / "openvino"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return path


@functools.cache
def _register(ort: ModuleType, library: str) -> None:
    """onnxruntime refuses a second registration of one name: once per process."""
    ort.register_execution_provider_library(EP_NAME, library)


def _is_cpu(ep_device: Any) -> bool:
    return str(ep_device.device.type).rsplit(".", 1)[-1] == "CPU"


def _no_device_reason(ep_devices: Sequence[Any]) -> str:
    """Why the plugin offers no CPU device. Its 1.8 factory skips hardware of non-Intel vendors:
    on an AMD CPU that onnxruntime reports as vendor 0x1022 it registers, then lists nothing
    (microsoft/onnxruntime pull request 31981 lifts that filter). Say so, not leave a guess."""
    vendors = {str(d.device.vendor) for d in ep_devices if _is_cpu(d)}
    others = sorted(v for v in vendors if v and "intel" not in v.lower())
    if others:
        return (
            f"the OpenVINO plugin lists no device for this {others[0]} CPU (it skips non-Intel); "
            + BUILT_IN_HINT
        )
    return "the OpenVINO plugin found no CPU device"


@functools.cache
def load(ort: ModuleType) -> OpenVinoCpu:
    """OpenVINO's CPU device: the provider built into this onnxruntime, else the plugin,
    registered with onnxruntime (once per process)."""
    if EP_NAME in ort.get_available_providers():  # compiled in: onnxruntime-openvino
        return _built_in()
    try:
        import onnxruntime_ep_openvino as plugin
    except ImportError:
        reason = f"the OpenVINO plugin is not installed ({INSTALL_HINT})"
        raise OpenVinoUnavailable(reason, installed=False) from None
    if not hasattr(ort, "register_execution_provider_library"):
        reason = f"onnxruntime {ort.__version__} is too old for plugin providers"
        raise OpenVinoUnavailable(reason, installed=True)
    try:
        _register(ort, plugin.get_library_path())
        every = ort.get_ep_devices()  # all providers' devices: the CPU's vendor is among them
    except Exception as exc:  # onnxruntime raises its own types, the plugin FileNotFoundError
        reason = f"the OpenVINO plugin cannot load: {exc}"
        raise OpenVinoUnavailable(reason, installed=True) from None
    cpus = [d for d in every if d.ep_name == EP_NAME and _is_cpu(d)]
    if not cpus:
        raise OpenVinoUnavailable(_no_device_reason(every), installed=True)
    meta = dict(cpus[0].ep_metadata)
    capabilities = frozenset(meta.get("OPTIMIZATION_CAPABILITIES", "").split())
    return OpenVinoCpu(tuple(cpus[:1]), meta.get("FULL_DEVICE_NAME", "CPU"), capabilities)


def _built_in() -> OpenVinoCpu:
    """The provider inside onnxruntime-openvino: OpenVINO finds bf16 where the CPU's flags say
    AVX-512 BF16 or AMX (it offers no device query through onnxruntime)."""
    cpu = cpu_features()
    capabilities = {"FP32", "INT8"} | ({"BF16"} if cpu.bf16 else set())
    return OpenVinoCpu((), cpu.model, frozenset(capabilities))


@functools.cache
def _notice_once(message: str) -> None:
    """A command asks for its device more than once (options check, then each session)."""
    _log.warning(message)


def for_device(ort: ModuleType, device: str) -> OpenVinoCpu | None:
    """The OpenVINO CPU device a session for `device` ("openvino" or "auto") should use.

    openvino: the device, or a MonodistError (exit 2) saying how to install the plugin or why
    it failed to load. auto: the device only where it runs bf16; None otherwise, with a one-line
    notice when the plugin is installed but cannot load (not installed: silently the CPU
    provider, the plain install's normal case).
    """
    try:
        found = load(ort)
    except OpenVinoUnavailable as exc:
        if device == "openvino":
            raise MonodistError(f"--device openvino: {exc}", exit_code=2) from None
        if exc.installed:
            _notice_once(f"{exc}; --device auto uses the CPU provider")
        return None
    if device == "auto" and not found.bf16:
        return None  # fp32 under OpenVINO: no faster than the CPU provider (module docstring)
    return found
