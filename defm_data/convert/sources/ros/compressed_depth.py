"""``sensor_msgs/CompressedImage`` depth: the ``compressed`` (plain PNG) and ``compressedDepth`` transports.

Facts (``shared/reference/depth_formats.md`` Part 2):

* ``format`` is ``"<encoding>; <codec> compressed [<target>]"`` for the ``compressed`` transport (data = a plain
  16-bit PNG, no header), and ``"<encoding>; compressedDepth [png|rvl]"`` for ``compressedDepth``; without a codec
  word the codec is png (melodic/humble publishers).
* ``compressedDepth`` data = a 12-byte ConfigHeader ``struct {int32 format; float depthParam[2]}`` (host order,
  little-endian in practice) + the payload. Some third-party publishers omit the header, so the PNG payload is
  found by its magic number.
* ``16UC1``: the payload holds raw millimetres (the publisher zeroed depth beyond its ``depth_max``); depthParam is
  meaningless and ignored.
* ``32FC1``: the payload holds ``q = A / d + B`` (uint16), with A, B in depthParam; decode ``d = A / (q - B)``,
  ``q = 0`` invalid. Without the header A and B are unknown, so such a message is refused, not guessed.
* RVL payloads: :mod:`defm_data.convert.sources.ros.rvl`.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from defm_data.convert.limits import check_pixels
from defm_data.format.sample import divisor_from_scale

from .image_decode import DecodedDepth, DepthDecodeError, canonical_encoding
from .rvl import RVLError, decode_rvl, encode_rvl, rvl_shape

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CONFIG_HEADER = struct.Struct("<iff")  # format (INV_DEPTH = 0), depthParam[0] = A, depthParam[1] = B
INV_DEPTH = 0
#: how far into the data to look for the PNG magic when the header is missing or not 12 bytes
PNG_SEARCH_BYTES = 1024
#: compressedDepth publisher defaults: depth_quantization (z0) and depth_max (metres)
DEFAULT_DEPTH_QUANTIZATION = 100.0
DEFAULT_DEPTH_MAX = 10.0
_CODEC_WORDS = ("png", "jpeg", "jpg", "rvl", "tiff", "qoi", "bmp")


@dataclass(frozen=True)
class CompressedFormat:
    encoding: str  # "16UC1", "32FC1", "mono16", ... or "" when the string names none
    transport: str  # "compressedDepth" or "compressed"
    codec: str  # "png", "rvl", "jpeg", ... or "" when the string names none

    @property
    def is_depth(self) -> bool:
        """Whether messages of this format can hold depth (the topic-discovery test)."""
        if self.transport == "compressedDepth":
            return self.encoding in ("16UC1", "32FC1")
        return self.codec in ("png", "") and self.encoding in ("16UC1", "mono16")


def parse_format(fmt: str) -> CompressedFormat:
    """Split a CompressedImage ``format`` string into encoding, transport and codec."""
    enc, sep, rest = fmt.partition(";")
    if not sep:  # "png", "16UC1", "compressedDepth" ...: no encoding prefix unless the word is one
        words = fmt.split()
        enc = canonical_encoding(words[0]) if len(words) == 1 and words[0].lower() not in (
            *_CODEC_WORDS, "compresseddepth", "compressed") else ""
        rest = "" if enc else fmt
    enc = canonical_encoding(enc)
    words = rest.lower().split()
    if "compresseddepth" in words:
        i = words.index("compresseddepth")
        codec = words[i + 1] if i + 1 < len(words) else "png"
        return CompressedFormat(enc, "compressedDepth", codec)
    codec = next((w for w in words if w in _CODEC_WORDS), "")
    return CompressedFormat(enc, "compressed", codec)


def png_info(data: bytes | memoryview) -> tuple[int, int, int, int] | None:
    """``(width, height, bit_depth, colour_type)`` from a PNG's IHDR, or None if ``data`` is not a PNG."""
    if len(data) < 26 or bytes(data[:8]) != PNG_MAGIC or bytes(data[12:16]) != b"IHDR":
        return None
    w, h, depth, colour = struct.unpack_from(">IIBB", data, 16)
    return w, h, depth, colour


def _decode_png16(data: bytes | memoryview, what: str) -> np.ndarray:
    info = png_info(data)
    if info is None:
        raise DepthDecodeError("bad_png", f"{what}: payload is not a PNG")
    if info[2] != 16 or info[3] != 0:
        raise DepthDecodeError("png_not_16bit", f"{what}: PNG is {info[2]}-bit, colour type {info[3]} "
                                                f"(depth needs 16-bit greyscale)")
    check_pixels(info[0], info[1], what)  # the IHDR's size, before libpng allocates it
    try:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise DepthDecodeError("bad_png", f"{what}: OpenCV cannot decode the PNG ({str(e).strip().splitlines()[-1]})") \
            from None
    if arr is None or arr.dtype != np.uint16 or arr.ndim != 2:
        raise DepthDecodeError("bad_png", f"{what}: PNG does not decode to a 16-bit single-channel image")
    return arr


