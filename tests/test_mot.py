"""MOTChallenge track files: `detect --save-tracks mot` writes them, `eval --pred-tracks` scores
them as `eval --model` scores the tracker it runs itself."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from monodist.cli import app
from monodist.io.mot import read_mot
from test_pipeline import KITTI_CALIB, small_frame, write_fake_model

runner = CliRunner()


def cli(*args: object) -> object:
    return runner.invoke(app, [*map(str, args)])


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fake_model(tmp_path_factory.mktemp("model") / "fake.onnx")


def tracking_folder(root: Path, model: Path, n: int = 8) -> Path:
    """A KITTI tracking layout, sequence 0000 of `n` frames, labelled with the fake model's two
    boxes as a Car and a Van track, except that the Van changes its labelled id halfway."""
    images = root / "image_02" / "0000"
    images.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(images / f"{i:06d}.png"), small_frame())
    (root / "calib").mkdir()
    shutil.copy(KITTI_CALIB, root / "calib" / "0000.txt")
    probe = root.parent / "probe"
    assert cli("detect", images / "000000.png", "--model", model, "--calib", KITTI_CALIB,
               "--out", probe, "--no-frames", "-q").exit_code == 0  # fmt: skip
    with (probe / "detections.csv").open(newline="") as f:
        boxes = [(r["class"], [float(r[k]) for k in ("x1", "y1", "x2", "y2")])
                 for r in csv.DictReader(f)]  # fmt: skip
    lines = []
    for frame in range(n):
        for track, (cls, (x1, y1, x2, y2)) in enumerate(boxes):
            tid = track + 10 * (cls == "Van" and frame >= n // 2)
            lines.append(f"{frame} {tid} {cls} 0 0 0 {x1} {y1} {x2} {y2} 1.5 1.6 3.9 0 1.6 "
                         f"{10 + 5 * track} 0")  # fmt: skip
    (root / "label_02").mkdir()
    (root / "label_02" / "0000.txt").write_text("\n".join(lines) + "\n")
    return root


def test_mot_files_round_trip(tmp_path: Path, model: Path) -> None:
    data = tracking_folder(tmp_path / "kitti", model)
    out = tmp_path / "run"
    result = cli("detect", data / "image_02" / "0000", "--model", model, "--calib", KITTI_CALIB,
                 "--save-tracks", "mot", "--no-frames", "--out", out, "-q")  # fmt: skip
    assert result.exit_code == 0, result.output
    text = (out / "tracks" / "0000.txt").read_text().splitlines()
    first = text[0].split(",")
    # tracks are confirmed at their second frame: KITTI frame 000001, MOT frame 2 (1-based)
    assert len(first) == 10 and first[0] == "2" and first[7:] == ["-1", "-1", "-1"]
    tracks = read_mot(out / "tracks" / "0000.txt", n_frames=8)
    assert sorted(tracks) == list(range(1, 8))  # 0-based again
    ids, xyxy = tracks[3]
    assert len(set(ids.tolist())) == 2 and (xyxy[:, 2] > xyxy[:, 0]).all()
    with (out / "detections.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["frame"] == "3"]
    np.testing.assert_allclose(sorted(xyxy[:, 0]), sorted(float(r["x1"]) for r in rows), atol=0.06)


def test_eval_pred_tracks_equals_eval_model(tmp_path: Path, model: Path) -> None:
    data = tracking_folder(tmp_path / "kitti", model)
    out = tmp_path / "run"
    # eval runs its tracker on the boxes of score >= 0.25 after NMS at IoU 0.6
    assert cli("detect", data / "image_02" / "0000", "--model", model, "--calib", KITTI_CALIB,
               "--conf", "0.25", "--iou", "0.6", "--save-tracks", "mot", "--no-frames",
               "--out", out, "-q").exit_code == 0  # fmt: skip
    by_model, by_tracks = tmp_path / "model.json", tmp_path / "tracks.json"
    both = ("--data", data, "--intervals", "--json")
    assert cli("eval", *both, by_model, "--model", model, "-q").exit_code == 0
    result = cli("eval", *both, by_tracks, "--pred-tracks", out / "tracks")
    assert result.exit_code == 0, result.output
    want = json.loads(by_model.read_text())["tracking"]["vehicle"]
    got = json.loads(by_tracks.read_text())["tracking"]["vehicle"]
    assert got == want and got["idf1"] < 1  # the Van's labelled id change costs IDF1
    assert {"mota_interval", "idf1_interval"} <= set(got)  # alike by both paths (8 frames:
    # too few for an interval, None)
    assert "IDF1" in result.stdout or "idf1" in result.stdout.lower()


@pytest.mark.parametrize(
    ("content", "words"),
    [
        ("1,0,10,10,5,5,0.9,-1,-1,-1\n99,0,10,10,5,5,0.9,-1,-1,-1\n", "line 2: frame 99 does not"),
        ("1,0,10,10\n", "line 1 is not a MOT line"),
        ("1,0,10,10,nan,5,0.9,-1,-1,-1\n", "line 1: the box is not finite"),
    ],
)
def test_bad_track_files_are_one_line(
    tmp_path: Path, model: Path, content: str, words: str
) -> None:
    data = tracking_folder(tmp_path / "kitti", model)
    tracks = tmp_path / "tracks"
    tracks.mkdir()
    (tracks / "0000.txt").write_text(content)
    result = cli("eval", "--data", data, "--pred-tracks", tracks)
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and "0000.txt" in lines[0], lines
    (tracks / "0000.txt").rename(tracks / "0001.txt")
    missing = cli("eval", "--data", data, "--pred-tracks", tracks)
    assert missing.exit_code == 2 and "no track file for sequence 0000" in missing.stderr
