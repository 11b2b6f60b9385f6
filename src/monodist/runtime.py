"""onnxruntime access, offline.

onnxruntime sends telemetry unless ORT_DISABLE_TELEMETRY=1 is in the environment *before* it is
imported (`disable_telemetry_events()` does not stop the DNS look-ups), so every import of
onnxruntime in monodist goes through `import_onnxruntime()`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from types import ModuleType
from typing import Any

from monodist.errors import MonodistError


def import_onnxruntime() -> ModuleType:
    """Import onnxruntime with telemetry disabled."""
    os.environ["ORT_DISABLE_TELEMETRY"] = "1"
    import onnxruntime

    return onnxruntime


def session_options(ort: ModuleType, threads: int | None = None) -> Any:
    """The SessionOptions of every monodist session: `threads` intra-op threads (None:
    onnxruntime's choice, one per core), one inter-op thread, no spinning, errors only.

    Worker threads that spin after each run take the core the frame reader (monodist.io.
    prefetch) needs: off, detect read a PNG sequence 1.11x faster on 2 cores, the bare model no
    slower (docs/performance.md).
    """
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads is not None:
        if threads < 1:
            raise MonodistError(f"threads must be at least 1, got {threads}")
        options.intra_op_num_threads = threads
    options.log_severity_level = 3  # errors only; what matters is raised by the caller
    return options


def probe_session(model: Any, tensors: Iterable[str]) -> Any:
    """A CPU session of `model` (an `onnx.ModelProto`, left unchanged) that also returns the
    float tensors `tensors` from inside the graph, for calibrating on their values.

    Graph optimisation is off, so that every named tensor still exists as the graph has it.
    """
    import onnx

    ort = import_onnxruntime()
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    present = {o.name for o in probe.graph.output}
    for name in dict.fromkeys(tensors):
        if name not in present:
            value = onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None)
            probe.graph.output.append(value)
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    return ort.InferenceSession(
        probe.SerializeToString(), options, providers=["CPUExecutionProvider"]
    )