def find_png(data: bytes | memoryview) -> int:
    """Offset of the PNG magic (12 with the ConfigHeader, 0 without), or -1."""
    head = bytes(data[:PNG_SEARCH_BYTES + 8])
    if head[12:20] == PNG_MAGIC:
        return 12
    return head.find(PNG_MAGIC)


def inverse_depth_to_metres(q: np.ndarray, a: float, b: float) -> np.ndarray:
    """``d = A / (q - B)`` in float32 (as the publisher's own decoder computes it), 0 where ``q == 0``."""
    qf = q.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.float32(a) / (qf - np.float32(b))
    d[q == 0] = 0.0
    return d


def decode_compressed(fmt: str, data: Any, *, mono16_scale: float | None = None) -> DecodedDepth:
    """Decode one depth CompressedImage (``format`` string + ``data`` bytes)."""
    f = parse_format(fmt)
    raw = memoryview(np.frombuffer(data, np.uint8))
    if f.transport == "compressedDepth":
        return _decode_compressed_depth(f, raw, fmt)
    return _decode_plain(f, raw, fmt, mono16_scale)


def _decode_plain(f: CompressedFormat, raw: memoryview, fmt: str, mono16_scale: float | None) -> DecodedDepth:
    if f.codec not in ("png", ""):
        raise DepthDecodeError("not_depth_codec", f"format {fmt!r}: {f.codec} cannot hold metric depth")
    if f.codec == "" and png_info(raw) is None:
        raise DepthDecodeError("unknown_format", f"format {fmt!r} names no codec and the data is not a PNG")
    arr = _decode_png16(raw, f"format {fmt!r}")
    if f.encoding == "16UC1":
        return DecodedDepth(encoding="sensor_msgs/CompressedImage compressed png 16UC1, mm", codes=arr,
                            divisor=1000.0)
    if f.encoding in ("mono16", ""):
        if mono16_scale is None:
            raise DepthDecodeError("mono16_needs_unit", f"format {fmt!r}: 16-bit PNG of unstated unit; pass "
                                                        "--mono16-scale (metres per unit)")
        return DecodedDepth(encoding=f"sensor_msgs/CompressedImage compressed png {f.encoding or '16-bit'}, "
                                     f"{mono16_scale} m/unit", codes=arr, divisor=divisor_from_scale(mono16_scale))
    raise DepthDecodeError("unknown_encoding", f"format {fmt!r}: encoding {f.encoding!r} is not depth")


def _decode_compressed_depth(f: CompressedFormat, raw: memoryview, fmt: str) -> DecodedDepth:
    if f.encoding not in ("16UC1", "32FC1"):
        raise DepthDecodeError("unknown_encoding", f"format {fmt!r}: compressedDepth carries 16UC1 or 32FC1, "
                                                   f"not {f.encoding!r}")
    header: tuple[int, float, float] | None
    if f.codec == "rvl":
        if len(raw) < CONFIG_HEADER.size + 8:
            raise DepthDecodeError("bad_compressed_depth", f"format {fmt!r}: {len(raw)} bytes is too short for "
                                                           "the ConfigHeader and an RVL size")
        header = CONFIG_HEADER.unpack_from(raw, 0)
        try:
            q = decode_rvl(raw[CONFIG_HEADER.size:])
        except RVLError as e:
            raise DepthDecodeError("bad_rvl", f"format {fmt!r}: {e}") from None
        codec = "rvl"
    elif f.codec == "png":
        pos = find_png(raw)
        if pos < 0:
            raise DepthDecodeError("bad_compressed_depth", f"format {fmt!r}: no PNG in the payload")
        header = CONFIG_HEADER.unpack_from(raw, pos - CONFIG_HEADER.size) if pos >= CONFIG_HEADER.size else None
        q = _decode_png16(raw[pos:], f"format {fmt!r}")
        codec = "png" if header is not None else "png, no ConfigHeader"
    else:
        raise DepthDecodeError("unknown_codec", f"format {fmt!r}: compressedDepth codec {f.codec!r} is not png/rvl")
    if f.encoding == "16UC1":
        return DecodedDepth(encoding=f"sensor_msgs/CompressedImage compressedDepth {codec} 16UC1, mm", codes=q,
                            divisor=1000.0)
    if header is None:
        raise DepthDecodeError("missing_config_header", f"format {fmt!r}: 32FC1 payload without its ConfigHeader, "
                                                        "so the quantisation A, B is unknown")
    kind, a, b = header
    if kind != INV_DEPTH or not (math.isfinite(a) and math.isfinite(b) and a > 0):
        raise DepthDecodeError("bad_config_header", f"format {fmt!r}: ConfigHeader format={kind}, A={a}, B={b} "
                                                    "is not an inverse-depth quantisation")
    return DecodedDepth(encoding=f"sensor_msgs/CompressedImage compressedDepth {codec} 32FC1 inverse depth "
                                 f"(A={a:g}, B={b:g}), metres", metres=inverse_depth_to_metres(q, a, b))


