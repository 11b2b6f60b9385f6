"""`monodist batch`: discovery, per-folder calibration, manifest and summary, resume after a real
kill -9 and after Ctrl-C, failure reporting with bad inputs beside good ones, and the Ray engine.

The archives are made here from the repository's fixture frame (small videos and image folders);
the fake model (test_pipeline) finds the same boxes in every frame, so outputs are known and
identical between runs.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from monodist.batch.discover import Discovery, discover, find_calibration
from monodist.batch.manifest import ManifestWriter, read_manifest, write_summary
from monodist.cli import app
from monodist.errors import MonodistError
from monodist.io.sinks import CSV_HEADER
from test_pipeline import KITTI_CALIB, KITTI_PNG, small_frame, write_fake_model, write_video

runner = CliRunner()


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fake_model(tmp_path_factory.mktemp("model") / "fake.onnx")


def image_folder(folder: Path, n: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    frame = small_frame()
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:06d}.png"), np.roll(frame, 3 * i, axis=1))
    return folder


def archive(root: Path) -> Path:
    """cam_a/ (calib.txt): two clips and an image folder; cam_b/ (its own calib): one clip."""
    (root / "cam_a").mkdir(parents=True)
    shutil.copy(KITTI_CALIB, root / "cam_a" / "calib.txt")
    write_video(root / "cam_a" / "clip1.mp4", 6)
    write_video(root / "cam_a" / "clip2.avi", 4)
    image_folder(root / "cam_a" / "seq", 3)
    (root / "cam_b").mkdir()
    shutil.copy(KITTI_CALIB, root / "cam_b" / "calib.txt")
    write_video(root / "cam_b" / "drive.mp4", 5)
    (root / "cam_a" / "notes.txt").write_text("not media")
    (root / "cam_a" / ".hidden.mp4").write_bytes(b"")
    (root / ".cache").mkdir()
    (root / ".cache" / "x.mp4").write_bytes(b"")
    return root


def batch(*args: object) -> object:
    return runner.invoke(app, ["batch", *map(str, args)])


def lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def outputs(out: Path) -> dict[str, str]:
    """Relative path -> contents of every detections.csv under out."""
    return {
        p.relative_to(out).as_posix(): p.read_text() for p in sorted(out.rglob("detections.csv"))
    }


# ---------------------------------------------------------------------------------------------
# discovery and calibration


def test_discovery_is_recursive_stable_and_counts_what_it_skips(tmp_path: Path) -> None:
    root = archive(tmp_path / "archive")
    found = discover(root)
    assert [(i.rel, i.kind) for i in found.inputs] == [
        ("cam_a/clip1.mp4", "video"),
        ("cam_a/clip2.avi", "video"),
        ("cam_a/seq", "images"),
        ("cam_b/drive.mp4", "video"),
    ]
    assert len(found.inputs[2].files) == 3
    assert (found.hidden, found.other_files, found.calib_files) == (2, 1, 2)
    assert [i.rel for i in discover(root).inputs] == [i.rel for i in found.inputs]


def test_calibration_is_the_nearest_file_up_the_tree(tmp_path: Path) -> None:
    root = tmp_path / "archive"
    (root / "fleet" / "cam1" / "day1").mkdir(parents=True)
    (root / "fleet" / "cam2").mkdir(parents=True)
    shutil.copy(KITTI_CALIB, root / "fleet" / "cam1" / "calib.txt")
    (root / "intrinsics.json").write_text('{"K": [[700, 0, 155], [0, 700, 47], [0, 0, 1]]}')
    write_video(root / "fleet" / "cam1" / "day1" / "a.mp4", 2)
    write_video(root / "fleet" / "cam2" / "b.mp4", 2)
    write_video(root / "fleet" / "cam2" / "c.mp4", 2)
    (root / "fleet" / "cam2" / "c.intrinsics.json").write_text(
        (root / "intrinsics.json").read_text()
    )
    by_rel = {i.rel: i.calib for i in discover(root).inputs}
    assert by_rel["fleet/cam1/day1/a.mp4"] == (root / "fleet" / "cam1" / "calib.txt").resolve()
    assert by_rel["fleet/cam2/b.mp4"] == (root / "intrinsics.json").resolve()
    assert by_rel["fleet/cam2/c.mp4"] == root / "fleet" / "cam2" / "c.intrinsics.json"
    lonely = tmp_path / "lonely"
    lonely.mkdir()
    write_video(lonely / "x.mp4", 2)
    assert find_calibration(discover(lonely).inputs[0], lonely) is None
    # --calib wins everywhere
    assert {i.calib for i in discover(root, calib=KITTI_CALIB).inputs} == {KITTI_CALIB}


# ---------------------------------------------------------------------------------------------
# a run: outputs, manifest, summary


def test_run_writes_mirrored_outputs_manifest_and_summary(tmp_path: Path, model: Path) -> None:
    root = archive(tmp_path / "archive")
    out = tmp_path / "out"
    result = batch(root, "--out", out, "--model", model, "--workers", "2", "-q")
    assert result.exit_code == 0, result.output
    assert set(outputs(out)) == {
        "cam_a/clip1.mp4/detections.csv",
        "cam_a/clip2.avi/detections.csv",
        "cam_a/seq/detections.csv",
        "cam_b/drive.mp4/detections.csv",
    }
    with (out / "cam_a" / "clip1.mp4" / "detections.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_HEADER  # detect's columns
    assert len(rows) == 6 * 2 and {r["source"] for r in rows} == {"cam_a/clip1.mp4"}
    entries = lines(out / "manifest.jsonl")
    assert sorted(e["path"] for e in entries) == sorted(
        ["cam_a/clip1.mp4", "cam_a/clip2.avi", "cam_a/seq", "cam_b/drive.mp4"]
    )
    first = next(e for e in entries if e["path"] == "cam_a/clip1.mp4")
    assert first["status"] == "done" and first["frames"] == 6 and first["boxes"] == 12
    assert first["size"] == (root / "cam_a" / "clip1.mp4").stat().st_size
    assert first["outputs"] == ["cam_a/clip1.mp4/detections.csv"]
    assert {"mtime", "seconds", "error"} <= set(first)
    with (out / "summary.csv").open(newline="") as f:
        summary = list(csv.DictReader(f))
    assert [r["path"] for r in summary] == sorted(r["path"] for r in summary)  # discovery order
    assert all(r["status"] == "done" and float(r["closest_vehicle_m"]) > 0 for r in summary)
    assert not list(out.rglob("*.partial"))


def test_save_tracks_writes_each_inputs_mot_file(tmp_path: Path, model: Path) -> None:
    root = archive(tmp_path / "archive")
    out = tmp_path / "out"
    result = batch(root, "--out", out, "--model", model, "--save-tracks", "mot", "-q")
    assert result.exit_code == 0, result.output
    tracks = sorted(p.relative_to(out).as_posix() for p in out.rglob("tracks/*.txt"))
    assert tracks == [
        "cam_a/clip1.mp4/tracks/clip1.mp4.txt",
        "cam_a/clip2.avi/tracks/clip2.avi.txt",
        "cam_a/seq/tracks/seq.txt",
        "cam_b/drive.mp4/tracks/drive.mp4.txt",
    ]
    # the same file `detect --save-tracks mot` writes for that clip
    single = tmp_path / "single"
    args = ["detect", root / "cam_a" / "clip1.mp4", "--calib", root / "cam_a" / "calib.txt"]
    args += ["--model", model, "--out", single, "--save-tracks", "mot", "--no-frames", "-q"]
    assert runner.invoke(app, list(map(str, args))).exit_code == 0
    mot = (out / tracks[0]).read_text()
    assert mot and mot == (single / "tracks" / "clip1.txt").read_text()
    first = next(e for e in lines(out / "manifest.jsonl") if e["path"] == "cam_a/clip1.mp4")
    assert "cam_a/clip1.mp4/tracks" in first["outputs"]
    assert not list(out.rglob("*.partial"))


def test_resume_skips_done_inputs_and_redoes_changed_ones(tmp_path: Path, model: Path) -> None:
    root = archive(tmp_path / "archive")
    out = tmp_path / "out"
    assert batch(root, "--out", out, "--model", model, "--workers", "1", "-q").exit_code == 0
    refused = batch(root, "--out", out, "--model", model, "-q")
    assert refused.exit_code == 2 and "--resume" in refused.stderr
    clip = root / "cam_b" / "drive.mp4"
    os.utime(clip, (time.time() + 10, time.time() + 10))
    again = batch(root, "--out", out, "--model", model, "--workers", "1", "--resume")
    assert again.exit_code == 0
    assert "1 done, 0 failed, 3 skipped" in again.stdout
    latest = read_manifest(out)
    assert latest["cam_b/drive.mp4"]["status"] == "done"
    assert latest["cam_a/seq"]["status"] == "skipped" and latest["cam_a/seq"]["frames"] == 3


def test_an_image_folders_outputs_never_land_on_other_inputs(tmp_path: Path, model: Path) -> None:
    # a dashcam card: frames in trip/, clips in trip/Events/ (its own outputs' events/ on a
    # case-insensitive disk), frames at the root too (whose events.csv would be the run's index)
    root = tmp_path / "archive"
    image_folder(root / "trip", 3)
    image_folder(root, 2)
    shutil.copy(KITTI_CALIB, root / "calib.txt")
    (root / "trip" / "Events").mkdir()
    write_video(root / "trip" / "Events" / "clip.mp4", 3)
    image_folder(root / "trip" / "_images", 2)  # even the redirect's name is taken
    out = tmp_path / "out"
    assert batch(root, "--out", out, "--model", model, "--workers", "2", "-q").exit_code == 0
    assert sorted(outputs(out)) == [
        "_images/detections.csv",
        "trip/Events/clip.mp4/detections.csv",
        "trip/_images/detections.csv",
        "trip/_images_2/detections.csv",
    ]
    manifest = read_manifest(out)
    assert manifest["."]["outputs"][0] == "_images/detections.csv"
    assert manifest["trip"]["outputs"][0] == "trip/_images_2/detections.csv"
    image_folder(root / "trip", 4)  # one more frame: trip is redone, the clip skipped
    again = batch(root, "--out", out, "--model", model, "--workers", "1", "--resume", "-q")
    assert again.exit_code == 0
    assert read_manifest(out)["trip/Events/clip.mp4"]["status"] == "skipped"
    assert (out / "trip" / "Events" / "clip.mp4" / "detections.csv").is_file()


def test_resume_with_other_settings_is_refused(tmp_path: Path, model: Path) -> None:
    root = archive(tmp_path / "archive")
    out = tmp_path / "out"
    assert batch(root, "--out", out, "--model", model, "--workers", "1", "-q").exit_code == 0
    before = (out / "manifest.jsonl").read_text()
    refused = batch(root, "--out", out, "--model", model, "--resume", "--distance", "pinhole")
    assert refused.exit_code == 2
    assert "other settings" in refused.stderr and "fused -> pinhole" in refused.stderr
    assert (out / "manifest.jsonl").read_text() == before  # nothing added or rewritten
    same = batch(root, "--out", out, "--model", model, "--resume", "--threads", "2", "-q")
    assert same.exit_code == 0  # threads change the speed, not the outputs


# ---------------------------------------------------------------------------------------------
# crash safety: a real kill -9 and a real Ctrl-C, then --resume, against a clean run


def big_archive(root: Path, n: int = 12) -> Path:
    root.mkdir(parents=True)
    shutil.copy(KITTI_CALIB, root / "calib.txt")
    frame = cv2.imread(str(KITTI_PNG))
    for k in range(n):
        path = root / f"clip{k:02d}.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (1242, 375))
        for i in range(25):
            writer.write(np.roll(frame, 7 * i + k, axis=1))
        writer.release()
    return root


def _default_sigint() -> None:
    # A shell without job control starts background jobs with SIGINT ignored, and Python keeps
    # an inherited SIG_IGN (no KeyboardInterrupt): give the run the terminal's default.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_batch(root: Path, out: Path, model: Path, *extra: str) -> subprocess.Popen:
    command = [sys.executable, "-m", "monodist", "batch", str(root), "--out", str(out)]
    command += ["--model", str(model), "--workers", "1", "--threads", "1", "-q", *extra]
    return subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
    )


def wait_for_lines(out: Path, n: int, process: subprocess.Popen, timeout: float = 60) -> None:
    manifest = out / "manifest.jsonl"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if manifest.is_file() and manifest.read_text().count("\n") >= n:
            return
        assert process.poll() is None, "the run ended before it could be interrupted"
        time.sleep(0.01)
    raise AssertionError("no progress")


@pytest.mark.parametrize("how", ["kill -9", "ctrl-c"])
def test_resume_after_a_real_interruption_equals_a_clean_run(
    tmp_path: Path, model: Path, how: str
) -> None:
    root = big_archive(tmp_path / "archive")
    clean = tmp_path / "clean"
    assert start_batch(root, clean, model).wait(timeout=300) == 0

    out = tmp_path / "out"
    process = start_batch(root, out, model)
    wait_for_lines(out, 2, process)
    if how == "kill -9":
        process.kill()
        assert process.wait(timeout=30) == -signal.SIGKILL
    else:
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=60) == 130
    done_before = len(lines(out / "manifest.jsonl"))
    assert 2 <= done_before < 12  # really interrupted mid-run

    resumed = start_batch(root, out, model, "--resume")
    assert resumed.wait(timeout=300) == 0, resumed.stderr.read()
    entries = lines(out / "manifest.jsonl")
    redone = [e for e in entries[done_before:] if e["status"] == "done"]
    assert len(redone) == 12 - done_before  # exactly the unfinished inputs
    assert outputs(out) == outputs(clean)
    assert not list(out.rglob("*.partial"))
    with (out / "summary.csv").open(newline="") as f:
        assert len(list(csv.DictReader(f))) == 12


def test_a_line_cut_by_a_kill_is_dropped(tmp_path: Path) -> None:
    (tmp_path / "manifest.jsonl").write_text('{"path": "a", "status": "done"}\n{"path": "b", "st')
    assert set(read_manifest(tmp_path)) == {"a"}
    with ManifestWriter(tmp_path) as writer:
        writer.append({"path": "c", "status": "done"})
    assert [e["path"] for e in lines(tmp_path / "manifest.jsonl")] == ["a", "c"]


# ---------------------------------------------------------------------------------------------
# bad input: each one failed with a reason, the good ones beside it done in full


def test_bad_inputs_fail_one_by_one(tmp_path: Path, model: Path) -> None:
    root = tmp_path / "archive"
    root.mkdir()
    shutil.copy(KITTI_CALIB, root / "calib.txt")
    write_video(root / "good.mp4", 5)
    image_folder(root / "good_seq", 2)
    (root / "empty.mp4").write_bytes(b"")
    (root / "text.mp4").write_text("this is not a video\n" * 50)
    full = write_video(tmp_path / "full.mp4", 30).read_bytes()
    (root / "truncated.mp4").write_bytes(full[: len(full) // 2])
    (root / "noise").mkdir()
    (root / "noise" / "000000.png").write_bytes(np.random.default_rng(0).bytes(3000))
    (root / "nothing").mkdir()
    (root / "nothing" / "readme.txt").write_text("no media here")
    (root / "uncalibrated").mkdir()
    write_video(root / "uncalibrated" / "x.mp4", 2)
    (root / "uncalibrated" / "intrinsics.json").write_text("{broken")

    out = tmp_path / "out"
    result = batch(root, "--out", out, "--model", model, "--workers", "2")
    assert result.exit_code == 1, result.output
    latest = read_manifest(out)
    assert latest["good.mp4"]["status"] == "done" and latest["good.mp4"]["frames"] == 5
    assert latest["good_seq"]["status"] == "done" and latest["good_seq"]["frames"] == 2
    failed = {rel: e["error"] for rel, e in latest.items() if e["status"] == "failed"}
    assert set(failed) == {
        "empty.mp4", "text.mp4", "truncated.mp4", "noise", "nothing", "uncalibrated/x.mp4"
    }  # fmt: skip
    assert "empty" in failed["empty.mp4"]
    assert "no images or videos" in failed["nothing"]
    assert "000000.png" in failed["noise"]
    assert "intrinsics.json" in failed["uncalibrated/x.mp4"]
    for reason in failed.values():
        assert reason and "\n" not in reason and "Traceback" not in reason
    table = result.stderr
    assert "reason" in table and all(rel in table for rel in failed)
    assert "2 done, 6 failed" in result.stdout
    assert len(outputs(out)) == 2  # no CSV for a failed input


def test_no_calibration_anywhere(tmp_path: Path, model: Path) -> None:
    root = tmp_path / "archive"
    root.mkdir()
    write_video(root / "a.mp4", 2)
    result = batch(root, "--out", tmp_path / "out", "--model", model, "--workers", "1")
    assert result.exit_code == 1
    assert "no calibration" in read_manifest(tmp_path / "out")["a.mp4"]["error"]


def test_bad_arguments_are_one_line_errors(tmp_path: Path, model: Path) -> None:
    missing = batch(tmp_path / "nope", "--out", tmp_path / "out", "--model", model)
    assert missing.exit_code == 2 and "archive folder not found" in missing.stderr
    (tmp_path / "a").mkdir()
    inside = batch(tmp_path / "a", "--out", tmp_path / "a" / "out", "--model", model)
    assert inside.exit_code == 2 and "inside the archive" in inside.stderr
    bad_calib = tmp_path / "bad.txt"
    bad_calib.write_text("nothing")
    result = batch(tmp_path / "a", "--out", tmp_path / "o", "--model", model, "--calib", bad_calib)
    assert result.exit_code == 2 and "bad.txt" in result.stderr
    # A broken distance regressor fails once, in the parent, before any worker starts.
    bad_model = tmp_path / "regressor.onnx"
    bad_model.write_bytes(b"\x00" * 16)
    result = batch(
        tmp_path / "a", "--out", tmp_path / "o", "--model", model, "--distance-model", bad_model
    )
    assert result.exit_code == 2 and "regressor.onnx" in result.stderr
    # So do a file that is no detector and a class the model does not have.
    result = batch(tmp_path / "a", "--out", tmp_path / "o", "--model", bad_model)
    assert result.exit_code == 2 and "regressor.onnx" in result.stderr
    result = batch(tmp_path / "a", "--out", tmp_path / "o", "--model", model, "--classes", "boat")
    assert result.exit_code == 2 and "boat" in result.stderr
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------
# Ray


def test_ray_engine_equals_the_local_engine(tmp_path: Path, model: Path) -> None:
    pytest.importorskip("ray")
    root = archive(tmp_path / "archive")
    local, ray_out = tmp_path / "local", tmp_path / "ray"
    args = ("--model", model, "--workers", "2", "--threads", "1", "-q")
    assert batch(root, "--out", local, *args).exit_code == 0
    result = batch(root, "--out", ray_out, "--engine", "ray", *args)
    assert result.exit_code == 0, result.output
    assert outputs(ray_out) == outputs(local) and len(outputs(local)) == 4

    def strip(entry: dict) -> dict:
        return {k: v for k, v in entry.items() if k != "seconds"}

    assert {k: strip(v) for k, v in read_manifest(ray_out).items()} == {
        k: strip(v) for k, v in read_manifest(local).items()
    }


def test_ray_that_cannot_start_is_one_line(
    tmp_path: Path, model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ray = pytest.importorskip("ray")

    def init(**kwargs: object) -> None:  # what an overloaded machine's raylet gives
        raise ray.exceptions.RaySystemError("The current node timed out during startup.\nmore")

    monkeypatch.setattr(ray, "init", init)
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    out = tmp_path / "out"
    args = ("--out", out, "--engine", "ray", "--model", model, "-q")
    result = batch(archive(tmp_path / "archive"), *args)
    assert result.exit_code == 2, result.output
    assert result.output.strip().splitlines() == [
        "error: --engine ray: could not start a local Ray instance: "
        "System error: The current node timed out during startup."
    ]
    assert not read_manifest(out)  # nothing recorded as done


def test_summary_counts_warning_onsets_and_the_lowest_ttc() -> None:
    from monodist.batch.task import _Stats
    from monodist.detections import Detections
    from monodist.io.sinks import FrameResult

    stats = _Stats(report=None)
    # track 1: none, caution, danger, none, caution -> 2 onsets; track 2 (not in path) never
    levels = [0, 1, 2, 0, 1]
    ttcs = [np.nan, 3.5, 1.7, np.nan, 3.9]
    for level, ttc in zip(levels, ttcs, strict=True):
        dets = Detections(
            np.array([[0, 0, 10, 10], [20, 0, 30, 10]], np.float32), np.array([0.9, 0.9]),
            np.array([0, 0]), ("car",), depth_m=np.array([12.0, 8.0]),
        ).with_data(
            track_id=np.array([1, 2]), warning=np.array([level, 0]),
            ttc_s=np.array([ttc, 0.5]), in_path=np.array([True, False]),
        )  # fmt: skip
        stats.write(FrameResult(None, "s", None, dets))  # type: ignore[arg-type]
    assert stats.warnings == 2
    assert stats.min_ttc == pytest.approx(1.7)  # the out-of-path 0.5 s does not count
    assert stats.closest == 8.0


# ---------------------------------------------------------------------------------------------
# hostile archives: link loops, links out of the root, unreadable folders, odd names


def discover_within(root: Path, seconds: float = 60.0) -> Discovery:
    """discover(root) in a thread, so that a walk that never ends fails the test, not hangs it."""
    result: dict[str, Discovery] = {}
    walker = threading.Thread(target=lambda: result.update(found=discover(root)), daemon=True)
    walker.start()
    walker.join(seconds)
    assert not walker.is_alive(), "discover did not finish: it followed a link loop"
    return result["found"]


def test_symbolic_links_are_not_followed(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = tmp_path / "archive"
    image_folder(root / "cam_a" / "seq", 2)
    shutil.copy(KITTI_CALIB, root / "cam_a" / "calib.txt")
    outside = tmp_path / "outside"
    write_video(image_folder(outside, 1) / "x.mp4", 2)
    (root / "cam_a" / "loop").symlink_to(root)  # a loop back to the root
    (root / "cam_a" / "seq" / "up").symlink_to("..")  # a loop to the parent
    (root / "cam_a" / "self").symlink_to("self")  # a link to itself (ELOOP)
    (root / "elsewhere").symlink_to(outside)  # out of the root
    (root / "cam_a" / "clip.mp4").symlink_to(outside / "x.mp4")  # a video out of the root
    (root / "broken.mp4").symlink_to(tmp_path / "missing.mp4")
    (root / "links_only").mkdir()
    (root / "links_only" / "seq").symlink_to(root / "cam_a" / "seq")  # an input twice
    (root / "cam_b").mkdir()
    write_video(root / "cam_b" / "d.mp4", 2)
    (root / "cam_b" / "calib.txt").symlink_to(root / "cam_a" / "calib.txt")  # one shared file
    with caplog.at_level(logging.WARNING, logger="monodist.batch.discover"):
        found = discover_within(root)
    assert [(i.rel, i.kind) for i in found.inputs] == [
        ("cam_a/seq", "images"),
        ("cam_b/d.mp4", "video"),
    ]  # nothing from outside, nothing twice; a folder of links is not an empty input
    assert len(found.inputs[0].files) == 2
    assert (found.symlinks, found.calib_files) == (7, 2)
    assert found.inputs[1].calib == (root / "cam_b").resolve() / "calib.txt"  # links may
    assert "7 symbolic links (not followed)" in found.line()
    [record] = caplog.records
    assert "skipped 7 symbolic links (batch does not follow links" in record.getMessage()


def test_the_root_itself_may_be_a_link(tmp_path: Path) -> None:
    real = archive(tmp_path / "archive")
    link = tmp_path / "link"
    link.symlink_to(real)
    found = discover_within(link)
    assert [i.rel for i in found.inputs] == [i.rel for i in discover(real).inputs]
    assert found.symlinks == 0
    assert found.inputs[0].calib == (real / "cam_a" / "calib.txt").resolve()


def _unreadable_archive(root: Path) -> Path:
    for cam in ("a", "b", "c"):
        (root / f"cam_{cam}").mkdir(parents=True)
        write_video(root / f"cam_{cam}" / f"{cam}.mp4", 2)
    return root / "cam_b"


def _check_unreadable(found: Discovery, caplog: pytest.LogCaptureFixture) -> None:
    assert [i.rel for i in found.inputs] == ["cam_a/a.mp4", "cam_c/c.mp4"]  # the rest goes on
    assert found.unreadable == [("cam_b", "Permission denied")]
    assert "; 1 unreadable folder (cam_b: Permission denied)" in found.line()
    assert any("cam_b: cannot read this folder" in r.getMessage() for r in caplog.records)


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root reads any folder")
def test_an_unreadable_folder_is_reported_not_fatal(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    locked = _unreadable_archive(tmp_path / "archive")
    locked.chmod(0)
    try:
        with caplog.at_level(logging.WARNING, logger="monodist.batch.discover"):
            found = discover_within(tmp_path / "archive")
    finally:
        locked.chmod(0o755)
    _check_unreadable(found, caplog)


def test_an_unreadable_folder_is_reported_not_fatal_even_as_root(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Root reads a chmod 000 folder, so the listing is made to fail as it would for a user."""
    locked = _unreadable_archive(tmp_path / "archive")
    real_scandir = os.scandir

    def scandir(path: str | os.PathLike[str]) -> object:
        if Path(path) == locked:
            raise PermissionError(13, "Permission denied", str(path))
        return real_scandir(path)

    monkeypatch.setattr("monodist.batch.discover.os.scandir", scandir)
    with caplog.at_level(logging.WARNING, logger="monodist.batch.discover"):
        found = discover_within(tmp_path / "archive")
    _check_unreadable(found, caplog)
    locked = tmp_path / "archive"  # an unreadable root is the one fatal case
    with pytest.raises(
        MonodistError, match=r"cannot read the archive folder \(Permission denied\)"
    ):
        discover(locked)


