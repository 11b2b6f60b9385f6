"""`monodist detect` and `monodist info` through the command line: outputs, exit statuses, one-line
errors, --save-video, and that the detect path never imports torch."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from monodist.cli import app
from monodist.io.sinks import CSV_HEADER

# The fake model with known boxes lives with the pipeline tests.
from test_pipeline import FAKE_NAMES, KITTI_CALIB, KITTI_PNG, small_frame, write_fake_model

runner = CliRunner()


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fake_model(tmp_path_factory.mktemp("model") / "fake.onnx")


def detect(*args: object) -> object:
    return runner.invoke(app, ["detect", *map(str, args)])


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def assert_one_line_error(result, *words: str) -> None:
    """Exit 2, a single `error: ...` line on stderr naming what is wrong, no traceback."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for word in words:
        assert word in lines[0]
    assert "Traceback" not in result.output


def test_detect_kitti_frame(tmp_path: Path, model: Path) -> None:
    out = tmp_path / "run"
    result = detect(KITTI_PNG, "--model", model, "--calib", KITTI_CALIB, "--out", out)
    assert result.exit_code == 0, result.output
    csv_path = out / "detections.csv"
    assert csv_path.read_text().splitlines()[0] == ",".join(CSV_HEADER)
    rows = read_rows(csv_path)
    assert [r["class"] for r in rows] == ["Car", "Van"]
    assert all(float(r["distance_m"]) > 0 for r in rows)
    assert (out / "frames" / "000001" / "000000.jpg").is_file()
    assert "1 frame, 2 boxes" in result.stdout


def test_folders_run_two_frames_at_once_and_single_images_one(tmp_path: Path, model: Path) -> None:
    """A folder's frames overlap in the model (on 2+ cores); a single image has nothing to
    overlap and keeps every core for its one run; the summary line says which ran."""
    from monodist.cpu import usable_cores

    folder = tmp_path / "seq"
    folder.mkdir()
    for i in range(3):
        shutil.copy(KITTI_PNG, folder / f"{i:06d}.png")
    common = ("--model", model, "--calib", KITTI_CALIB, "--no-frames")
    one = detect(KITTI_PNG, *common, "--out", tmp_path / "one")
    many = detect(folder, *common, "--out", tmp_path / "many")
    assert one.exit_code == 0 and many.exit_code == 0, one.output + many.output
    assert "frames at once" not in one.stdout
    assert ("2 frames at once of" in many.stdout) == (usable_cores() >= 2), many.stdout
    forced = detect(folder, *common, "--out", tmp_path / "forced", "--streams", "1")
    assert "frames at once" not in forced.stdout
    rows = [read_rows(tmp_path / run / "detections.csv") for run in ("many", "forced")]
    assert rows[0] == rows[1] and len(rows[0]) == 6


def test_detect_tta_boxes_are_mirror_symmetric(tmp_path: Path, model: Path) -> None:
    # the fake model sees no pixels, so its boxes on the mirrored frame land at mirror positions
    out = tmp_path / "run"
    result = detect(KITTI_PNG, "--model", model, "--calib", KITTI_CALIB, "--out", out, "--tta")
    assert result.exit_code == 0, result.output
    rows = read_rows(out / "detections.csv")
    width = cv2.imread(str(KITTI_PNG)).shape[1]
    centres = sorted((float(r["x1"]) + float(r["x2"])) / 2 for r in rows)
    assert centres and np.allclose(centres, sorted(width - c for c in centres), atol=0.2)
    assert all(float(r["score"]) >= 0.25 and float(r["distance_m"]) > 0 for r in rows)


def test_detect_folder_with_video_and_options(tmp_path: Path, model: Path) -> None:
    folder = tmp_path / "seq"
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"{i:06d}.png"), small_frame())
    out = tmp_path / "run"
    result = detect(
        folder, "--model", model, "--calib", KITTI_CALIB, "--out", out, "--fps", 5,
        "--vid-stride", 2, "--max-frames", 2, "--classes", "car", "--save-video", "--quiet",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert result.stdout == ""  # --quiet
    rows = read_rows(out / "detections.csv")
    assert [(r["class"], r["frame"], r["time_s"]) for r in rows] == [
        ("Car", "0", "0.000"),
        ("Car", "2", "0.400"),
    ]
    av = pytest.importorskip("av")
    with av.open(str(out / "seq.mp4")) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        assert stream.codec_context.pix_fmt == "yuv420p"
        assert float(stream.average_rate) == pytest.approx(2.5)  # 5 fps / stride 2
        assert sum(1 for _ in container.decode(stream)) == 2


def test_detect_video_no_frames(tmp_path: Path, model: Path) -> None:
    video = tmp_path / "drive.mp4"
    frame = small_frame()
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 20, frame.shape[1::-1])
    for i in range(6):
        writer.write(np.roll(frame, 3 * i, axis=1))
    writer.release()
    out = tmp_path / "run"
    result = detect(video, "-m", model, "--hfov", 90, "--out", out, "--no-frames")
    assert result.exit_code == 0, result.output
    rows = read_rows(out / "detections.csv")
    assert len(rows) == 12
    assert all(float(r["time_s"]) == pytest.approx(int(r["frame"]) / 20) for r in rows)
    assert not (out / "frames").exists()


