"""Size limits checked before anything is allocated: a small file that declares a huge image is refused, not decoded.

The pixel limit (``--max-pixels``, default :data:`DEFAULT_MAX_PIXELS`) bounds every decoded depth or RGB image:
PNG/TIFF/JPEG/PNM/PFM headers, ``.npy`` headers, HDF5/MATLAB array shapes, ROS image messages and their PNG or RVL
payloads. The engine sets it for the work units it runs (:func:`pixel_limit`); decoders call
:func:`check_pixels` with the size a header declares. A refusal is the input's skip ``too_many_pixels``.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Iterator

from .converter import SkipInput

#: 40 megapixels: 20× a 1920×1080 frame and 7× the largest depth sensor output we know (ARKit 1920×1440 ×2),
#: yet a decoded frame and its float copies stay in the low GB. Raise it with ``--max-pixels``.
DEFAULT_MAX_PIXELS = 40_000_000
#: bytes per pixel a stored image may plausibly take on disk (float32 × 4 channels, uncompressed), plus headers
_BYTES_PER_PIXEL_ON_DISK = 16
_HEADER_SLACK = 1 << 20

_max_pixels = DEFAULT_MAX_PIXELS


def max_pixels() -> int:
    return _max_pixels


@contextmanager
def pixel_limit(limit: int | None) -> Iterator[None]:
    """Apply ``limit`` (None = the default) within the block. Process-wide, so loader threads see it too."""
    global _max_pixels
    old = _max_pixels
    _max_pixels = int(limit) if limit else DEFAULT_MAX_PIXELS
    try:
        yield
    finally:
        _max_pixels = old


def check_pixels(width: int, height: int, where: str, *, count: int | None = None) -> None:
    """Refuse an image of ``width`` × ``height`` (or ``count`` elements) above the limit, before decoding it."""
    n = int(count) if count is not None else int(width) * int(height)
    if n < 0 or int(width) < 0 or int(height) < 0:
        raise SkipInput("bad_header", f"{where}: header declares a negative size {width}x{height}")
    if n > _max_pixels:
        size = f"{n / 1e6:.1f} MP" if count is not None else f"{width}x{height} = {n / 1e6:.1f} MP"
        raise SkipInput("too_many_pixels", f"{where}: {size} is above the limit of {_max_pixels / 1e6:g} MP "
                                           "(--max-pixels)")


def max_file_bytes() -> int:
    """The largest image file read into memory whole: what the pixel limit allows uncompressed, plus headers."""
    return _max_pixels * _BYTES_PER_PIXEL_ON_DISK + _HEADER_SLACK


def check_file_size(path: str | os.PathLike, where: str | None = None) -> int:
    """The file's size, refusing one larger than any image within the pixel limit could be."""
    size = os.stat(path).st_size
    if size > max_file_bytes():
        raise SkipInput("file_too_large", f"{where or path}: {size / 1e6:.0f} MB is more than an image of "
                                          f"{_max_pixels / 1e6:g} MP can take (--max-pixels)")
    return size
