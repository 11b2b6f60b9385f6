"""CPU flags and the precision `--precision auto` picks from them (sample /proc/cpuinfo texts)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from typer.testing import CliRunner

from monodist.cli import app
from monodist.cpu import CpuFeatures, choose_precision, cpu_features
from monodist.detector import default_model_path, int8_loss_of
from monodist.metadata import ModelMetadata

ZEN4 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 9R14 96-Core Processor
flags\t\t: fpu sse2 avx avx2 avx512f avx512bw avx512vl avx512_vnni avx512_bf16
processor\t: 1
model name\t: AMD EPYC 9R14 96-Core Processor
flags\t\t: fpu sse2 avx avx2 avx512f avx512bw avx512vl avx512_vnni avx512_bf16
"""
SKYLAKE = """processor\t: 0
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu sse2 avx avx2 avx512f avx512dq avx512cd avx512bw avx512vl
"""
SAPPHIRE_RAPIDS = """model name\t: Intel(R) Xeon(R) Platinum 8488C
flags\t\t: avx2 avx512f avx512_vnni avx512_bf16 amx_bf16 amx_tile amx_int8
"""
ALDER_LAKE = """model name\t: 12th Gen Intel(R) Core(TM) i7-1260P
flags\t\t: avx2 avx_vnni
"""
EXAMPLES = Path(__file__).parents[1] / "examples" / "kitti"


@pytest.mark.parametrize(
    ("text", "vnni", "bf16", "auto"),
    [
        (ZEN4, True, True, "int8 (VNNI)"),
        (SKYLAKE, False, False, "fp32 (no VNNI)"),
        (SAPPHIRE_RAPIDS, True, True, "int8 (VNNI)"),
        (ALDER_LAKE, True, False, "int8 (VNNI)"),
        ("", False, False, "fp32 (no VNNI)"),  # no /proc/cpuinfo: the never-less-accurate path
    ],
)
def test_flags_and_the_auto_rule(text: str, vnni: bool, bf16: bool, auto: str) -> None:
    cpu = CpuFeatures.from_cpuinfo(text)
    assert (cpu.vnni, cpu.bf16) == (vnni, bf16)
    assert choose_precision("auto", cpu, int8_loss=(0.004, 0.0)).label() == auto
    assert choose_precision("fp32", cpu).label() == "fp32 (asked for)"
    assert choose_precision("int8", cpu).precision == "int8"


def test_auto_keeps_fp32_where_int8_is_less_accurate() -> None:
    cpu = CpuFeatures.from_cpuinfo(ZEN4)
    assert choose_precision("auto", cpu, (0.01, 0.02)).label() == "int8 (VNNI)"  # tolerance
    lossy = choose_precision("auto", cpu, (0.024, 0.011))
    assert lossy.label() == "fp32 (VNNI, but int8 loses 0.024 AP50 / 0.011 AP70)"
    assert choose_precision("auto", cpu, (0.0, 0.03)).precision == "fp32"
    assert choose_precision("auto", cpu).label() == "fp32 (VNNI, int8 accuracy not measured)"
    assert choose_precision("int8", cpu, (0.5, 0.5)).label() == "int8 (asked for)"


def test_auto_keeps_fp32_where_int8_breaks_tracks() -> None:
    # the third value: Car IDF1 lost on a labelled sequence (an AP-equal copy can track worse)
    cpu = CpuFeatures.from_cpuinfo(ZEN4)
    assert choose_precision("auto", cpu, (0.0, 0.0, 0.02)).label() == "int8 (VNNI)"
    tracks = choose_precision("auto", cpu, (-0.004, 0.004, 0.061))
    assert tracks.label() == "fp32 (VNNI, but int8 loses 0.061 Car IDF1)"


def test_int8_loss_travels_in_the_model_metadata() -> None:
    meta = ModelMetadata(names=("Car",), int8_loss=(0.008, 0.012))
    assert ModelMetadata.from_props(meta.to_props()) == meta
    with_tracks = ModelMetadata(names=("Car",), int8_loss=(0.008, 0.012, 0.03))
    assert ModelMetadata.from_props(with_tracks.to_props()) == with_tracks
    props = meta.to_props() | {"int8_loss": "[0.1]"}
    with pytest.raises(ValueError, match="1 values"):
        ModelMetadata.from_props(props)
    assert ModelMetadata.from_props(ModelMetadata(names=("Car",)).to_props()).int8_loss is None


