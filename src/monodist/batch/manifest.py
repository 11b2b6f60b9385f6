"""DIR/manifest.jsonl and DIR/summary.csv: what a batch run did, input by input.

The manifest is append-only, one JSON line per finished input, written by the one process that
collects results (never by workers), flushed and fsync'ed line by line, and only after that
input's outputs are complete under their final names. So after a crash, every input with a
`done` line has whole outputs, and `--resume` redoes the others. A line cut by a kill (the last
one, without its newline) is ignored. The latest line of an input wins.

The manifest is read back by `--resume`, and a skipped input's line is copied into the summary,
so every line read is checked: a JSON object whose `path` is a string, whose `status` is one of
STATUSES, whose other fields, where present, have the type the runner writes (finite numbers,
lists of strings), and whose text is valid Unicode (JSON can spell a lone surrogate, `\ud800`,
which no UTF-8 writer accepts). Anything else is a MonodistError naming the line.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
from collections.abc import Iterable
from pathlib import Path

from monodist.errors import MonodistError, OutputError

_log = logging.getLogger(__name__)

MANIFEST = "manifest.jsonl"
SUMMARY = "summary.csv"
SUMMARY_COLUMNS = (
    "path", "status", "frames", "boxes", "closest_vehicle_m", "collision_warnings", "min_ttc_s",
    "seconds", "skipped_frames", "warnings", "error",
)  # fmt: skip
# Statuses --resume does not redo while the input is unchanged: a partial input's damaged frames
# would only fail again.
COMPLETE = ("done", "partial", "skipped")


STATUSES = ("done", "partial", "failed", "skipped")  # every status a manifest line may hold
# Optional fields and what each must be: "int" and "number" exclude bool, numbers are finite.
_FIELD_TYPES = {
    "kind": "str", "error": "str", "calib": "str|None", "model": "str", "precision": "str",
    "cpu": "str", "size": "int|None", "mtime": "number|None", "frames": "int", "boxes": "int",
    "skipped_frames": "int", "skipped": "list[str]", "collision_warnings": "int", "events": "int",
    "seconds": "number", "closest_vehicle_m": "number|None", "min_ttc_s": "number|None",
    "warnings": "list[str]", "outputs": "list[str]",
}  # fmt: skip


def read_manifest(out: Path) -> dict[str, dict]:
    """path -> latest manifest entry; {} if there is no manifest."""
    path = Path(out) / MANIFEST
    if not path.is_file():
        return {}
    entries: dict[str, dict] = {}
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise MonodistError(f"cannot read the manifest ({error})", path=path) from None
    # Lines end with "\n" only (str.splitlines would also split at \x85 or U+2028).
    lines = text.split("\n")
    for number, line in enumerate(lines, start=1):
        last = number == len(lines)
        if last and not line:
            break
        try:
            entry = _entry(line)
        except ValueError as error:
            if last:  # no newline after it: cut by a kill, its input was never acknowledged
                _log.warning("%s: ignoring its last line, cut by an interrupted run", path)
                continue
            raise MonodistError(f"line {number} is not a manifest entry ({error})", path) from None
        entries[entry["path"]] = entry
    return entries


def _entry(line: str) -> dict:
    """One manifest line as a checked entry; ValueError (with a short reason) otherwise."""
    try:
        entry = json.loads(line)
    except RecursionError:
        raise ValueError("nested too deeply") from None
    except ValueError:  # JSONDecodeError, or an integer of thousands of digits
        raise ValueError("not JSON") from None
    if not isinstance(entry, dict):
        raise ValueError("not a JSON object")
    if not isinstance(entry.get("path"), str):
        raise ValueError("no path")
    if entry.get("status") not in STATUSES:
        raise ValueError(f"status is not one of {', '.join(STATUSES)}")
    for name, kind in _FIELD_TYPES.items():
        if name in entry and not _is(entry[name], kind):
            raise ValueError(f"{name} should be {kind.replace('|None', ' or null')}")
    try:
        json.dumps(entry, ensure_ascii=False).encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("a lone surrogate in its text") from None
    return entry


def _is(value: object, kind: str) -> bool:
    """Whether a JSON value is of `kind`: "str", "int", "number", "list[str]", or "...|None"."""
    if kind.endswith("|None"):
        return value is None or _is(value, kind.removesuffix("|None"))
    if kind == "str":
        return isinstance(value, str)
    if kind == "list[str]":
        return isinstance(value, list) and all(isinstance(v, str) for v in value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    if kind == "int":
        return isinstance(value, int) and abs(value) < 2**63
    return math.isfinite(value) if isinstance(value, float) else abs(value) < 2**63


class ManifestWriter:
    """Appends entries to DIR/manifest.jsonl, each one durable before `append` returns."""

    def __init__(self, out: Path) -> None:
        self.path = Path(out) / MANIFEST
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("a", encoding="utf-8")
        except OSError as error:
            raise MonodistError(f"cannot write the manifest ({error})", path=self.path) from None
        # A line cut by a kill was never acknowledged (its input is redone): drop it, so the
        # next line does not glue onto it.
        if self._file.tell() > 0:
            data = self.path.read_bytes()
            if not data.endswith(b"\n"):
                self._file.truncate(data.rfind(b"\n") + 1)
                self._file.seek(0, os.SEEK_END)

    def append(self, entry: dict) -> None:
        try:
            self._file.write(json.dumps(entry, sort_keys=False, allow_nan=False) + "\n")
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as error:  # disk full: the line is not acknowledged, --resume redoes it
            raise OutputError(
                f"cannot write the manifest: {error.strerror or error}", self.path
            ) from None

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> ManifestWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _metres(value: float | None) -> str:
    return "" if value is None else f"{value:.2f}"


def write_summary(out: Path, entries: Iterable[dict]) -> Path:
    """DIR/summary.csv, one row per input in the order given, written whole then renamed."""
    path = Path(out) / SUMMARY
    tmp = path.with_name(SUMMARY + ".partial")
    # Names reach here escaped (monodist.names.printable); backslashreplace is the last line of
    # defence, so one stray surrogate in a message cannot fail the whole run's summary.
    with tmp.open("w", newline="", encoding="utf-8", errors="backslashreplace") as f:
        writer = csv.writer(f)
        writer.writerow(SUMMARY_COLUMNS)
        for e in entries:
            writer.writerow(
                [
                    e["path"],
                    e["status"],
                    e.get("frames", 0),
                    e.get("boxes", 0),
                    _metres(e.get("closest_vehicle_m")),
                    e.get("collision_warnings", 0),
                    _metres(e.get("min_ttc_s")),
                    f"{e.get('seconds', 0.0):.2f}",
                    e.get("skipped_frames", 0),
                    "; ".join(e.get("warnings", [])),
                    e.get("error", ""),
                ]
            )
    os.replace(tmp, path)
    return path