def test_several_sources_one_bad(tmp_path: Path, model: Path) -> None:
    bad = tmp_path / "bad.mp4"
    bad.write_text("plain text, not a video")
    out = tmp_path / "run"
    again = tmp_path / "b" / KITTI_PNG.name  # another file of the same name: its own stem
    again.parent.mkdir()
    shutil.copy(KITTI_PNG, again)
    result = detect(KITTI_PNG, bad, again, "-m", model, "--calib", KITTI_CALIB, "--out", out)
    assert result.exit_code == 1, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "bad.mp4" in errors[0]
    assert len(read_rows(out / "detections.csv")) == 4
    assert "1 failed: " in result.stdout and "bad.mp4" in result.stdout
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["000001", "000001_2"]


def test_truncated_video_summary_says_cut_short(tmp_path: Path, model: Path) -> None:
    full = tmp_path / "full.avi"
    frame = small_frame()
    writer = cv2.VideoWriter(str(full), cv2.VideoWriter_fourcc(*"MJPG"), 10, frame.shape[1::-1])
    for _ in range(20):
        writer.write(frame)
    writer.release()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    result = detect(cut, "-m", model, "--hfov", 60, "--out", tmp_path / "run")
    assert result.exit_code == 0, result.output
    assert "1 cut short: " in result.stdout and "cut.avi (decoded" in result.stdout
    assert "warning: " in result.stderr and "ended early" in result.stderr
    assert len(read_rows(tmp_path / "run" / "detections.csv")) > 0


@pytest.mark.parametrize(
    ("name", "content", "words"),
    [
        ("missing.png", None, ["missing.png", "no such file"]),
        ("frame.txt", b"hello", ["frame.txt", "unsupported"]),
        ("empty.png", b"", ["empty.png", "empty"]),
        ("noise.png", bytes(range(256)) * 8, ["noise.png", "cannot be decoded"]),
        ("text.mp4", b"not a video\n" * 40, ["text.mp4", "not a video"]),
    ],
)
def test_bad_source_alone(
    tmp_path: Path, model: Path, name: str, content: bytes | None, words: list[str]
) -> None:
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    out = tmp_path / "run"
    result = detect(path, "-m", model, "--calib", KITTI_CALIB, "--out", out)
    assert_one_line_error(result, *words)
    assert not out.exists()


def test_bad_calib_exits_2_and_writes_nothing(tmp_path: Path, model: Path) -> None:
    calib = tmp_path / "calib.txt"
    calib.write_text("P2: 1 2 3\n")
    out = tmp_path / "run"
    result = detect(KITTI_PNG, "-m", model, "--calib", calib, "--out", out)
    assert_one_line_error(result, "calib.txt")
    assert not out.exists()


def test_no_intrinsics_exits_2(tmp_path: Path, model: Path) -> None:
    result = detect(KITTI_PNG, "-m", model, "--out", tmp_path / "run")
    assert_one_line_error(result, "--calib")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("content", [None, b"this is not an onnx file"])
def test_bad_model_exits_2(tmp_path: Path, content: bytes | None) -> None:
    model = tmp_path / "model.onnx"
    if content is not None:
        model.write_bytes(content)
    result = detect(KITTI_PNG, "-m", model, "--calib", KITTI_CALIB, "--out", tmp_path / "run")
    assert_one_line_error(result, "model.onnx")


def test_no_default_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("monodist.detector.default_model_path", lambda precision="fp32": None)
    result = detect(KITTI_PNG, "--calib", KITTI_CALIB, "--out", tmp_path / "run")
    assert_one_line_error(result, "no default model is installed (", "); pass --model FILE")


