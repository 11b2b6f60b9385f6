"""MOTChallenge track files: `detect --save-tracks mot` writes them, `eval --pred-tracks` reads
them (monodist's, or any tracker's) and scores them on KITTI tracking labels.

One file per video or image sequence, one line per tracked box:

    frame,id,x,y,w,h,conf,-1,-1,-1

frame: 1-based (the source's frame index + 1, so a KITTI sequence's frame 000000 is 1); id: the
track id; x, y, w, h: the box's top-left corner and size in pixels; conf: the detection score;
the last three (world coordinates in MOT's 3D variant) are -1. MOT files carry no class: every
tracked box of every class is written, and `eval --pred-tracks` scores a file against the
labelled vehicles (Car, Van, Truck) as one class; to score vehicles alone, run detect with
`--classes car,van,truck,bus`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np

from monodist.errors import MonodistError, writing
from monodist.io.sinks import FrameResult, Sink

if TYPE_CHECKING:
    from monodist.io.sources import FrameSource

# frame -> (track ids (N,), boxes (N, 4) xyxy)
Tracks = dict[int, tuple[np.ndarray, np.ndarray]]


class MotSink(Sink):
    """OUT/tracks/<stem>.txt per tracked source (videos and image sequences), flushed per frame.

    A source that is not tracked (a single image, a folder of stills) gets no file.
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._stem = ""
        self._file: TextIO | None = None
        self._paths: list[Path] = []

    def begin_source(self, source: FrameSource, stem: str) -> None:
        self.end_source()
        self._stem = stem

    def write(self, result: FrameResult) -> None:
        dets = result.detections
        if "track_id" not in dets.data:  # not tracked
            return
        rows = []
        for i in np.flatnonzero(dets.data["track_id"] >= 0):
            x1, y1, x2, y2 = (float(v) for v in dets.xyxy[i])
            rows.append(
                f"{result.frame.index + 1},{int(dets.data['track_id'][i])},{x1:.2f},{y1:.2f},"
                f"{x2 - x1:.2f},{y2 - y1:.2f},{float(dets.score[i]):.4f},-1,-1,-1\n"
            )
        path = self.root / f"{self._stem}.txt"
        with writing(path):
            if self._file is None:
                self.root.mkdir(parents=True, exist_ok=True)
                self._file = path.open("w", encoding="utf-8")
                self._paths.append(path)
            self._file.write("".join(rows))  # a frame's lines in one write
            self._file.flush()

    def end_source(self) -> None:
        if self._file is not None:
            file, self._file = self._file, None
            file.close()

    def close(self) -> None:
        self.end_source()

    def outputs(self) -> list[Path]:
        return [self.root] if self._paths else []


def read_mot(path: Path, n_frames: int | None = None) -> Tracks:
    """A MOT file as {0-based frame: (ids, xyxy)}; MonodistError naming the line for a line
    that does not parse, a frame below 1 or (with `n_frames`) beyond the sequence."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise MonodistError(f"cannot read track file ({error})", path=path) from None
    rows: dict[int, list[tuple[int, float, float, float, float]]] = {}
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        fields = line.split(",")
        try:
            if len(fields) < 6:
                raise ValueError
            frame, track = int(fields[0]), int(fields[1])
            x, y, w, h = (float(v) for v in fields[2:6])
        except ValueError:
            raise MonodistError(
                f"line {number} is not a MOT line (frame,id,x,y,w,h,conf,...)", path=path
            ) from None
        if not all(math.isfinite(v) for v in (x, y, w, h)) or w < 0 or h < 0:
            raise MonodistError(f"line {number}: the box is not finite and positive", path=path)
        if frame < 1 or (n_frames is not None and frame > n_frames):
            limit = "" if n_frames is None else f" (the sequence has frames 1 to {n_frames})"
            raise MonodistError(f"line {number}: frame {frame} does not exist{limit}", path=path)
        rows.setdefault(frame - 1, []).append((track, x, y, x + w, y + h))
    return {
        frame: (np.array([r[0] for r in found], np.int64),
                np.array([r[1:] for r in found], np.float32).reshape(-1, 4))
        for frame, found in rows.items()
    }  # fmt: skip


def mot_files(folder: Path, sequences: list[str]) -> dict[str, Path]:
    """seq -> `folder/<seq>.txt` for every labelled sequence; MonodistError when one is missing
    or a file names no labelled sequence."""
    if not folder.is_dir():
        raise MonodistError("track folder not found", path=folder)
    files = {seq: folder / f"{seq}.txt" for seq in sequences}
    missing = [seq for seq, path in files.items() if not path.is_file()]
    if missing:
        raise MonodistError(f"no track file for sequence {missing[0]} ({missing[0]}.txt)", folder)
    extra = sorted(p.name for p in folder.glob("*.txt") if p.stem not in files)
    if extra:
        raise MonodistError(f"{extra[0]} names no labelled sequence", path=folder)
    return files
