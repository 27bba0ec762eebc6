"""Image sizes read from file headers, without decoding: what the pixel limit is checked against.

:func:`image_size` knows the formats OpenCV decodes for us: PNG (IHDR), TIFF and BigTIFF (first IFD), JPEG (SOF
marker), PNM/PFM (text header), BMP and WebP. :func:`pnm_header` is the one parser of PGM/PPM/PFM headers, used
by the readers in :mod:`.depthio` as well.
"""
from __future__ import annotations

import re
import struct
from dataclasses import dataclass

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_TIFF_WIDTH, _TIFF_LENGTH = 256, 257
# SOF markers carry the frame size; C4 (DHT), C8 (JPG extension) and CC (DAC) share the range but do not
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_PNM_TOKEN = re.compile(rb"(?:\s|#[^\n]*\n)*([^\s#]+)")


@dataclass(frozen=True)
class PnmHeader:
    magic: bytes  # b"P5", b"Pf", ...
    width: int
    height: int
    third: bytes  # maxval (PGM/PPM) or scale (PFM), as written
    data_offset: int  # where the samples start


def pnm_header(data: bytes | memoryview) -> PnmHeader | None:
    """The header of a binary PNM (P4/P5/P6) or PFM (PF/Pf) file, or None when ``data`` is not one."""
    head = bytes(data[:1024])
    if len(head) < 2 or head[:1] != b"P" or head[1:2] not in b"456Ff":
        return None
    tokens: list[bytes] = []
    pos = 0
    want = 3 if head[1:2] == b"4" else 4  # a bitmap has no maxval
    while len(tokens) < want:
        m = _PNM_TOKEN.match(head, pos)
        if not m:
            return None
        tokens.append(m.group(1))
        pos = m.end()
    try:
        w, h = int(tokens[1]), int(tokens[2])
    except ValueError:
        return None
    # exactly one whitespace byte separates the header from the samples
    return PnmHeader(tokens[0], w, h, tokens[3] if want == 4 else b"1", pos + 1)


def _png(data: bytes) -> tuple[int, int] | None:
    if len(data) < 24 or data[:8] != PNG_MAGIC or data[12:16] != b"IHDR":
        return None
    return struct.unpack_from(">II", data, 16)


def _tiff(data: bytes) -> tuple[int, int] | None:
    if len(data) < 16:
        return None
    order = {b"II": "<", b"MM": ">"}.get(data[:2])
    if order is None:
        return None
    version = struct.unpack_from(order + "H", data, 2)[0]
    if version == 42:
        (ifd,) = struct.unpack_from(order + "I", data, 4)
        count_fmt, entry_size, count_size, value_at = "H", 12, 2, 8
    elif version == 43:  # BigTIFF
        (ifd,) = struct.unpack_from(order + "Q", data, 8)
        count_fmt, entry_size, count_size, value_at = "Q", 20, 8, 12
    else:
        return None
    if ifd + count_size > len(data):
        return None
    (n,) = struct.unpack_from(order + count_fmt, data, ifd)
    size: dict[int, int] = {}
    for k in range(min(n, 4096)):
        at = ifd + count_size + k * entry_size
        if at + entry_size > len(data):
            break
        tag, typ = struct.unpack_from(order + "HH", data, at)
        fmt = {3: "H", 4: "I", 16: "Q"}.get(typ)  # SHORT, LONG, LONG8: left-justified in the value field
        if tag in (_TIFF_WIDTH, _TIFF_LENGTH) and fmt is not None:
            size[tag] = struct.unpack_from(order + fmt, data, at + value_at)[0]
    if _TIFF_WIDTH in size and _TIFF_LENGTH in size:
        return size[_TIFF_WIDTH], size[_TIFF_LENGTH]
    return None


def _jpeg(data: bytes) -> tuple[int, int] | None:
    if data[:2] != b"\xff\xd8":
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # standalone markers
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if marker in _JPEG_SOF:
            if pos + 9 > len(data):
                return None
            h, w = struct.unpack_from(">HH", data, pos + 5)
            return w, h
        if marker == 0xDA:  # start of scan before any frame header
            return None
        pos += 2 + length
    return None


def _bmp(data: bytes) -> tuple[int, int] | None:
    if len(data) < 26 or data[:2] != b"BM":
        return None
    w, h = struct.unpack_from("<ii", data, 18)
    return abs(w), abs(h)


def _webp(data: bytes) -> tuple[int, int] | None:
    if len(data) < 30 or data[:4] != b"RIFF" or data[8:12] != b"WEBP":
        return None
    chunk = data[12:16]
    if chunk == b"VP8X":
        w = int.from_bytes(data[24:27], "little") + 1
        h = int.from_bytes(data[27:30], "little") + 1
        return w, h
    if chunk == b"VP8L":
        bits = int.from_bytes(data[21:25], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8 ":
        w, h = struct.unpack_from("<HH", data, 26)
        return w & 0x3FFF, h & 0x3FFF
    return None


def image_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """``(width, height)`` declared by an image's header, or None for a format this module does not know."""
    head = data if isinstance(data, bytes) else bytes(data)
    for probe in (_png, _jpeg, _tiff, _bmp, _webp):
        got = probe(head)
        if got is not None:
            return int(got[0]), int(got[1])
    pnm = pnm_header(head)
    if pnm is not None:
        return pnm.width, pnm.height
    return None