def test_unknown_class_exits_2(tmp_path: Path, model: Path) -> None:
    result = detect(KITTI_PNG, "-m", model, "--calib", KITTI_CALIB, "--classes", "boat")
    assert_one_line_error(result, "boat")


def test_debug_shows_the_traceback_before_or_after_the_command(tmp_path: Path) -> None:
    missing = tmp_path / "missing.onnx"
    args = [str(KITTI_PNG), "-m", str(missing), "--calib", str(KITTI_CALIB)]
    for argv in (["--debug", "detect", *args], ["detect", *args, "--debug"]):
        result = runner.invoke(app, argv)
        assert result.exit_code == 2
        assert "Traceback" in result.stderr
        assert result.stderr.strip().splitlines()[-1].startswith("error: ")


def _raise_interrupt() -> None:
    raise KeyboardInterrupt


def _send_sigterm() -> None:
    os.kill(os.getpid(), signal.SIGTERM)


@pytest.mark.parametrize(
    ("stop", "streams", "kept"),
    [(_raise_interrupt, "1", {1}), (_send_sigterm, "1", {1}), (_send_sigterm, "2", {2, 3})],
    ids=["ctrl-c", "sigterm", "sigterm-two-frames-at-once"],
)
def test_an_interrupted_run_exits_130_and_keeps_its_outputs(
    tmp_path: Path,
    model: Path,
    monkeypatch: pytest.MonkeyPatch,
    stop: Callable[[], None],
    streams: str,
    kept: set[int],
) -> None:
    """Ctrl-C, and a `kill` (a container stopping, a scheduler's limit) as Ctrl-C: the finished
    frames stay in the CSV and the tracking outputs are written. With two frames in the model,
    the signal comes late from the second run's thread, while the loop waits on a frame: the
    frames in the model then finish and are kept too (frames 0-1, or 0-2 where the loop had
    handed on frame 0 already; the two first runs start in either order)."""
    from monodist.detector import OnnxDetector

    real_run = OnnxDetector.detect_tensor  # the model's run in the detect loop
    calls = {"n": 0}

    def stop_at_second(self, tensor, box):
        calls["n"] += 1
        if calls["n"] == 2:
            if streams != "1":
                time.sleep(0.3)  # the loop waits on a frame meanwhile
            stop()
        return real_run(self, tensor, box)

    monkeypatch.setattr(OnnxDetector, "detect_tensor", stop_at_second)
    folder = tmp_path / "seq"
    folder.mkdir()
    for i in range(5):
        shutil.copy(KITTI_PNG, folder / f"{i:06d}.png")
    out = tmp_path / "run"
    before = signal.getsignal(signal.SIGTERM)
    result = detect(
        folder, "-m", model, "--calib", KITTI_CALIB, "--out", out, "--quiet", "--streams", streams
    )
    assert result.exit_code == 130
    written = {int(r["frame"]) for r in read_rows(out / "detections.csv")}
    n = len(written)
    assert n in kept and written == set(range(n))  # every frame up to the last, none lost
    frames = f"{n} frame{'s' * (n > 1)}, {2 * n} boxes"
    assert result.stdout.startswith(f"interrupted: {frames}"), result.stdout
    assert (out / "events.csv").is_file()
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is the command's only


def test_info(model: Path) -> None:
    result = runner.invoke(app, ["info", str(model)])
    assert result.exit_code == 0, result.output
    assert ", ".join(FAKE_NAMES) in result.stdout
    assert "fake" in result.stdout  # the architecture from the metadata


def test_info_missing_model(tmp_path: Path) -> None:
    assert_one_line_error(runner.invoke(app, ["info", str(tmp_path / "none.onnx")]), "none.onnx")


