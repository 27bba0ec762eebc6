"""The stored depth encoding (see FORMAT.md).

A depth member is a single zstd frame over the raw little-endian pixel array, optionally after a byte-plane
split ("shuffle": all low bytes, then all high bytes), which lets zstd see the slowly varying high bytes as long
runs. Everything needed to decode is in the sample's JSON record under ``storage``:

    {"member": "depth.zst", "codec": "zstd", "dtype": "<u2" | "<f2" | "<f4", "shape": [H, W],
     "filter": "none" | "shuffle", "divisor": 1000.0 (integer dtypes only), "invalid": 0}

Decoding with numpy + zstandard alone::

    raw = zstandard.ZstdDecompressor().decompress(payload)
    a = np.frombuffer(raw, np.uint8)
    if filter == "shuffle": a = a.reshape(itemsize, -1).T   # undo the byte planes
    arr = a.reshape(-1).view(dtype).reshape(H, W)
    metres = arr.astype(np.float32) / np.float32(divisor)   # integer codes; floats are metres already

The filter and level were chosen with ``benchmarks/bench_codec.py`` (table in the README).
"""
from __future__ import annotations

import threading
from typing import Any

import numpy as np
import zstandard

from .sample import codes_to_metres

DEPTH_MEMBER = "depth.zst"
SEG_MEMBER = "seg.zst"
DEFAULT_LEVEL = 12
DEFAULT_FILTER = "none"
FILTERS = ("none", "shuffle")

_local = threading.local()


class CodecError(ValueError):
    """A stored array that does not decode to what its record says."""


def _compressor(level: int) -> zstandard.ZstdCompressor:
    cache = getattr(_local, "cctx", None)
    if cache is None:
        cache = _local.cctx = {}
    if level not in cache:
        # write_content_size lets any zstd reader size the output; the frame checksum (xxh64, 4 bytes) makes a
        # flipped bit inside a member fail to decode in a loader that never rehashes whole shards.
        cache[level] = zstandard.ZstdCompressor(level=level, write_content_size=True, write_checksum=True)
    return cache[level]


def _decompressor() -> zstandard.ZstdDecompressor:
    d = getattr(_local, "dctx", None)
    if d is None:
        d = _local.dctx = zstandard.ZstdDecompressor()
    return d


def encode_array(arr: np.ndarray, *, filter: str = DEFAULT_FILTER, level: int = DEFAULT_LEVEL) -> tuple[bytes, dict[str, Any]]:
    """Compress a 2-D array; returns the payload and its ``storage`` description (without member/divisor)."""
    if filter not in FILTERS:
        raise ValueError(f"unknown filter {filter!r}; expected one of {FILTERS}")
    arr = np.ascontiguousarray(arr)
    le = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
    raw = le.view(np.uint8).reshape(-1)
    if filter == "shuffle" and le.dtype.itemsize > 1:
        raw = np.ascontiguousarray(raw.reshape(-1, le.dtype.itemsize).T)
    payload = _compressor(level).compress(raw.tobytes())
    return payload, {"codec": "zstd", "dtype": le.dtype.str, "shape": [int(s) for s in arr.shape], "filter": filter}


def decode_array(payload: bytes, storage: dict[str, Any]) -> np.ndarray:
    """Inverse of :func:`encode_array`; raises :class:`CodecError` on any mismatch."""
    if storage.get("codec") != "zstd":
        raise CodecError(f"unsupported codec {storage.get('codec')!r}")
    try:
        dtype = np.dtype(storage["dtype"])
        shape = tuple(int(s) for s in storage["shape"])
        filt = storage.get("filter", "none")
    except (KeyError, TypeError) as e:
        raise CodecError(f"storage record incomplete: {e}") from e
    if dtype.kind not in "uif" or dtype.hasobject:
        raise CodecError(f"refusing dtype {dtype}")
    expected = int(np.prod(shape)) * dtype.itemsize
    try:
        raw = _decompressor().decompress(payload, max_output_size=expected)
    except zstandard.ZstdError as e:
        raise CodecError(f"zstd: {e}") from e
    if len(raw) != expected:
        raise CodecError(f"decoded {len(raw)} bytes, record says {shape}×{dtype} = {expected}")
    a = np.frombuffer(raw, np.uint8)
    if filt == "shuffle" and dtype.itemsize > 1:
        a = a.reshape(dtype.itemsize, -1).T.reshape(-1)
    elif filt not in FILTERS:
        raise CodecError(f"unknown filter {filt!r}")
    return np.ascontiguousarray(a).view(dtype).reshape(shape)


def float_dtype_for(name: str) -> np.dtype:
    names = {"f16": np.dtype("<f2"), "f32": np.dtype("<f4")}
    if name not in names:
        raise ValueError(f"float storage must be one of {sorted(names)}, got {name!r}")
    return names[name]


def depth_from_storage(payload: bytes, storage: dict[str, Any]) -> np.ndarray:
    """Decode a depth member to float32 metres, invalid = 0."""
    return stored_to_metres(stored_depth(payload, storage), storage)


def stored_depth(payload: bytes, storage: dict[str, Any]) -> np.ndarray:
    """Decode a depth member to the stored array (integer codes or floats), checked against its record."""
    arr = decode_array(payload, storage)
    if arr.dtype.kind in "ui":
        depth_divisor(storage)
    return arr


def depth_divisor(storage: dict[str, Any]) -> float:
    """The positive divisor of integer depth (metres = codes / divisor)."""
    divisor = storage.get("divisor")
    if not divisor or divisor <= 0:
        raise CodecError("integer depth without a positive divisor")
    return divisor


def stored_to_metres(arr: np.ndarray, storage: dict[str, Any]) -> np.ndarray:
    """The one decode of stored depth values to float32 metres (invalid = 0), for a whole frame or for any array
    of values in the frame's stored dtype."""
    if arr.dtype.kind in "ui":
        return codes_to_metres(arr, depth_divisor(storage))
    out = arr.astype(np.float32)
    out[~np.isfinite(out)] = 0.0
    return out