def compressed_size(fmt: str, data: Any) -> tuple[int, int] | None:
    """``(width, height)`` read from the payload's own header (PNG IHDR or RVL size), without decoding."""
    f = parse_format(fmt)
    raw = memoryview(np.frombuffer(data, np.uint8))
    if f.transport == "compressedDepth" and f.codec == "rvl":
        if len(raw) < CONFIG_HEADER.size + 8:
            return None
        rows, cols = rvl_shape(raw[CONFIG_HEADER.size:])
        return cols, rows
    pos = find_png(raw) if f.transport == "compressedDepth" else 0
    info = png_info(raw[max(pos, 0):])
    return (info[0], info[1]) if info else None


# ------------------------------------------------------------------------------------------------------------
# encoders: what the publishers send, for tests and benchmarks

def quantisation(depth_quantization: float = DEFAULT_DEPTH_QUANTIZATION,
                 depth_max: float = DEFAULT_DEPTH_MAX) -> tuple[float, float]:
    """``(A, B)`` of the 32FC1 inverse-depth quantisation: ``A = z0 (z0 + 1)``, ``B = 1 - A / depth_max``
    (computed in float32, as the publisher does)."""
    z0 = np.float32(depth_quantization)
    a = np.float32(z0 * (z0 + np.float32(1.0)))
    b = np.float32(np.float32(1.0) - a / np.float32(depth_max))
    return float(a), float(b)


def encode_compressed_depth(depth: np.ndarray, *, codec: str = "png", header: bool = True,
                            depth_max: float = DEFAULT_DEPTH_MAX,
                            depth_quantization: float = DEFAULT_DEPTH_QUANTIZATION) -> bytes:
    """``compressedDepth`` data for uint16 millimetres (16UC1) or float metres (32FC1).

    16UC1: millimetres above ``depth_max`` become 0. 32FC1: ``q = A / d + B`` truncated to uint16 (clipped at
    65535) for ``0 < d < depth_max``, else 0.
    """
    a, b = quantisation(depth_quantization, depth_max)
    if np.issubdtype(depth.dtype, np.integer):
        q = depth.astype(np.uint16).copy()
        q[q.astype(np.float64) > depth_max * 1000.0] = 0
        cfg = CONFIG_HEADER.pack(INV_DEPTH, 0.0, 0.0)
    else:
        d = depth.astype(np.float32)
        ok = np.isfinite(d) & (d > 0) & (d < np.float32(depth_max))
        with np.errstate(divide="ignore", invalid="ignore"):
            qf = np.where(ok, np.float32(a) / np.where(ok, d, 1) + np.float32(b), 0)
        q = np.clip(np.floor(qf), 0, 65535).astype(np.uint16)
        cfg = CONFIG_HEADER.pack(INV_DEPTH, a, b)
    if codec == "rvl":
        payload = encode_rvl(q)
    elif codec == "png":
        ok, buf = cv2.imencode(".png", q)
        assert ok
        payload = buf.tobytes()
    else:
        raise ValueError(f"compressedDepth codec must be png or rvl, got {codec!r}")
    return (cfg if header else b"") + payload


def encode_png16(codes: np.ndarray) -> bytes:
    """A plain 16-bit PNG (the ``compressed`` transport's data)."""
    ok, buf = cv2.imencode(".png", codes.astype(np.uint16))
    assert ok
    return buf.tobytes()


def depth_format(encoding: str, transport: str = "compressedDepth", codec: str | None = "png") -> str:
    """A ``format`` string as publishers write it; ``codec=None`` gives the older form without the codec word."""
    if transport == "compressedDepth":
        return f"{encoding}; compressedDepth" + (f" {codec}" if codec else "")
    return f"{encoding}; {codec or 'png'} compressed "