# ---------------------------------------------------------------------------------------------
# Real processes: the console entry point, and no torch on the detect path.


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["detect", "x.png", "--threads", "0"], "'--threads'"),
        (["detect", "x.png", "--bogus"], "--bogus"),
        (["bogus"], "'bogus'"),
        (["info"], "'model'"),
    ],
)
def test_option_errors_are_one_line_pointing_at_help(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    import monodist.cli

    with pytest.raises(SystemExit) as end:
        monodist.cli.main(argv)
    assert end.value.code == 2
    out, err = capsys.readouterr()
    (line,) = err.strip().splitlines()  # no usage block, no boxed panel
    assert line.startswith("error: ") and message in line
    command = "monodist" if argv == ["bogus"] else f"monodist {argv[0]}"
    assert line.endswith(f"(see '{command} --help')") and out == ""


def test_a_command_that_runs_exits_0_through_main(
    model: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import monodist.cli

    monodist.cli.main(["info", str(model)])  # returns: the console script exits 0
    assert "file" in capsys.readouterr().out


def test_python_dash_m(tmp_path: Path, model: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "monodist", "detect", str(KITTI_PNG), "--model", str(model),
         "--calib", str(KITTI_CALIB), "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert len(read_rows(out / "detections.csv")) == 2
    proc = subprocess.run(
        [sys.executable, "-m", "monodist", "detect", str(tmp_path / "nope.png"), "--model",
         str(model), "--calib", str(KITTI_CALIB)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    expected = f"error: {tmp_path / 'nope.png'}: no such file or folder"
    assert proc.stderr.strip().splitlines() == [expected]


def test_help_into_a_closed_pipe_is_quiet() -> None:
    """`monodist batch --help | head -3`: the reader goes away mid-output; no traceback (it
    printed two, the second from a handler for an exception type typer 0.29 no longer has)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "monodist", "batch", "--help"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    proc.stdout.close()  # type: ignore[union-attr]  # before the help is written: EPIPE
    err = proc.stderr.read()  # type: ignore[union-attr]
    assert proc.wait(timeout=60) == 1
    assert "Traceback" not in err, err


def test_detect_never_imports_torch(tmp_path: Path, model: Path) -> None:
    script = textwrap.dedent(
        f"""
        import sys
        import monodist.cli
        assert "torch" not in sys.modules, "import monodist.cli loaded torch"
        try:
            monodist.cli.main(["detect", {str(KITTI_PNG)!r}, "--model", {str(model)!r},
                               "--calib", {str(KITTI_CALIB)!r}, "--out", {str(tmp_path)!r},
                               "--quiet"])
        except SystemExit as e:
            assert e.code in (0, None), e.code
        assert (__import__("pathlib").Path({str(tmp_path)!r}) / "detections.csv").is_file()
        leaked = sorted(m for m in ("torch", "onnx", "torchvision") if m in sys.modules)
        assert not leaked, leaked
        print("ok")
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"


# ---------------------------------------------------------------------------------------------
# train / export wiring (torch runs here, in the test process; detect's no-torch check above runs
# in its own process).


@pytest.fixture(scope="module")
def exported_model(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    """A randomly initialised cbam-yolov7-tiny ONNX: the suite's `random_model` when conftest
    has it, else exported here through `monodist export`."""
    try:
        return request.getfixturevalue("random_model")
    except pytest.FixtureLookupError:
        pass
    pytest.importorskip("torch")
    path = tmp_path_factory.mktemp("export") / "random.onnx"
    names = path.with_suffix(".names")
    names.write_text("\n".join(FAKE_NAMES) + "\n")
    args = ["export", "--arch", "cbam-yolov7-tiny", "--names", str(names), "-o", str(path)]
    result = runner.invoke(app, [*args, "--no-verify"])
    assert result.exit_code == 0, result.output
    assert f"wrote {path}" in result.stdout
    return path


def test_detect_with_an_exported_model(tmp_path: Path, exported_model: Path) -> None:
    out = tmp_path / "run"
    args = [KITTI_PNG, "-m", exported_model, "--calib", KITTI_CALIB, "--out", out, "--conf", 0.01]
    result = detect(*args)
    assert result.exit_code == 0, result.output
    assert (out / "detections.csv").read_text().splitlines()[0] == ",".join(CSV_HEADER)
    info = runner.invoke(app, ["info", str(exported_model)])
    assert info.exit_code == 0 and "cbam-yolov7-tiny" in info.stdout


def test_arch_choices_match_the_model_zoo() -> None:
    pytest.importorskip("torch")
    from monodist.cli import Arch
    from monodist.train.model import ARCHS

    assert tuple(a.value for a in Arch) == ARCHS


def test_calibration_choices_match_the_quantiser() -> None:
    pytest.importorskip("torch")
    from monodist.cli import Calibration
    from monodist.train.export import CALIBRATIONS

    assert tuple(c.value for c in Calibration) == CALIBRATIONS


def test_train_and_export_errors_are_one_line(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    assert_one_line_error(runner.invoke(app, ["export"]), "--out")
    empty = tmp_path / "empty"
    empty.mkdir()
    result = runner.invoke(
        app, ["train", "--data", str(empty), "--out", str(tmp_path / "run"), "-q"]
    )
    assert_one_line_error(result)


def test_outputs_that_would_replace_a_file_or_cannot_be_written(
    tmp_path: Path, exported_model: Path
) -> None:
    """A file output is never replaced without --overwrite (a re-export once replaced the
    shipped model), and an impossible path fails before the work, in one line."""
    pytest.importorskip("torch")
    target = tmp_path / "model.onnx"
    shutil.copy(exported_model, target)
    before = target.read_bytes()
    export = ["export", "--arch", "cbam-yolov7-tiny", "--no-verify", "-q"]
    assert_one_line_error(runner.invoke(app, [*export, "-o", str(target)]), "--overwrite")
    assert target.read_bytes() == before
    assert runner.invoke(app, [*export, "-o", str(target), "--overwrite"]).exit_code == 0
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    result = runner.invoke(app, [*export, "-o", str(blocker / "x.onnx")])
    assert_one_line_error(result, "is a file, not a folder")

    data = Path(__file__).parent / "data" / "depth" / "object"
    distance = ["train-distance", "--data", str(data), "--epochs", "1", "-q", "--out"]
    assert_one_line_error(runner.invoke(app, [*distance, str(target)]), "--overwrite")
    assert_one_line_error(runner.invoke(app, [*distance, str(tmp_path / "r.json")]), "card")
    twice = ["train-distance", "--data", str(data), "--data", str(data), "--out", "r.onnx"]
    assert_one_line_error(runner.invoke(app, twice), "twice")

    run = ["train", "--data", str(data), "-q"]
    assert_one_line_error(runner.invoke(app, [*run, "--out", str(blocker)]), "run folder")
    result = runner.invoke(app, [*run, "--out", str(tmp_path / "run"), "--lr0", "-1"])
    assert_one_line_error(result, "--lr0")
    assert not (tmp_path / "run").exists()


def test_training_classes_without_a_labelled_box_are_refused(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    data = Path(__file__).parent / "data" / "kitti_train"
    args = ["train", "--data", str(data), "--out", str(tmp_path / "run"), "--classes", "boat"]
    assert_one_line_error(runner.invoke(app, [*args, "-q"]), "no labelled box of boat")


def test_a_source_given_twice_is_refused() -> None:
    other = KITTI_PNG.parent / ".." / KITTI_PNG.parent.name / KITTI_PNG.name
    for second in (KITTI_PNG, other):
        result = runner.invoke(app, ["detect", str(KITTI_PNG), str(second)])
        assert_one_line_error(result, "given twice")


def test_an_output_folder_that_is_a_file_is_refused(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    result = runner.invoke(app, ["detect", str(KITTI_PNG), "--out", str(blocker), "--hfov", "60"])
    assert_one_line_error(result, "is a file; --out names the output folder")


def test_unbounded_sizes_are_refused() -> None:
    for flag, value in (("--imgsz", "100000"), ("--threads", "100000")):
        result = runner.invoke(app, ["detect", str(KITTI_PNG), flag, value])
        assert result.exit_code == 2 and flag in result.output


def test_resume_refuses_options_it_would_ignore(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    args = ["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--resume"]
    assert_one_line_error(runner.invoke(app, [*args, "--lr0", "0.1"]), "drop --lr0")


def test_train_distance_command(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    data = Path(__file__).parent / "data" / "depth"
    out = tmp_path / "regressor.onnx"
    args = ["train-distance", "--data", str(data / "object"), "--data", str(data / "tracking")]
    result = runner.invoke(app, [*args, "--out", str(out), "--epochs", "1", "-q"])
    assert result.exit_code == 0, result.output
    assert out.is_file() and out.with_suffix(".json").is_file()


def test_help_groups_the_options_into_panels() -> None:
    """Each command's --help lists its options under the shared panels, in reading order."""
    text = runner.invoke(app, ["detect", "--help"], env={"COLUMNS": "120"}).stdout
    panels = ["Input", "Camera", "Model", "Distance", "Tracking", "Output"]
    positions = [text.find(f"─ {p} ─") for p in panels]
    assert all(p >= 0 for p in positions) and positions == sorted(positions), positions
    assert text.find("--calib") > positions[1] and text.find("--save-labels") > positions[5]
    for command in ("batch", "eval", "info", "train", "train-distance", "export"):
        assert runner.invoke(app, [command, "--help"]).exit_code == 0
