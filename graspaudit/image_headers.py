"""The size an image file says it is, read from its header before any pixel is decoded.

A few hundred bytes of PNG, TIFF or JPEG header can declare a 100000x100000 image, and a
decoder allocates what the header asks before it finds the data missing. Readers call
:func:`check_image_header` first: it parses the header alone (PNG IHDR, JPEG SOF, TIFF IFD,
BMP info header, ``.npy`` header) and checks the dimensions against ``Limits.image_pixels``
and :data:`MIN_SIDE_PX`. Formats it cannot size are refused, never handed to a decoder blind.
"""

from __future__ import annotations

import ast
import struct
from dataclasses import dataclass
from typing import Callable

from graspaudit.errors import BadInputError
from graspaudit.limits import check_limit

#: the smallest image side graspaudit audits. GG-CNN's encoder has stride 8 (GR-ConvNet's 4):
#: below 8 px the image is less than one feature cell, and every grasp the model proposes
#: reaches outside it (a 1x1 frame gave five such grasps). No camera or grasp dataset is that
#: small; 8 rather than 16 keeps small recordings, such as the 16x12 golden MCAP fixture, readable.
MIN_SIDE_PX = 8
#: how far into a file a header is looked for (JPEG may put EXIF and ICC segments first)
HEAD_BYTES = 1 << 20
#: samples per pixel a decoder is asked for at most (grey, grey+alpha, RGB, RGBA)
MAX_SAMPLES = 4

SUPPORTED = "PNG, JPEG, TIFF or BMP"


@dataclass(frozen=True)
class ImageHeader:
    """What a header declares: the format, width and height in pixels, samples per pixel."""

    format: str
    width: int
    height: int
    samples: int = 1


def check_dimensions(width: int, height: int, where: str, samples: int = 1) -> None:
    """Refuse an image smaller than :data:`MIN_SIDE_PX` or larger than ``Limits.image_pixels``."""
    if width < MIN_SIDE_PX or height < MIN_SIDE_PX:
        raise BadInputError(f"{where} is {width}x{height} pixels; graspaudit needs at least "
                            f"{MIN_SIDE_PX}x{MIN_SIDE_PX}", hint="give a camera-sized image")
    check_limit(width * height, "image_pixels", f"{where} ({width}x{height} pixels)")
    if samples > MAX_SAMPLES:
        raise BadInputError(f"{where} declares {samples} samples per pixel; an image has 1 to {MAX_SAMPLES}",
                            hint="give a grey, RGB or RGBA image")