def test_names_that_are_not_utf8_are_walked_and_summarised(tmp_path: Path) -> None:
    root = tmp_path / "archive"
    (root / "cam").mkdir(parents=True)
    write_video(root / "cam" / "a.mp4", 2)
    odd = os.fsdecode(b"caf\xe9.mp4")  # a lone surrogate stands for the byte 0xE9
    os.rename(root / "cam" / "a.mp4", root / "cam" / odd)
    [item] = discover_within(root).inputs
    assert item.rel == f"cam/{odd}" and item.kind == "video"
    entry = {"path": item.rel, "status": "failed", "error": f"{odd}: cannot open video"}
    summary = write_summary(tmp_path, [entry]).read_text(encoding="utf-8")
    assert "caf\\udce9.mp4" in summary


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ('{"path": "a"}', "status is not one of done, partial, failed, skipped"),
        ('{"path": "a", "status": "finished"}', "status is not one of"),
        ('{"path": 3, "status": "done"}', "no path"),
        ('["a", "done"]', "not a JSON object"),
        ('{"path": "a", "status": "done", "seconds": "fast"}', "seconds should be number"),
        ('{"path": "a", "status": "done", "seconds": NaN}', "seconds should be number"),
        ('{"path": "a", "status": "done", "frames": true}', "frames should be int"),
        ('{"path": "a", "status": "done", "size": 1e300}', "size should be int or null"),
        ('{"path": "a", "status": "done", "warnings": "x"}', "warnings should be list[str]"),
        ('{"path": "a", "status": "done", "frames": ' + "9" * 5000 + "}", "not JSON"),
        ('{"path": "\\ud800", "status": "done"}', "a lone surrogate in its text"),
        ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ],
)
def test_manifest_lines_are_checked(tmp_path: Path, line: str, reason: str) -> None:
    """--resume trusts the entries it reads (a skipped input's line goes into the summary), so
    a line that is not what the runner writes is an error naming the line."""
    (tmp_path / "manifest.jsonl").write_text(f'{line}\n{{"path": "b", "status": "done"}}\n')
    with pytest.raises(MonodistError) as info:
        read_manifest(tmp_path)
    assert str(info.value).startswith(
        f"{tmp_path / 'manifest.jsonl'}: line 1 is not a manifest entry ({reason}"
    )


