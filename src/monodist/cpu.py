"""What the CPU can do fast, and the model precision `--precision auto` picks from it.

int8 convolutions on x86 run one of two kernels. With VNNI (AVX-512 VNNI, AVX-VNNI or AMX) a
u8 x s8 dot product accumulates in 32 bits: int8 is about twice as fast as fp32. Without it,
`vpmaddubsw` adds pairs of u8 x s8 products in 16 bits, which saturate for large activations
and weights (OpenVINO's "saturation issue"); the shipped int8 model has 7-bit weights
(onnxruntime's `reduce_range`), so a pair stays below 2 * 255 * 63 < 2^15 and the result is the
same on both kinds, but the speed-up without VNNI is small (1.2-1.3x measured on a Skylake-class
Xeon). So `auto` takes int8 only where VNNI makes it clearly faster, and only if the int8 model
is as accurate as fp32: its metadata records the AP (and Car IDF1) it loses on validation
(measured when it was shipped), and more than INT8_TOLERANCE keeps fp32. Everywhere else, fp32.

The flags are read once per process from /proc/cpuinfo (Linux); elsewhere they are unknown and
`auto` keeps fp32, the choice that is never less accurate.
"""

from __future__ import annotations

import functools
import os
import platform
from dataclasses import dataclass
from pathlib import Path

# Flags that matter to model speed, in the order benchmarks print them.
RELEVANT_FLAGS: tuple[str, ...] = (
    "avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8",
)  # fmt: skip
# AP50, AP70 and Car IDF1 an int8 model may lose to fp32 for auto to pick it
INT8_TOLERANCE = (0.01, 0.02, 0.02)
VNNI_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})
BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "int8")


@dataclass(frozen=True)
class CpuFeatures:
    """The CPU model name and its instruction-set flags (lower case, as Linux prints them)."""

    model: str
    flags: frozenset[str]

    @classmethod
    def from_cpuinfo(cls, text: str) -> CpuFeatures:
        """Parse /proc/cpuinfo: the first processor's `model name` and `flags` lines."""
        model, flags = "", frozenset[str]()
        for line in text.splitlines():
            key, sep, value = line.partition(":")
            key = key.strip().lower()
            if not sep:
                continue
            if key == "model name" and not model:
                model = value.strip()
            elif key == "flags" and not flags:
                flags = frozenset(value.split())
        return cls(model or platform.processor() or "unknown CPU", flags)

    @property
    def vnni(self) -> bool:
        return bool(self.flags & VNNI_FLAGS)

    @property
    def bf16(self) -> bool:
        return bool(self.flags & BF16_FLAGS)

    def describe(self) -> str:
        """e.g. 'AMD EPYC 9R14 (avx2 avx512f avx512_vnni avx512_bf16)': what a figure ran on."""
        present = [f for f in RELEVANT_FLAGS if f in self.flags]
        return f"{self.model} ({' '.join(present) or 'no AVX2/AVX-512 flags read'})"


@functools.cache
def cpu_features() -> CpuFeatures:
    """This machine's CPU, read once (empty flags where /proc/cpuinfo does not exist)."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        text = ""
    return CpuFeatures.from_cpuinfo(text)


@dataclass(frozen=True)
class PrecisionChoice:
    """The precision a run uses and why, as printed in the summary: 'int8 (VNNI)'."""

    precision: str  # "fp32" or "int8"
    reason: str

    def label(self) -> str:
        return f"{self.precision} ({self.reason})"


def choose_precision(
    requested: str, cpu: CpuFeatures, int8_loss: tuple[float, ...] | None = None
) -> PrecisionChoice:
    """`auto`: int8 where the CPU has VNNI and the int8 model is as accurate as fp32, else fp32;
    `fp32` / `int8`: as asked.

    int8_loss is the (AP50, AP70[, Car IDF1]) the int8 model loses to fp32 on validation (its
    metadata): auto takes int8 only within INT8_TOLERANCE, so it never trades accuracy for
    speed, and tracks count (videos are tracked by default): a copy can keep fp32's AP and
    still break more tracks, since the tracker starts them at a fixed score. Without
    VNNI int8 runs barely faster than fp32 (1.15x on a Skylake-class Xeon), so fp32 there.
    """
    if requested not in PRECISIONS:
        raise ValueError(f"precision {requested!r} is not one of {', '.join(PRECISIONS)}")
    if requested != "auto":
        return PrecisionChoice(requested, "asked for")
    if not cpu.vnni:
        return PrecisionChoice("fp32", "no VNNI")
    if int8_loss is None:
        return PrecisionChoice("fp32", "VNNI, int8 accuracy not measured")
    ap50, ap70, *tracks = int8_loss
    if ap50 > INT8_TOLERANCE[0] or ap70 > INT8_TOLERANCE[1]:
        return PrecisionChoice("fp32", f"VNNI, but int8 loses {ap50:.3f} AP50 / {ap70:.3f} AP70")
    if tracks and tracks[0] > INT8_TOLERANCE[2]:
        return PrecisionChoice("fp32", f"VNNI, but int8 loses {tracks[0]:.3f} Car IDF1")
    return PrecisionChoice("int8", "VNNI")


def usable_cores() -> int:
    """The cores this process may run on (its affinity where the OS says, else the count)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def model_streams(
    streams: int | None, threads: int | None, device: str, cores: int | None = None
) -> tuple[int, int | None]:
    """(frames in the model at once, onnxruntime intra-op threads per frame) of `detect` on
    files and videos, from its `--streams` and `--threads` (None: not given).

    By default two frames at once, each on half the cores: on 2 cores of an AMD EPYC Zen 4, two
    1-thread runs kept both cores busier than one run's two threads, which wait on each other
    between the small layers of this model: `detect --no-frames` ran 1.11-1.42x the frames
    per second on a 640x360 and a 1280x720 clip and a KITTI PNG sequence, fp32 and int8 alike
    (docs/performance.md). Only 2 cores were measured; above that the same split is assumed.
    OpenVINO too runs two at once, each in a stream of its own that shares its threads (1.17x
    one frame at once on that clip, bf16); its threads stay OpenVINO's choice (every core).
    One frame at once where `--threads` is given (the user's choice of threads per run), on
    one core, and on CUDA, which schedules its own work. Given streams share the cores unless
    `--threads` says otherwise.
    """
    cores = usable_cores() if cores is None else cores
    if streams is None:
        if threads is not None or device not in ("cpu", "openvino") or cores < 2:
            return 1, threads
        streams = 2
    if threads is None and device == "cpu" and streams > 1:
        threads = max(1, cores // streams)
    return streams, threads
