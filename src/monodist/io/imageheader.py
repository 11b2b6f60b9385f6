"""Image sizes read from file headers, before anything is decoded.

Why: a 30,000 x 30,000 PNG of 875 KB decodes to 2.7 GB of BGR pixels, and a larger one takes the
machine down; the pixel limit of `read_image` must be checked on the header. OpenCV has no call
for it, and a header parser for the five formats monodist reads is short: PNG (IHDR), JPEG (the
first SOF marker), BMP (the DIB header), WebP (VP8 / VP8L / VP8X) and TIFF (the first IFD's
ImageWidth / ImageLength). An unrecognised or damaged header gives None: the decoder then
decides (and reports) whether the file is an image at all.
"""

from __future__ import annotations

import struct
from typing import Any

# JPEG start-of-frame markers hold the size: C0-CF except DHT (C4), JPG (C8) and DAC (CC).
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field: TEM, RST0-7, SOI, EOI.
_STANDALONE = frozenset({0x01, *range(0xD0, 0xDA)})


def image_size(data: Any) -> tuple[int, int] | None:
    """(width, height) from the header of an encoded image, or None if it cannot be read.

    data: the file's bytes (bytes, bytearray, memoryview or a uint8 numpy array).
    """
    view = memoryview(data).cast("B")
    try:
        for parse in (_png, _jpeg, _bmp, _webp, _tiff):
            size = parse(view)
            if size is not None:
                return size if size[0] > 0 and size[1] > 0 else None
    except struct.error:  # a header cut short
        return None
    return None


def _png(view: memoryview) -> tuple[int, int] | None:
    if view[:8] != b"\x89PNG\r\n\x1a\n" or view[12:16] != b"IHDR":
        return None
    return struct.unpack_from(">II", view, 16)


def _jpeg(view: memoryview) -> tuple[int, int] | None:
    if view[:2] != b"\xff\xd8":
        return None
    pos, end = 2, len(view)
    while pos + 4 <= end:
        if view[pos] != 0xFF:
            return None  # not at a marker: damaged
        marker = view[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker in _STANDALONE:
            pos += 2
            continue
        if marker == 0xDA:  # start of scan: the frame header should have come before
            return None
        (length,) = struct.unpack_from(">H", view, pos + 2)
        if marker in _SOF:
            height, width = struct.unpack_from(">HH", view, pos + 5)
            return width, height
        if length < 2:
            return None
        pos += 2 + length
    return None


def _bmp(view: memoryview) -> tuple[int, int] | None:
    if view[:2] != b"BM":
        return None
    (header,) = struct.unpack_from("<I", view, 14)
    if header == 12:  # BITMAPCOREHEADER: 16-bit sides
        return struct.unpack_from("<HH", view, 18)
    width, height = struct.unpack_from("<ii", view, 18)
    return abs(width), abs(height)  # a negative height is a top-down bitmap


def _webp(view: memoryview) -> tuple[int, int] | None:
    if view[:4] != b"RIFF" or view[8:12] != b"WEBP":
        return None
    chunk = bytes(view[12:16])
    if chunk == b"VP8 ":  # lossy: 14-bit sides after the key-frame start code
        width, height = struct.unpack_from("<HH", view, 26)
        return width & 0x3FFF, height & 0x3FFF
    if chunk == b"VP8L":  # lossless: two 14-bit (side - 1) fields after the signature byte
        (bits,) = struct.unpack_from("<I", view, 21)
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X" and len(view) >= 30:  # extended: two 24-bit (side - 1) fields
        w = int.from_bytes(view[24:27], "little") + 1
        h = int.from_bytes(view[27:30], "little") + 1
        return w, h
    return None


def _tiff(view: memoryview) -> tuple[int, int] | None:
    order = {b"II*\x00": "<", b"MM\x00*": ">"}.get(bytes(view[:4]))
    if order is None:
        return None
    (ifd,) = struct.unpack_from(order + "I", view, 4)
    (count,) = struct.unpack_from(order + "H", view, ifd)
    sides: dict[int, int] = {}
    for k in range(count):
        tag, kind = struct.unpack_from(order + "HH", view, ifd + 2 + 12 * k)
        if tag in (256, 257):  # ImageWidth, ImageLength: SHORT (3) or LONG (4)
            fmt = {3: "H", 4: "I"}.get(kind)
            if fmt is None:
                return None
            (sides[tag],) = struct.unpack_from(order + fmt, view, ifd + 2 + 12 * k + 8)
    if 256 not in sides or 257 not in sides:
        return None
    return sides[256], sides[257]
