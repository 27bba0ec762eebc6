"""``sensor_msgs/Image`` depth → raw arrays, exactly as the message stores them (REP 117/118).

* ``16UC1``: millimetres, 0 = invalid → integer codes, divisor 1000.
* ``32FC1``: metres, NaN/±inf = invalid (REP 117) → float metres.
* ``mono16``: a generic 16-bit grey image; used for depth by some drivers, but its unit is not stated, so it is
  decoded only with an explicit ``mono16_scale`` (metres per unit).

Rows may be padded (``step > width * bytes_per_pixel``) and the payload may be big-endian (``is_bigendian``);
both are honoured by viewing the buffer through explicit strides and a byte-order-qualified dtype.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from defm_data.convert.limits import check_pixels
from defm_data.format.sample import divisor_from_scale

#: Image encodings that carry depth; mono16 only with an explicit unit
DEPTH_IMAGE_ENCODINGS = ("16UC1", "32FC1", "mono16")
_DTYPES = {"16UC1": "u2", "mono16": "u2", "32FC1": "f4"}


class DepthDecodeError(ValueError):
    """A message whose depth cannot be decoded; ``reason`` is a short category for skip counts."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass
class DecodedDepth:
    """Depth as decoded from one message: integer ``codes`` with ``divisor`` (metres = codes / divisor), or
    float ``metres``; ``encoding`` describes the on-wire form for the sample record."""

    encoding: str
    codes: np.ndarray | None = None
    divisor: float | None = None
    metres: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        arr = self.codes if self.codes is not None else self.metres
        assert arr is not None
        return int(arr.shape[0]), int(arr.shape[1])


def canonical_encoding(encoding: str) -> str:
    """``16uc1`` → ``16UC1`` etc.: drivers differ in case; anything else is returned stripped, unchanged."""
    e = encoding.strip()
    for known in DEPTH_IMAGE_ENCODINGS:
        if e.lower() == known.lower():
            return known
    return e


def image_array(encoding: str, height: int, width: int, step: int, is_bigendian: int, data: Any) -> np.ndarray:
    """The H×W array of a depth Image in native byte order (uint16 or float32), row padding removed."""
    enc = canonical_encoding(encoding)
    if enc not in _DTYPES:
        raise DepthDecodeError("unknown_encoding", f"Image encoding {encoding!r} is not a depth encoding "
                                                   f"(expected one of {', '.join(DEPTH_IMAGE_ENCODINGS)})")
    dtype = np.dtype((">" if is_bigendian else "<") + _DTYPES[enc])
    if height <= 0 or width <= 0:
        raise DepthDecodeError("bad_image_size", f"Image of {width}x{height} pixels")
    check_pixels(width, height, "Image")  # before the copy below doubles the message's memory
    row = width * dtype.itemsize
    if step < row:
        raise DepthDecodeError("bad_image_step", f"step {step} < width {width} x {dtype.itemsize} bytes")
    buf = np.frombuffer(data, np.uint8)  # bytes (mcap) or a uint8 array (rosbags): no copy
    need = step * (height - 1) + row
    if len(buf) < need:
        raise DepthDecodeError("truncated_image", f"{len(buf)} data bytes, {width}x{height} step {step} needs {need}")
    view = np.ndarray((height, width), dtype=dtype, buffer=buf, strides=(step, dtype.itemsize))
    return view.astype(dtype.newbyteorder("="), copy=True)  # contiguous, native order, detached from the message


def decode_image(encoding: str, height: int, width: int, step: int, is_bigendian: int, data: Any, *,
                 mono16_scale: float | None = None) -> DecodedDepth:
    """Decode a depth ``sensor_msgs/Image`` into codes (16-bit) or metres (32FC1)."""
    enc = canonical_encoding(encoding)
    if enc == "mono16" and mono16_scale is None:
        raise DepthDecodeError("mono16_needs_unit", "mono16 Image has no stated unit; pass --mono16-scale "
                                                    "(metres per unit, e.g. 0.001 for millimetres)")
    arr = image_array(enc, height, width, step, is_bigendian, data)
    order = "big-endian" if is_bigendian else "little-endian"
    if enc == "32FC1":
        return DecodedDepth(encoding=f"sensor_msgs/Image 32FC1 ({order}), metres", metres=arr)
    if enc == "16UC1":
        return DecodedDepth(encoding=f"sensor_msgs/Image 16UC1 ({order}), mm", codes=arr, divisor=1000.0)
    assert mono16_scale is not None
    return DecodedDepth(encoding=f"sensor_msgs/Image mono16 ({order}), {mono16_scale} m/unit", codes=arr,
                        divisor=divisor_from_scale(mono16_scale))
