"""File names as text: any name the OS gives, written losslessly into UTF-8 outputs.

Why: on POSIX a file name is bytes, and archives copied from cameras and old file systems hold
names that are not UTF-8 (Latin-1 umlauts, Shift-JIS). Python gives them as `str` with lone
surrogates (PEP 383), which no UTF-8 writer accepts: the CSV, the manifest and every error line
would fail on them. `printable` writes each byte that is not UTF-8 as `\\xNN` and, so that the
escape can be undone, a backslash as `\\\\` (on POSIX only: a backslash there is an ordinary,
rare character, while on Windows it is the path separator and names are always Unicode).
Everything else (spaces, quotes, newlines, any Unicode) is kept as it is; the CSV writer quotes
what needs quoting. `from_printable` inverts it.
"""

from __future__ import annotations

import os
import re

_ESCAPE_BACKSLASH = os.sep == "/"
_ESCAPED = re.compile(r"\\(\\|x[0-9a-f]{2})")


def printable(name: str | os.PathLike[str]) -> str:
    """`name` as valid Unicode text: undecodable bytes as `\\xNN`, a backslash as `\\\\`."""
    text = os.fspath(name)
    if _ESCAPE_BACKSLASH:
        text = text.replace("\\", "\\\\")
    try:  # lone surrogates \udc80-\udcff stand for the bytes 0x80-0xff that were not UTF-8
        data = text.encode("utf-8", "surrogateescape")
    except UnicodeEncodeError:  # other lone surrogates: not from the OS, escape them as \uXXXX
        data = text.encode("utf-8", "backslashreplace")
    return data.decode("utf-8", "backslashreplace")


def from_printable(text: str) -> str:
    """The name that `printable` wrote as `text` (undecodable bytes back as surrogates)."""
    if not _ESCAPE_BACKSLASH:
        return text

    def undo(match: re.Match[str]) -> str:
        code = match.group(1)
        return "\\" if code == "\\" else chr(0xDC00 + int(code[1:], 16))

    return _ESCAPED.sub(undo, text)
