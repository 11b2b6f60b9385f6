"""The one exception type users see.

Every problem caused by input (a file, a flag, a model) is raised as `MonodistError`, whose
message names the file and what is wrong in one line. The CLI prints that line and exits with
`exit_code`; a traceback appears only with `--debug`. Anything else is a bug and keeps its
traceback. The path is written with `monodist.names.printable`, so a file name that is not
UTF-8 still prints.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from monodist.names import printable


class MonodistError(Exception):
    """A user-facing error: one line naming the file (if any) and the problem."""

    def __init__(self, message: str, path: str | Path | None = None, exit_code: int = 2) -> None:
        self.path = None if path is None else printable(path)
        self.message = message
        self.exit_code = exit_code
        super().__init__(f"{self.path}: {message}" if self.path else message)


def shorten(text: str, limit: int = 40) -> str:
    """`text` quoted in a one-line message: control characters escaped, at most `limit`
    characters (a garbled file can hold a megabyte on one line)."""
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text[: limit + 1])
    return text if len(text) <= limit else text[: limit - 3] + "..."


def first_line(error: BaseException) -> str:
    """An exception's message cut to its first line, or its type's name when it has none:
    library errors (onnxruntime, torch, Ray) carry pages of context after the line that says
    what went wrong."""
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


class OutputError(MonodistError):
    """Writing an output failed (disk full, no permission, the folder gone).

    Unlike a bad input, which costs only itself, this stops the run: every later frame would fail
    the same way. What was written before stays (the CSV is flushed frame by frame).
    """


@contextlib.contextmanager
def writing(path: str | Path) -> Iterator[None]:
    """Any OSError inside the block as OutputError("cannot write: <reason>") naming `path`: the
    one line every output gives for a full disk or a folder it may not write."""
    try:
        yield
    except OSError as e:
        raise OutputError(f"cannot write: {e.strerror or e}", path=path) from None