def test_describe_names_the_model_and_the_relevant_flags() -> None:
    cpu = CpuFeatures.from_cpuinfo(ZEN4)
    assert cpu.model == "AMD EPYC 9R14 96-Core Processor"
    assert cpu.describe().endswith("(avx2 avx512f avx512_vnni avx512_bf16)")
    assert "avx512_vnni" not in CpuFeatures.from_cpuinfo(SKYLAKE).describe()
    with pytest.raises(ValueError):
        choose_precision("fp16", cpu)


def test_detect_reports_the_precision_it_ran(tmp_path: Path) -> None:
    image = EXAMPLES / "image_2" / "000008.png"
    args = [str(image), "--calib", str(EXAMPLES / "calib" / "000008.txt"), "--no-frames"]
    out = ["--out", str(tmp_path)]
    result = CliRunner().invoke(app, ["detect", *args, *out, "--precision", "int8"])
    assert result.exit_code == 0, result.output
    assert "model default-int8.onnx, int8 (asked for)" in result.output
    auto = CliRunner().invoke(app, ["detect", *args, "--out", str(tmp_path / "auto")])
    # what auto decides on this machine, from its CPU and the shipped copy's measured loss
    expected = choose_precision("auto", cpu_features(), int8_loss_of(default_model_path("int8")))
    assert f"{expected.label()}" in auto.output
    with (tmp_path / "detections.csv").open(newline="") as f:
        assert any(r["class"] == "Car" for r in csv.DictReader(f))


@pytest.mark.parametrize("cpuinfo", [ZEN4, SKYLAKE], ids=["vnni", "no-vnni"])
def test_auto_runs_the_shipped_int8_copy_only_where_it_is_fast_and_accurate(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, cpuinfo: str
) -> None:
    """Without flags a VNNI CPU runs the int8 copy if its recorded loss is within tolerance
    (today's copy loses more: fp32, saying why), a CPU without VNNI runs fp32; --precision fp32
    is one flag away on both."""
    import monodist.cpu
    from monodist.detector import default_model_path, int8_loss_of

    cpu = CpuFeatures.from_cpuinfo(cpuinfo)
    monkeypatch.setattr(monodist.cpu, "cpu_features", lambda: cpu)
    expected = choose_precision("auto", cpu, int8_loss_of(default_model_path("int8")))
    model = "default-int8.onnx" if expected.precision == "int8" else "default.onnx"
    image = EXAMPLES / "image_2" / "000008.png"
    args = [str(image), "--calib", str(EXAMPLES / "calib" / "000008.txt"), "--no-frames"]
    auto = CliRunner().invoke(app, ["detect", *args, "--out", str(tmp_path / "a")])
    assert auto.exit_code == 0, auto.output
    assert f"model {model}, {expected.label()}" in auto.output
    if cpu.vnni and expected.precision == "fp32":
        assert "int8 loses" in expected.label()
    fp32 = CliRunner().invoke(
        app, ["detect", *args, "--out", str(tmp_path / "b"), "--precision", "fp32"]
    )
    assert "model default.onnx, fp32 (asked for)" in fp32.output


def test_precision_with_an_explicit_model_is_refused(tmp_path: Path) -> None:
    model = Path(__file__).parents[1] / "models" / "default.onnx"
    result = CliRunner().invoke(
        app, ["detect", str(EXAMPLES / "image_2"), "--calib", str(EXAMPLES / "calib"),
              "--model", str(model), "--precision", "fp32", "--out", str(tmp_path)],
    )  # fmt: skip
    assert result.exit_code == 2
    assert "--precision picks a shipped model" in result.output


def test_two_frames_at_once_on_half_the_cores_unless_threads_are_given() -> None:
    from monodist.cpu import model_streams

    assert model_streams(None, None, "cpu", cores=2) == (2, 1)
    assert model_streams(None, None, "cpu", cores=8) == (2, 4)
    assert model_streams(None, None, "cpu", cores=1) == (1, None)
    assert model_streams(None, 2, "cpu", cores=2) == (1, 2)  # --threads: one frame, as asked
    # OpenVINO: two streams sharing its own threads (every core)
    assert model_streams(None, None, "openvino", cores=2) == (2, None)
    assert model_streams(None, None, "cuda", cores=2) == (1, None)
    assert model_streams(3, None, "cpu", cores=6) == (3, 2)  # --streams shares the cores
    assert model_streams(2, 3, "cpu", cores=2) == (2, 3)
