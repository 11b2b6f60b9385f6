"""Helpers every command shares: errors as one line, logging, the model file, tracking options.

Nothing here imports library code at module level beyond `monodist.errors`: each helper imports
what it needs when it runs, so `import monodist.cli` stays cheap.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import traceback
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from monodist.cli.options import Device, Precision
from monodist.errors import MonodistError

if TYPE_CHECKING:
    from monodist.track.stage import TrackingOptions


@contextlib.contextmanager
def user_errors(debug: bool) -> Iterator[None]:
    """Turn a MonodistError into `error: <message>` on stderr and its exit status; a SIGTERM
    (`kill`, a container stopping, a job scheduler's time limit) ends the run as Ctrl-C does."""
    try:
        with _sigterm_as_interrupt():
            yield
    except MonodistError as e:
        if debug:
            traceback.print_exc()
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(e.exit_code) from None
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        raise typer.Exit(130) from None


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt in the main thread meanwhile: the run stops at the
    next frame with its outputs finished and says it was interrupted, instead of dying with a
    CSV cut mid-run and no events file. Outside the main thread signals cannot be handled."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class _EchoHandler(logging.Handler):
    """Log records as `warning: ...` / `error: ...` lines on stderr, above any progress bar."""

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm

        try:
            tqdm.write(f"{record.levelname.lower()}: {record.getMessage()}", file=sys.stderr)
        except Exception:
            self.handleError(record)


@contextlib.contextmanager
def cli_logging(debug: bool) -> Iterator[None]:
    """Show monodist's warnings and errors (debug messages too with --debug) while a command
    runs; the handler is removed afterwards so repeated in-process calls do not stack up."""
    logger = logging.getLogger("monodist")
    handler = _EchoHandler()
    old_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG if debug else logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)


def wants_debug(ctx: typer.Context, debug: bool) -> bool:
    """--debug given after the command, or before it (`monodist --debug detect ...`)."""
    return debug or bool((ctx.obj or {}).get("debug"))


def quiet_opencv() -> None:
    """OpenCV and its FFmpeg print their own lines for damaged videos; monodist reports them
    itself, in one line. Must be set before OpenCV opens its first video."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")


def tracking_options(
    track: bool, lane_half_width: float, ttc_caution: float, ttc_danger: float, min_distance: float
) -> TrackingOptions | None:
    """The tracking stage's options, or None with --no-track."""
    if not track:
        return None
    from monodist.track.stage import TrackingOptions
    from monodist.track.warning import WarningConfig

    return TrackingOptions(
        warning=WarningConfig(lane_half_width, ttc_caution, ttc_danger, min_distance)
    )


def max_pixels(megapixels: float) -> int | None:
    """--max-megapixels as a pixel count; None for 0 (no limit)."""
    return None if megapixels == 0 else max(1, round(megapixels * 1e6))


def split_classes(value: str | None) -> list[str] | None:
    """--classes car,van as ['car', 'van']; None when not given."""
    if value is None:
        return None
    names = [name.strip() for name in value.split(",") if name.strip()]
    if not names:
        raise MonodistError("--classes needs at least one class name (e.g. car,van)")
    return names


def resolve_device(device: Device) -> str:
    """The device sessions open on (monodist.detector.resolve_device: auto may become
    "openvino"), resolved before the model so its precision can follow."""
    from monodist.detector import resolve_device as resolve

    return resolve(device.value)


def model_path(
    model: Path | None, precision: Precision = Precision.auto, device: str = "cpu"
) -> tuple[Path, str]:
    """The model file to run and how it was chosen, e.g. 'int8 (VNNI)' for the shipped one.

    On OpenVINO `auto` takes the fp32 model: OpenVINO runs it in bf16 where the CPU has bf16,
    at fp32's accuracy and faster than the int8 copy (Zen 4 EPYC, bare model at 224x736: 13.8
    ms against the CPU provider's int8 16.1 and fp32 22.0; docs/performance.md)."""
    if model is not None:
        if precision != Precision.auto:
            raise MonodistError("--precision picks a shipped model; with --model the file decides")
        return model, "given"
    from monodist.cpu import PrecisionChoice, choose_precision, cpu_features
    from monodist.detector import default_model_path, int8_loss_of

    cpu = cpu_features()
    int8 = default_model_path("int8") if precision == Precision.auto and cpu.vnni else None
    if precision == Precision.auto and device == Device.openvino.value:
        choice = PrecisionChoice("fp32", "OpenVINO")
    else:
        choice = choose_precision(precision.value, cpu, int8_loss_of(int8) if int8 else None)
    found = default_model_path(choice.precision)
    if found is None:
        raise MonodistError(f"no default model is installed ({choice.label()}); pass --model FILE")
    return found, choice.label()


def check_distance_model(method: str, model: Path | None) -> None:
    """--distance-model only means something to the methods that run the regressor."""
    if model is not None and method not in ("learned", "fused"):
        raise MonodistError(f"--distance-model is for --distance learned or fused, not {method}")


def require_torch() -> None:
    """The torch commands (train, export) fail in one line where PyTorch is not installed."""
    import importlib.util

    if importlib.util.find_spec("torch") is None:
        raise MonodistError('this command needs PyTorch: pip install "monodist[train]"')


def check_output_file(path: Path, overwrite: bool) -> None:
    """Refuse, before any work is done, a file output that would replace a file (unless
    `overwrite`) or that cannot be created: a folder in its place or a file among its parents.
    """
    if path.is_dir():
        raise MonodistError("is a folder; name the file to write", path=path)
    _check_parents(path)
    if path.exists() and not overwrite:
        raise MonodistError("exists; pass --overwrite to replace it", path=path)


def check_output_folder(path: Path, what: str = "--out names the output folder") -> None:
    """An output folder may not be a file or lie under one; `what` says what it is for."""
    if path.exists() and not path.is_dir():
        raise MonodistError(f"is a file; {what}", path=path)
    _check_parents(path)


def _check_parents(path: Path) -> None:
    """The nearest existing folder above `path` must be a folder, not a file."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise MonodistError(f"cannot write: {parent} is a file, not a folder", path=path)