def test_manifest_lines_end_at_newlines_only(tmp_path: Path) -> None:
    odd = "cam/a\u2028b\x85c.mp4"  # str.splitlines would cut the line at both
    good = {"path": odd, "status": "partial", "skipped_frames": 1, "skipped": ["x.png"]}
    (tmp_path / "manifest.jsonl").write_text(json.dumps(good, ensure_ascii=False) + "\n")
    assert read_manifest(tmp_path) == {odd: good}
    write_summary(tmp_path, read_manifest(tmp_path).values())


def test_calibration_lookup_survives_a_folder_that_cannot_be_searched(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A folder with r but not x: it lists, but stat inside fails (PermissionError, not False)."""
    root = tmp_path / "archive"
    (root / "cam").mkdir(parents=True)
    write_video(root / "cam" / "a.mp4", 2)
    shutil.copy(KITTI_CALIB, root / "calib.txt")
    real_is_file = Path.is_file

    def is_file(self: Path) -> bool:
        if self.parent.name == "cam":
            raise PermissionError(13, "Permission denied", str(self))
        return real_is_file(self)

    monkeypatch.setattr(Path, "is_file", is_file)
    [item] = discover(root).inputs
    assert item.calib == root.resolve() / "calib.txt"


def test_batch_runs_on_the_openvino_plugin_or_says_why_not(
    tmp_path: Path, model: Path, openvino_unavailable: Exception | None
) -> None:
    root = tmp_path / "root"
    image_folder(root / "seq", 2)
    shutil.copy(KITTI_CALIB, root / "calib.txt")
    if openvino_unavailable is not None:  # not installed, or a CPU the plugin does not serve
        result = batch(root, "--out", tmp_path / "out", "--model", model, "--device", "openvino")
        assert result.exit_code == 2 and str(openvino_unavailable) in result.output
        return
    out = tmp_path / "out"
    args = ("--model", model, "--workers", "1", "-q")
    assert batch(root, "--out", out, "--device", "openvino", *args).exit_code == 0
    assert batch(root, "--out", tmp_path / "cpu", "--device", "cpu", *args).exit_code == 0
    (ov,), (cpu,) = outputs(out).values(), outputs(tmp_path / "cpu").values()
    assert ov.splitlines()[0] == cpu.splitlines()[0] and len(ov.splitlines()) == len(
        cpu.splitlines()
    )
