"""Hostile input end to end: damaged frames cost only themselves, names that are not UTF-8, a
full disk, a killed worker, long clips in flat memory, and mutated images and videos.

Every damaged file is made here from the repository's fixtures.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from monodist.batch.engines import WORKER_DIED, run_local
from monodist.batch.manifest import read_manifest
from monodist.batch.task import DetectOptions, InputTask
from monodist.cli import app
from monodist.errors import MonodistError
from monodist.io.imageheader import image_size
from monodist.io.sources import open_source
from monodist.names import from_printable, printable
from test_pipeline import KITTI_CALIB, KITTI_PNG, small_frame, write_fake_model, write_video

runner = CliRunner()


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fake_model(tmp_path_factory.mktemp("model") / "fake.onnx")


def cli(*args: object) -> object:
    return runner.invoke(app, [*map(str, args)])


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:  # strict UTF-8: fails on a bad byte
        return list(csv.DictReader(f))


def png_bytes() -> bytes:
    return cv2.imencode(".png", small_frame())[1].tobytes()


# ---------------------------------------------------------------------------------------------
# damaged frames


def test_detect_keeps_every_good_frame_of_a_damaged_sequence(tmp_path: Path, model: Path) -> None:
    seq = tmp_path / "seq"
    seq.mkdir()
    good = png_bytes()
    for i in range(10):
        (seq / f"{i:06d}.png").write_bytes(good)
    (seq / "000003.png").write_bytes(good[: len(good) // 2])
    (seq / "000007.png").write_bytes(b"")
    out = tmp_path / "run"
    result = cli("detect", seq, "--model", model, "--calib", KITTI_CALIB, "--out", out)
    assert result.exit_code == 1, result.output  # finished, but part of the input was lost
    frames = sorted({int(r["frame"]) for r in read_rows(out / "detections.csv")})
    assert frames == [0, 1, 2, 4, 5, 6, 8, 9]
    assert "8 frames" in result.stdout and "2 skipped (cannot be decoded)" in result.stdout
    warnings = [line for line in result.stderr.splitlines() if "frame skipped" in line]
    assert len(warnings) == 2 and "000003.png" in warnings[0] and "000007.png" in warnings[1]
    assert "Traceback" not in result.output
    # tracks bridge the gap: the same car keeps its id across the skipped frame 3
    ids = {(int(r["frame"]), r["track_id"]) for r in read_rows(out / "detections.csv")}
    assert {i for f, i in ids if f == 2} == {i for f, i in ids if f == 4}


def still_folder(root: Path) -> Path:
    """root/cam/stills: a good still, an empty PNG and a random-bytes PNG, with a calib."""
    folder = root / "cam" / "stills"
    folder.mkdir(parents=True)
    (root / "cam" / "calib.txt").write_bytes(KITTI_CALIB.read_bytes())
    (folder / "a_good.png").write_bytes(png_bytes())
    (folder / "b_empty.png").write_bytes(b"")
    (folder / "c_noise.png").write_bytes(np.random.default_rng(1).bytes(3000))
    return folder


def test_batch_keeps_the_good_stills_and_names_every_bad_file(tmp_path: Path, model: Path) -> None:
    root, out = tmp_path / "archive", tmp_path / "out"
    folder = still_folder(root)
    args = ("batch", root, "--out", out, "--model", model, "--workers", "1")
    result = cli(*args)
    assert result.exit_code == 1, result.output
    entry = read_manifest(out)["cam/stills"]
    assert entry["status"] == "partial" and entry["frames"] == 1
    assert entry["skipped_frames"] == 2 and entry["skipped"] == ["b_empty.png", "c_noise.png"]
    assert "2 frames cannot be decoded" in entry["error"]
    assert len(read_rows(out / "cam" / "stills" / "detections.csv")) == 2  # the good still's boxes
    assert "1 partial" in result.stdout
    # --resume leaves a partial input alone while it is unchanged, and redoes it once repaired
    again = cli(*args, "--resume")
    assert again.exit_code == 0  # nothing was lost in this run
    skipped = read_manifest(out)["cam/stills"]
    assert skipped["status"] == "skipped" and skipped["skipped_frames"] == 2  # the figures stay
    (folder / "b_empty.png").write_bytes(png_bytes())
    (folder / "c_noise.png").unlink()
    repaired = cli(*args, "--resume")
    assert repaired.exit_code == 0, repaired.output
    assert read_manifest(out)["cam/stills"]["status"] == "done"


# ---------------------------------------------------------------------------------------------
# file names


NAMES = [
    b"caf\xe9.png",
    b"with space 'and' \"quotes\".png",
    b"new\nline.png",
    b"back\\slash.png",
    b"long" * 62 + b".png",
]  # fmt: skip  (the last: 252 bytes, near a name's limit of 255)


def test_printable_names_round_trip() -> None:
    for raw in [*NAMES, "ümlaut.png".encode(), b"\xff\xfe\\x41.png"]:
        name = os.fsdecode(raw)
        text = printable(name)
        text.encode("utf-8")  # always valid UTF-8
        assert from_printable(text) == name
    assert printable(os.fsdecode(b"caf\xe9.png")) == "caf\\xe9.png"


def test_any_file_name_is_processed_and_written_losslessly(tmp_path: Path, model: Path) -> None:
    folder = os.path.join(os.fsencode(tmp_path), b"d\xfcsseldorf")
    os.mkdir(folder)
    for raw in NAMES:
        with open(os.path.join(folder, raw), "wb") as f:
            f.write(png_bytes())
    out = tmp_path / "run"
    result = cli("detect", os.fsdecode(folder), "--model", model, "--calib", KITTI_CALIB,
                 "--out", out)  # fmt: skip
    assert result.exit_code == 0, result.output
    rows = read_rows(out / "detections.csv")
    images = {from_printable(r["image"]) for r in rows}
    assert images == {os.fsdecode(raw) for raw in NAMES}
    assert rows[0]["source"].endswith("d\\xfcsseldorf")
    # and through batch: the manifest is valid UTF-8 and --resume finds the input again
    root = tmp_path / "archive"
    (root / "cam").mkdir(parents=True)
    (root / "cam" / "calib.txt").write_bytes(KITTI_CALIB.read_bytes())
    os.rename(folder, os.path.join(os.fsencode(root / "cam"), b"d\xfcsseldorf"))
    args = ("batch", root, "--out", tmp_path / "out", "--model", model, "--workers", "1")
    assert cli(*args).exit_code == 0
    manifest = (tmp_path / "out" / "manifest.jsonl").read_bytes().decode("utf-8")
    assert json.loads(manifest.splitlines()[0])["path"] == "cam/d\\xfcsseldorf"
    cli(*args, "--resume")
    assert read_manifest(tmp_path / "out")["cam/d\\xfcsseldorf"]["status"] == "skipped"


# ---------------------------------------------------------------------------------------------
# outputs that cannot be written


class _FullDisk:
    """A text file whose writes fail with ENOSPC once `budget` characters are written."""

    def __init__(self, file: object, budget: int) -> None:
        self._file, self._budget = file, budget

    def write(self, text: str) -> int:
        self._budget -= len(text)
        if self._budget < 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._file.write(text)

    def __getattr__(self, name: str) -> object:
        return getattr(self._file, name)


def full_disk_after(monkeypatch: pytest.MonkeyPatch, budget: int) -> None:
    """CSV files opened from now on hit a full disk after `budget` characters."""
    opened = Path.open

    def open_(self: Path, mode: str = "r", *args: object, **kwargs: object) -> object:
        file = opened(self, mode, *args, **kwargs)
        return (
            _FullDisk(file, budget) if "w" in mode and self.name.startswith("detections") else file
        )

    monkeypatch.setattr(Path, "open", open_)


def test_a_full_disk_stops_detect_with_one_line_and_keeps_the_finished_frames(
    tmp_path: Path, model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seq = tmp_path / "seq"
    seq.mkdir()
    for i in range(6):
        (seq / f"{i:06d}.png").write_bytes(png_bytes())
    full_disk_after(monkeypatch, 1000)  # the header and a few frames' rows fit
    out = tmp_path / "run"
    result = cli("detect", seq, "--model", model, "--calib", KITTI_CALIB, "--out", out,
                 "--no-frames")  # fmt: skip
    assert result.exit_code == 2, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "No space left on device" in errors[0]
    assert "detections.csv" in errors[0] and "Traceback" not in result.output
    rows = read_rows(out / "detections.csv")
    frames = [int(r["frame"]) for r in rows]
    assert 0 < len(set(frames)) < 6 and frames.count(frames[-1]) == frames.count(0)  # whole


def test_a_full_disk_fails_the_batch_input_and_resume_redoes_it(
    tmp_path: Path, model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root, out = tmp_path / "archive", tmp_path / "out"
    (root / "cam").mkdir(parents=True)
    (root / "cam" / "calib.txt").write_bytes(KITTI_CALIB.read_bytes())
    write_video(root / "cam" / "clip.mp4", 8)
    args = ("batch", root, "--out", out, "--model", model, "--workers", "1")
    with monkeypatch.context() as patch:
        full_disk_after(patch, 1000)
        result = cli(*args)
    assert result.exit_code == 1
    entry = read_manifest(out)["cam/clip.mp4"]
    assert entry["status"] == "failed" and "No space left on device" in entry["error"]
    assert not (out / "cam" / "clip.mp4" / "detections.csv").exists()  # nothing half-written
    assert cli(*args, "--resume").exit_code == 0
    assert read_manifest(out)["cam/clip.mp4"]["status"] == "done"


def test_an_output_folder_that_cannot_be_made_is_one_line(tmp_path: Path, model: Path) -> None:
    (tmp_path / "file").write_text("a file, not a folder")
    result = cli("detect", KITTI_PNG, "--model", model, "--calib", KITTI_CALIB,
                 "--out", tmp_path / "file" / "run")  # fmt: skip
    assert result.exit_code == 2
    assert result.stderr.startswith("error: ") and "cannot write" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------------
# a worker killed mid-input


def test_a_worker_killed_mid_input_fails_that_input_and_the_rest_finish(
    tmp_path: Path, model: Path
) -> None:
    (tmp_path / "calib.txt").write_bytes(KITTI_CALIB.read_bytes())
    tasks = []
    for name, n in (("victim.mp4", 400), ("a.mp4", 5), ("b.mp4", 5)):
        write_video(tmp_path / name, n)
        out_dir = tmp_path / "out" / name
        tasks.append(InputTask(name, "video", str(tmp_path / name), str(tmp_path / "calib.txt"),
                               str(out_dir)))  # fmt: skip
    killed: list[int] = []

    def progress(kind: str, rel: str, frames: int) -> None:
        # the victim's worker writes detections.csv.<pid>.partial: kill that pid, once
        if kind == "frames" and rel == "victim.mp4" and not killed:
            (partial,) = (tmp_path / "out" / rel).glob("detections.csv.*.partial")
            killed.append(int(partial.name.split(".")[2]))
            os.kill(killed[0], signal.SIGKILL)

    options = DetectOptions(model=model)
    start = time.monotonic()
    results = {r.rel: r for r in run_local(tasks, options, workers=2, progress=progress)}
    assert killed and time.monotonic() - start < 60  # no hang waiting for the dead worker
    assert results["victim.mp4"].status == "failed"
    assert results["victim.mp4"].error == WORKER_DIED
    assert results["a.mp4"].status == "done" and results["b.mp4"].status == "done"


# ---------------------------------------------------------------------------------------------
# memory


def peak_rss_mb_of(*args: str) -> float:
    """Peak RSS of a `monodist` child process (its own, read inside it at exit)."""
    code = (
        "import resource, sys\n"
        "from monodist.cli import main\n"
        "try:\n    main(sys.argv[1:])\n"
        "except SystemExit:\n    pass\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n"
    )
    env = {**os.environ, "ORT_DISABLE_TELEMETRY": "1"}
    done = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          env=env, timeout=300, check=False)  # fmt: skip
    return float(done.stdout.strip().splitlines()[-1])


def test_memory_stays_flat_however_long_the_clip(tmp_path: Path, model: Path) -> None:
    clip = write_video(tmp_path / "long.mp4", 1500)
    common = ["--model", str(model), "--calib", str(KITTI_CALIB), "--no-frames", "-q"]
    short = peak_rss_mb_of("detect", str(clip), "--max-frames", "100", "--out",
                           str(tmp_path / "a"), *common)  # fmt: skip
    full = peak_rss_mb_of("detect", str(clip), "--out", str(tmp_path / "b"), *common)
    assert full - short < 25, (short, full)  # 15x the frames, the same memory
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss > 0


# ---------------------------------------------------------------------------------------------
# mutation fuzzing of images and videos


def _seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    frame = small_frame()
    folder = tmp_path_factory.mktemp("seeds")
    seeds = {ext: cv2.imencode(ext, frame)[1].tobytes() for ext in (".png", ".jpg", ".bmp")}
    seeds[".avi"] = write_video(folder / "clip.avi", 4).read_bytes()
    seeds[".mp4"] = write_video(folder / "clip.mp4", 4).read_bytes()
    return seeds


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    return _seeds(tmp_path_factory)


@st.composite
def mutated(draw: st.DrawFn, seeds: dict[str, bytes]) -> tuple[str, bytes]:
    ext = draw(st.sampled_from(sorted(seeds)))
    data = bytearray(seeds[ext])
    for _ in range(draw(st.integers(0, 8))):  # flip random bytes
        data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    if draw(st.booleans()):  # truncate at a random offset
        data = data[: draw(st.integers(0, len(data)))]
    return ext, bytes(data)


class _Timeout(Exception):
    pass


def _alarm(_signum: int, _frame: object) -> None:
    raise _Timeout


@settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_mutated_images_and_videos_never_raise_anything_else(
    data: st.DataObject, seeds: dict[str, bytes], tmp_path: Path
) -> None:
    ext, raw = data.draw(mutated(seeds))
    path = tmp_path / f"case{ext}"
    path.write_bytes(raw)
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(10)  # a hang fails the case
    try:
        frames = list(open_source(path))
        assert all(f.image.dtype == np.uint8 and f.image.ndim == 3 for f in frames)
    except MonodistError:
        pass
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


HEADERS = [b"", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", b"\xff\xd8", b"BM", b"II*\x00", b"MM\x00*",
           b"RIFF\x00\x00\x00\x00WEBPVP8X"]  # fmt: skip


@settings(max_examples=400, deadline=None)
@given(data=st.binary(max_size=64), prefix=st.sampled_from(HEADERS))
def test_the_header_parser_returns_a_size_or_none(data: bytes, prefix: bytes) -> None:
    size = image_size(prefix + data)
    assert size is None or (size[0] > 0 and size[1] > 0)
