"""A batch run from top to bottom: discover -> skip what --resume may -> engine -> manifest.

    inputs = discover(root)                       # stable order, calibration per input
    todo = inputs not done (or changed) in DIR/manifest.jsonl
    for result in engine(todo):                   # local processes or Ray, finishing order
        append its manifest line                  # only now: its outputs are complete
    write DIR/summary.csv (and DIR/events.csv, the index of every input's events); print the
    failed inputs

Exit status: 0 all inputs done, 1 some failed or partial (finished with frames that could not
be decoded), 130 interrupted (the unfinished inputs are redone by --resume). Paths in the
manifest are written with `monodist.names.printable` (a name that is not UTF-8 has its bytes
as \\xNN).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from monodist.batch.discover import BatchInput, Discovery, discover
from monodist.batch.engines import run_local, run_ray
from monodist.batch.manifest import COMPLETE, ManifestWriter, read_manifest, write_summary
from monodist.batch.task import DetectOptions, InputResult, InputTask
from monodist.cpu import cpu_features, usable_cores
from monodist.errors import MonodistError
from monodist.io.events import EVENTS_CSV, write_index
from monodist.names import printable


@dataclass(frozen=True)
class BatchConfig:
    root: Path
    out: Path
    options: DetectOptions
    calib: Path | None = None
    workers: int = 1
    resume: bool = False
    engine: str = "local"  # "local" or "ray"
    ray_address: str | None = None
    progress: bool = True


@dataclass
class BatchSummary:
    """What the run did: this run's entries (in discovery order) and the walk's counts."""

    discovery: Discovery
    entries: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    interrupted: bool = False

    def count(self, status: str) -> int:
        return sum(e["status"] == status for e in self.entries)

    @property
    def frames(self) -> int:
        return sum(e["frames"] for e in self.entries if e["status"] != "skipped")

    @property
    def exit_code(self) -> int:
        if self.interrupted:
            return 130
        return 1 if self.count("failed") or self.count("partial") else 0

    def line(self) -> str:
        head = "interrupted: " if self.interrupted else ""
        fps = self.frames / self.seconds if self.seconds > 0 else 0.0
        partial = f"{self.count('partial')} partial, " if self.count("partial") else ""
        return (
            f"{head}{len(self.entries)} inputs: {self.count('done')} done, {partial}"
            f"{self.count('failed')} failed, {self.count('skipped')} skipped (done before); "
            f"{self.frames} frames in {self.seconds:.1f} s ({fps:.1f} frames/s)"
        )

    def failed_table(self) -> str:
        """The failed and partial inputs with their reasons, one per line."""
        failed = [e for e in self.entries if e["status"] in ("failed", "partial")]
        if not failed:
            return ""
        width = max(len(e["path"]) for e in failed)
        lines = [f"{'input':<{width}}  reason"]
        lines += [f"{e['path']:<{width}}  {e['error']}" for e in failed]
        return "\n".join(lines)


def default_workers() -> int:
    return usable_cores()


# What an input writes in its output folder (monodist.batch.task._publish), and the folder an
# image folder's outputs move to where those names would land on other inputs' outputs.
OWN_OUTPUTS = ("detections.csv", "annotated.mp4", "labels", "tracks", EVENTS_CSV, "events")
REDIRECT = "_images"


def output_folders(inputs: list[BatchInput]) -> dict[str, str]:
    """rel -> its output folder relative to DIR ("" for DIR itself): the input's own path, so
    the outputs mirror the archive, except for an image folder whose outputs would overwrite or
    be overwritten by other inputs' (a subfolder named events, labels or tracks that is itself an
    input; the archive root, whose events.csv would be the run's index): that one writes into
    `<folder>/_images` (`_images_2`... if that too is an input's path).

    Compared case-insensitively: on macOS and Windows `Events/` and `events/` are one folder.
    """
    # every input's path and each folder above it: the folders that hold an input
    held = set()
    for rel in (i.rel.casefold() for i in inputs if i.rel != "."):
        parts = rel.split("/")
        held.update("/".join(parts[:k]) for k in range(1, len(parts) + 1))

    def holds_input(folder: str) -> bool:  # folder: relative to DIR, "/"-separated
        return folder in held

    folders = {}
    for item in inputs:
        base = "" if item.rel == "." else item.rel
        folders[item.rel] = base
        if item.kind != "images":  # a video's folder is named after the file: nothing lies below
            continue
        prefix = f"{base}/" if base else ""
        if item.rel == "." or any(holds_input(f"{prefix}{n}".casefold()) for n in OWN_OUTPUTS):
            n, folder = 1, f"{prefix}{REDIRECT}"
            while holds_input(folder.casefold()):
                n += 1
                folder = f"{prefix}{REDIRECT}_{n}"
            folders[item.rel] = folder
    return folders


def _task(item: BatchInput, out: Path, folder: str) -> InputTask:
    calib = None if item.calib is None else str(item.calib)
    return InputTask(item.rel, item.kind, str(item.path), calib, str(out / folder))


def _entry(item: BatchInput, result: InputResult, options: DetectOptions, folder: str) -> dict:
    try:
        size, mtime = item.fingerprint()
    except OSError:  # removed while the run went on: --resume will not take it as unchanged
        size, mtime = None, None
    entry = {"path": printable(item.rel), "kind": item.kind, "size": size, "mtime": mtime}
    entry |= result.to_dict()
    del entry["rel"]
    prefix = f"{printable(folder)}/" if folder else ""
    entry["outputs"] = [prefix + name for name in result.outputs]
    entry["calib"] = None if item.calib is None else printable(item.calib)
    entry["model"] = options.model.name
    entry["precision"] = options.precision
    entry["cpu"] = cpu_features().describe()  # so figures can be traced to hardware
    entry["settings"] = options.settings()
    return entry


def _check_same_settings(kept: list[dict], options: DetectOptions, out: Path) -> None:
    """--resume keeps the inputs it skips only if they were made with its settings: one summary
    of inputs made with two models or distance methods would be silently mixed (inputs that
    are redone anyway may differ). Manifests from before settings were recorded are taken as
    they are."""
    now = options.settings()
    for entry in kept:
        before = entry.get("settings")
        if not isinstance(before, dict):
            continue
        changed = [k for k in sorted(now.keys() | before.keys()) if before.get(k) != now.get(k)]
        if changed:
            shown = "; ".join(f"{k}: {before.get(k)} -> {now.get(k)}" for k in changed[:3])
            more = f" (and {len(changed) - 3} more)" if len(changed) > 3 else ""
            raise MonodistError(
                f"--resume with other settings than the run it continues ({shown}{more}): "
                "give the same options, or another --out",
                path=out,
            )


def _expected_frames(item: BatchInput, options: DetectOptions) -> int:
    """Frames the input will yield, for the progress bar (0 where the header says nothing)."""
    if item.kind == "images":
        n = len(item.files)
    elif item.kind == "video":
        import cv2

        capture = cv2.VideoCapture(str(item.path))
        n = max(0, int(capture.get(cv2.CAP_PROP_FRAME_COUNT))) if capture.isOpened() else 0
        capture.release()
    else:
        return 0
    n = -(-n // options.vid_stride)
    return n if options.max_frames is None else min(n, options.max_frames)


def run_batch(config: BatchConfig) -> BatchSummary:
    """Process every input under config.root into config.out (see the module docstring)."""
    if config.workers < 1:
        raise MonodistError(f"--workers must be 1 or more, got {config.workers}")
    if config.engine not in ("local", "ray"):
        raise MonodistError(f"--engine must be local or ray, got {config.engine!r}")
    start = time.perf_counter()
    out = Path(config.out)
    if out.resolve().is_relative_to(Path(config.root).resolve()):
        raise MonodistError("--out must not lie inside the archive (it would be read back)", out)
    found = discover(config.root, config.calib)
    previous = read_manifest(out)
    if previous and not config.resume:
        raise MonodistError(
            "already holds a batch run (manifest.jsonl); use --resume or another --out", path=out
        )
    summary = BatchSummary(found)
    folders = output_folders(found.inputs)
    by_rel: dict[str, dict] = {}
    todo: list[BatchInput] = []
    for item in found.inputs:
        prev = previous.get(printable(item.rel))
        if prev is not None and prev["status"] in COMPLETE and _unchanged(prev, item):
            by_rel[item.rel] = {**prev, "status": "skipped"}
        else:
            todo.append(item)
    _check_same_settings(list(by_rel.values()), config.options, out)
    with ManifestWriter(out) as manifest:
        for entry in by_rel.values():
            manifest.append(entry)
        items = {item.rel: item for item in todo}
        tasks = [_task(item, out, folders[item.rel]) for item in todo]
        bar = _Bar(todo, config) if config.progress else None
        try:
            if config.engine == "ray":
                results = run_ray(
                    tasks, config.options, config.workers, config.ray_address, bar and bar.event
                )
            else:
                results = run_local(tasks, config.options, config.workers, bar and bar.event)
            for result in results:
                entry = _entry(items[result.rel], result, config.options, folders[result.rel])
                manifest.append(entry)
                by_rel[result.rel] = entry
                if bar is not None:
                    bar.finished(result)
        except KeyboardInterrupt:
            summary.interrupted = True
        finally:
            if bar is not None:
                bar.close()
    summary.entries = [by_rel[i.rel] for i in found.inputs if i.rel in by_rel]
    write_summary(out, summary.entries)
    if config.options.events and config.options.tracking is not None:
        write_index(out / EVENTS_CSV, _event_files(found.inputs, by_rel, out, folders))
    summary.seconds = time.perf_counter() - start
    return summary


def _event_files(
    inputs: list[BatchInput], by_rel: dict[str, dict], out: Path, folders: dict[str, str]
) -> list[tuple[str, Path]]:
    """(output folder relative to out, its events.csv) of each input with events, in discovery
    order; a skipped input's are those of the run that did it."""
    files = []
    for item in inputs:
        entry, folder = by_rel.get(item.rel), folders[item.rel]
        prefix = printable(folder)
        name = f"{prefix}/{EVENTS_CSV}" if prefix else EVENTS_CSV
        if entry is not None and name in entry.get("outputs", []):
            files.append((prefix, out / folder / EVENTS_CSV))
    return files


def _unchanged(prev: dict, item: BatchInput) -> bool:
    try:
        size, mtime = item.fingerprint()
    except OSError:
        return False
    return prev.get("size") == size and prev.get("mtime") == mtime


class _Bar:
    """One overall bar: frames done of the expected total, inputs done, the inputs running."""

    def __init__(self, todo: list[BatchInput], config: BatchConfig) -> None:
        import sys

        from tqdm import tqdm

        total = sum(_expected_frames(item, config.options) for item in todo)
        self.n_inputs = len(todo)
        self.done = 0
        self.running: dict[str, int] = {}
        self.bar = tqdm(total=total or None, unit="frame", file=sys.stderr, dynamic_ncols=True)
        self._describe()

    def _describe(self) -> None:
        now = ", ".join(list(self.running)[:3]) + (" ..." if len(self.running) > 3 else "")
        self.bar.set_description(f"inputs {self.done}/{self.n_inputs}", refresh=False)
        self.bar.set_postfix_str(f"now: {now}" if now else "", refresh=True)

    def event(self, kind: str, rel: str, frames: int) -> None:
        if kind == "start":
            self.running[rel] = 0
            self._describe()
        else:
            self.running[rel] = self.running.get(rel, 0) + frames
            self.bar.update(frames)

    def finished(self, result: InputResult) -> None:
        counted = self.running.pop(result.rel, 0)
        if result.frames > counted:
            self.bar.update(result.frames - counted)
        self.done += 1
        self._describe()

    def close(self) -> None:
        self.bar.close()