def read_header(data: bytes, where: str, read_at: Callable[[int, int], bytes] | None = None) -> ImageHeader:
    """The header of an encoded image from its first bytes; ``read_at(offset, n)`` reads further
    into the file where a format keeps its header elsewhere (a TIFF's IFD often follows the pixels)."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return _png(data, where)
    if data.startswith(b"\xff\xd8"):
        return _jpeg(data, where)
    if data[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return _tiff(data, where, read_at or (lambda offset, n: data[offset: offset + n]))
    if data.startswith(b"BM"):
        return _bmp(data, where)
    raise BadInputError(f"{where} is not a {SUPPORTED} image (its first bytes are {data[:8]!r})",
                        hint=f"save it as {SUPPORTED}")


def check_image_header(data: bytes, where: str, read_at: Callable[[int, int], bytes] | None = None) -> ImageHeader:
    """:func:`read_header`, then :func:`check_dimensions`: call before decoding."""
    header = read_header(data, where, read_at)
    check_dimensions(header.width, header.height, where, header.samples)
    return header


def check_npy_header(head: bytes, where: str) -> tuple[int, ...]:
    """The shape a ``.npy`` file declares (its header is a Python literal, parsed without eval)."""
    if not head.startswith(b"\x93NUMPY") or len(head) < 10:
        raise BadInputError(f"{where} is not a .npy file (no NumPy magic)", hint="save it with numpy.save")
    major = head[6]
    size_len = 2 if major == 1 else 4
    (length,) = struct.unpack("<H" if size_len == 2 else "<I", head[8:8 + size_len])
    text = head[8 + size_len: 8 + size_len + length]
    if len(text) < length or length > 65536:
        raise BadInputError(f"{where}: its .npy header is truncated or oversized", hint="save it with numpy.save")
    try:
        header = ast.literal_eval(text.decode("latin1"))
        shape = tuple(int(v) for v in header["shape"])
    except (ValueError, SyntaxError, KeyError, TypeError, MemoryError, RecursionError):
        raise BadInputError(f"{where}: its .npy header cannot be parsed", hint="save it with numpy.save") from None
    if len(shape) != 2:
        raise BadInputError(f"{where} holds an array of shape {shape}; a depth map is H x W",
                            hint="save a 2-D float array in metres")
    check_dimensions(shape[1], shape[0], where)
    return shape


# ---------------------------------------------------------------- formats


def _short(where: str, what: str) -> BadInputError:
    return BadInputError(f"{where} is a truncated or damaged {what} file (its header is incomplete)",
                         hint="re-save the image")


def _png(data: bytes, where: str) -> ImageHeader:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise _short(where, "PNG")
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    samples = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(colour)
    if samples is None:
        raise BadInputError(f"{where}: PNG colour type {colour} is not a valid one", hint="re-save the image")
    return ImageHeader("png", width, height, samples)


_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _jpeg(data: bytes, where: str) -> ImageHeader:
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise _short(where, "JPEG")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2: pos + 4])
        if marker in _SOF:
            if pos + 10 > len(data):
                break
            height, width, components = struct.unpack(">HHB", data[pos + 5: pos + 10])
            return ImageHeader("jpeg", width, height, components)
        if marker == 0xDA or length < 2:  # scan data before any frame header
            break
        pos += 2 + length
    raise _short(where, "JPEG")


_TIFF_TYPES = {3: ("H", 2), 4: ("I", 4), 16: ("Q", 8)}  # SHORT, LONG, LONG8


def _tiff(data: bytes, where: str, read_at: Callable[[int, int], bytes]) -> ImageHeader:
    order = "<" if data[:2] == b"II" else ">"
    big = data[2:4] in (b"+\x00", b"\x00+")
    count_size, entry, slot = (8, 20, 8) if big else (2, 12, 4)
    try:
        (offset,) = struct.unpack(order + ("Q" if big else "I"), data[8:16] if big else data[4:8])
        (count,) = struct.unpack(order + ("Q" if big else "H"), read_at(offset, count_size))
        entries = read_at(offset + count_size, min(count, 4096) * entry)
    except struct.error:
        raise _short(where, "TIFF") from None
    tags: dict[int, int] = {}
    for at in range(0, len(entries) - entry + 1, entry):
        tag, kind = struct.unpack_from(order + "HH", entries, at)
        if tag in (256, 257, 277, 322, 323) and kind in _TIFF_TYPES:
            code, size = _TIFF_TYPES[kind]
            (tags[tag],) = struct.unpack_from(order + code, entries, at + 4 + slot)
    if 256 not in tags or 257 not in tags:
        raise _short(where, "TIFF")
    width, height = tags[256], tags[257]
    if 322 in tags or 323 in tags:  # tiles are allocated whole: bound them like the image
        check_limit(tags.get(322, 0) * tags.get(323, 0), "image_pixels", f"{where} (a TIFF tile)")
    return ImageHeader("tiff", width, height, tags.get(277, 1))


def _bmp(data: bytes, where: str) -> ImageHeader:
    if len(data) < 26:
        raise _short(where, "BMP")
    (info_size,) = struct.unpack("<I", data[14:18])
    if info_size == 12:
        width, height = struct.unpack("<HH", data[18:22])
    else:
        width, height = struct.unpack("<ii", data[18:26])
    return ImageHeader("bmp", abs(width), abs(height), 3)
