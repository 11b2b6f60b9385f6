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

Symbolic links are not followed, neither to folders nor to media files: they are skipped,
counted and reported in one warning. Following them would let a link loop (cam/loop -> ..)
walk forever, a link out of the root pull in files the archive does not hold (or all of /),
and a link inside the root process an input twice under two names. A whole archive that lives
behind a link is fine: the root itself may be a link. Calibration files are the exception: a
`calib.txt` may be a link (one file shared by many camera folders), since reading one file
cannot recurse.

A folder that cannot be read (no permission, an I/O error) does not stop the walk: it is left
out, logged as a warning and recorded in `Discovery.unreadable`, and the rest goes on. Only an
unreadable root is an error. The walk is iterative (no recursion limit on deep trees).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

from monodist.errors import MonodistError
from monodist.io.sources import IMAGE_SUFFIXES, VIDEO_SUFFIXES, natural_key
from monodist.names import printable

_log = logging.getLogger(__name__)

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
    """The inputs found, in order, and what the walk skipped.

    symlinks: links skipped (not followed); unreadable: (rel, reason) of each folder that could
    not be listed, whose contents are therefore not among the inputs.
    """

    inputs: list[BatchInput] = field(default_factory=list)
    hidden: int = 0  # hidden files and folders
    other_files: int = 0  # neither media nor calibration
    calib_files: int = 0
    symlinks: int = 0
    unreadable: list[tuple[str, str]] = field(default_factory=list)

    def line(self) -> str:
        kinds = {k: sum(i.kind == k for i in self.inputs) for k in ("video", "images", "empty")}
        text = (
            f"{len(self.inputs)} inputs ({kinds['video']} videos, {kinds['images']} image sequences"
        )
        text += f", {kinds['empty']} folders without media)" if kinds["empty"] else ")"
        text += (
            f"; skipped {self.hidden} hidden, {self.other_files} other files, "
            f"{self.calib_files} calibration files"
        )
        if self.symlinks:
            text += f", {self.symlinks} symbolic links (not followed)"
        if self.unreadable:
            rel, reason = self.unreadable[0]
            more = f" and {len(self.unreadable) - 1} more" if len(self.unreadable) > 1 else ""
            n = len(self.unreadable)
            text += (
                f"; {n} unreadable folder{'s' if n > 1 else ''} ({printable(rel)}: {reason}{more})"
            )
        return text


def _rel(path: Path, root: Path) -> str:
    rel = path.relative_to(root).as_posix()
    return rel or "."


@dataclass
class _Listing:
    """The entries of one folder that matter to the walk, each list sorted by name."""

    folders: list[Path] = field(default_factory=list)
    images: list[Path] = field(default_factory=list)
    videos: list[Path] = field(default_factory=list)
    links: list[Path] = field(default_factory=list)


def discover(root: Path, calib: Path | None = None) -> Discovery:
    """Walk `root`; every input gets its calibration file (None where none is found).

    An unreadable root is a MonodistError; unreadable folders below it are recorded in the
    result (and logged), symbolic links skipped (see the module docstring).
    """
    root = Path(root)
    if not root.is_dir():
        what = "is a file, not an archive folder" if root.exists() else "archive folder not found"
        raise MonodistError(what, path=root)
    found = Discovery()
    first_link: Path | None = None
    stack = [root]  # depth first, in name order; the inputs are sorted at the end anyway
    while stack:
        here = stack.pop()
        try:
            listing = _list_folder(here, found)
        except OSError as error:
            reason = error.strerror or type(error).__name__
            if here == root:
                raise MonodistError(f"cannot read the archive folder ({reason})", root) from None
            found.unreadable.append((_rel(here, root), reason))
            _log.warning(
                "%s: cannot read this folder (%s); its inputs are left out", printable(here), reason
            )
            continue
        stack.extend(reversed(listing.folders))
        first_link = first_link or next(iter(listing.links), None)
        _add_inputs(found, here, root, listing)
    if first_link is not None:
        _log.warning(
            "%s: skipped %d symbolic links (batch does not follow links; first: %s)",
            printable(root),
            found.symlinks,
            printable(_rel(first_link, root)),
        )
    found.inputs.sort(key=lambda i: i.rel)
    found.inputs = [_with_calib(i, root, calib) for i in found.inputs]
    return found


def _list_folder(folder: Path, found: Discovery) -> _Listing:
    """Sort one folder's entries into subfolders, media and links; count what is skipped.

    Raises OSError when the folder cannot be listed. Only `DirEntry` type checks that do not
    follow links are used, so a link is never entered, even to ask what it points to.
    """
    with os.scandir(folder) as it:
        entries = sorted(it, key=lambda e: e.name)
    listing = _Listing()
    for entry in entries:
        name, path = entry.name, folder / entry.name
        suffix = Path(name).suffix.lower()
        if name.startswith("."):
            found.hidden += 1
        elif entry.is_symlink() and not _is_calib_name(name):  # a calib link is read, see above
            found.symlinks += 1
            listing.links.append(path)
        elif _is_dir(entry):
            listing.folders.append(path)
        elif _is_calib_name(name):
            found.calib_files += 1
        elif suffix in VIDEO_SUFFIXES:
            listing.videos.append(path)
        elif suffix in IMAGE_SUFFIXES:
            listing.images.append(path)
        else:
            found.other_files += 1
    return listing


def _is_calib_name(name: str) -> bool:
    return name in CALIB_NAMES or name.endswith(".intrinsics.json")


def _is_dir(entry: os.DirEntry) -> bool:
    try:
        return entry.is_dir(follow_symlinks=False)
    except OSError:  # cannot even be stat'ed: not a folder the walk can enter
        return False


def _add_inputs(found: Discovery, here: Path, root: Path, listing: _Listing) -> None:
    """The inputs of one folder: its image sequence, its videos, or itself when it is an empty
    leaf (no media, no subfolders, and no skipped links, which the warning already names)."""
    if listing.images:
        found.inputs.append(BatchInput(_rel(here, root), "images", here, _natural(listing.images)))
    for video in listing.videos:
        found.inputs.append(BatchInput(_rel(video, root), "video", video, (video,)))
    if not (listing.images or listing.videos or listing.folders or listing.links):
        found.inputs.append(BatchInput(_rel(here, root), "empty", here, ()))


def _natural(files: list[Path]) -> tuple[Path, ...]:
    return tuple(sorted(files, key=natural_key))


def _with_calib(item: BatchInput, root: Path, calib: Path | None) -> BatchInput:
    return replace(item, calib=calib if calib is not None else find_calibration(item, root))


def find_calibration(item: BatchInput, root: Path) -> Path | None:
    """The calibration file of an input: see the module docstring for the search order."""
    if item.kind == "video":
        own = item.path.with_name(item.path.stem + ".intrinsics.json")
        if _is_file(own):
            return own
        folder = item.path.parent
    else:
        folder = item.path
    root = root.resolve()
    folder = folder.resolve()
    while True:
        for name in CALIB_NAMES:
            candidate = folder / name
            if _is_file(candidate):
                return candidate
        if folder == root or folder.parent == folder:
            return None
        folder = folder.parent


def _is_file(path: Path) -> bool:
    """Path.is_file that says False, not PermissionError, in a folder that cannot be searched
    (and False for a link loop)."""
    try:
        return path.is_file()
    except OSError:
        return False
