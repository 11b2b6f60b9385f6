"""Finding the inputs of an archive and the calibration of each.

An input is a video file (mp4, avi, mov, mkv and the other VIDEO_SUFFIXES) or an image sequence:
the images directly inside one folder, played in natural order. The walk is recursive and sorted,
so the order is stable across runs and machines. Hidden files and folders (a leading dot) are
skipped and counted, so are files that are neither media nor calibration. A leaf folder (no
subfolders) without any media is an input too, one that fails with that reason: a camera folder
that came out empty is something a user wants to hear about.

Calibration per input, first match wins: `--calib FILE` for all; a video's own
`<stem>.intrinsics.json` beside it; else the nearest `calib.txt`, `intrinsics.json`,
`intrinsics.yaml` or `intrinsics.yml` in the input's folder or one of its parents up to the root
(a fleet keeps one per camera folder).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

from monodist.errors import MonodistError
from monodist.io.sources import IMAGE_SUFFIXES, VIDEO_SUFFIXES, natural_key

CALIB_NAMES: tuple[str, ...] = ("calib.txt", "intrinsics.json", "intrinsics.yaml", "intrinsics.yml")


@dataclass(frozen=True)
class BatchInput:
    """One unit of work. rel: its path relative to the root, with "/" ("." for the root);
    kind: "video", "images" or "empty"; files: the media files (one for a video)."""

    rel: str
    kind: str
    path: Path
    files: tuple[Path, ...]
    calib: Path | None = None

    def fingerprint(self) -> tuple[int, float]:
        """(total bytes, latest mtime) of its files: an input that changed is redone by --resume."""
        size, mtime = 0, 0.0
        for f in self.files:
            st = f.stat()
            size += st.st_size
            mtime = max(mtime, st.st_mtime)
        return size, mtime


@dataclass
class Discovery:
    """The inputs found, in order, and what the walk skipped."""

    inputs: list[BatchInput] = field(default_factory=list)
    hidden: int = 0  # hidden files and folders
    other_files: int = 0  # neither media nor calibration
    calib_files: int = 0

    def line(self) -> str:
        kinds = {k: sum(i.kind == k for i in self.inputs) for k in ("video", "images", "empty")}
        text = (
            f"{len(self.inputs)} inputs ({kinds['video']} videos, {kinds['images']} image sequences"
        )
        text += f", {kinds['empty']} folders without media)" if kinds["empty"] else ")"
        return (
            f"{text}; skipped {self.hidden} hidden, {self.other_files} other files, "
            f"{self.calib_files} calibration files"
        )


def _rel(path: Path, root: Path) -> str:
    rel = path.relative_to(root).as_posix()
    return rel or "."


def discover(root: Path, calib: Path | None = None) -> Discovery:
    """Walk `root`; every input gets its calibration file (None where none is found)."""
    root = Path(root)
    if not root.is_dir():
        raise MonodistError("archive folder not found", path=root)
    found = Discovery()
    # os.walk with sorted, filtered dirnames: deterministic and never enters hidden folders
    for folder, dirnames, filenames in os.walk(root):
        here = Path(folder)
        visible_dirs = sorted(d for d in dirnames if not d.startswith("."))
        found.hidden += len(dirnames) - len(visible_dirs)
        dirnames[:] = visible_dirs
        images, videos = [], []
        for name in sorted(filenames):
            suffix = Path(name).suffix.lower()
            if name.startswith("."):
                found.hidden += 1
            elif suffix in VIDEO_SUFFIXES:
                videos.append(here / name)
            elif suffix in IMAGE_SUFFIXES:
                images.append(here / name)
            elif name in CALIB_NAMES or name.endswith(".intrinsics.json"):
                found.calib_files += 1
            else:
                found.other_files += 1
        if images:
            found.inputs.append(BatchInput(_rel(here, root), "images", here, _natural(images)))
        for video in videos:
            found.inputs.append(BatchInput(_rel(video, root), "video", video, (video,)))
        if not images and not videos and not visible_dirs:
            found.inputs.append(BatchInput(_rel(here, root), "empty", here, ()))
    found.inputs.sort(key=lambda i: i.rel)
    found.inputs = [_with_calib(i, root, calib) for i in found.inputs]
    return found


def _natural(files: list[Path]) -> tuple[Path, ...]:
    return tuple(sorted(files, key=natural_key))


def _with_calib(item: BatchInput, root: Path, calib: Path | None) -> BatchInput:
    return replace(item, calib=calib if calib is not None else find_calibration(item, root))


def find_calibration(item: BatchInput, root: Path) -> Path | None:
    """The calibration file of an input: see the module docstring for the search order."""
    if item.kind == "video":
        own = item.path.with_name(item.path.stem + ".intrinsics.json")
        if own.is_file():
            return own
        folder = item.path.parent
    else:
        folder = item.path
    root = root.resolve()
    folder = folder.resolve()
    while True:
        for name in CALIB_NAMES:
            candidate = folder / name
            if candidate.is_file():
                return candidate
        if folder == root or folder.parent == folder:
            return None
        folder = folder.parent
