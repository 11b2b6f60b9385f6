"""DIR/manifest.jsonl and DIR/summary.csv: what a batch run did, input by input.

The manifest is append-only, one JSON line per finished input, written by the one process that
collects results (never by workers), flushed and fsync'ed line by line, and only after that
input's outputs are complete under their final names. So after a crash, every input with a
`done` line has whole outputs, and `--resume` redoes the others. A line cut by a kill (the last
one, without its newline) is ignored. The latest line of an input wins.
"""

from __future__ import annotations

import csv
import json
import logging
import os
from collections.abc import Iterable
from pathlib import Path

from monodist.errors import MonodistError

_log = logging.getLogger(__name__)

MANIFEST = "manifest.jsonl"
SUMMARY = "summary.csv"
SUMMARY_COLUMNS = (
    "path", "status", "frames", "boxes", "closest_vehicle_m", "collision_warnings", "min_ttc_s",
    "seconds", "warnings", "error",
)  # fmt: skip
COMPLETE = ("done", "skipped")  # statuses --resume does not redo


def read_manifest(out: Path) -> dict[str, dict]:
    """path -> latest manifest entry; {} if there is no manifest."""
    path = Path(out) / MANIFEST
    if not path.is_file():
        return {}
    entries: dict[str, dict] = {}
    try:
        lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    except (OSError, UnicodeDecodeError) as error:
        raise MonodistError(f"cannot read the manifest ({error})", path=path) from None
    for number, line in enumerate(lines, start=1):
        try:
            entry = json.loads(line)
            entries[entry["path"]] = entry
        except (json.JSONDecodeError, KeyError, TypeError):
            if number == len(lines) and not line.endswith("\n"):
                _log.warning("%s: ignoring its last line, cut by an interrupted run", path)
                continue
            raise MonodistError(f"line {number} is not a manifest entry", path=path) from None
    return entries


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
        self._file.write(json.dumps(entry, sort_keys=False, allow_nan=False) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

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
    with tmp.open("w", newline="", encoding="utf-8") as f:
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
                    "; ".join(e.get("warnings", [])),
                    e.get("error", ""),
                ]
            )
    os.replace(tmp, path)
    return path
