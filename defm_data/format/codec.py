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
from typing import Any, Callable

import numpy as np
import zstandard

from .limits import max_decoded_bytes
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


#: the dtypes a stored array may have (little-endian, as FORMAT.md lists them)
ARRAY_DTYPES = ("|u1", "<u2", "<f2", "<f4")
#: integer depth divisors (codes per metre) a reader accepts: from km-coded to µm-coded sources
MIN_DIVISOR, MAX_DIVISOR = 1e-3, 1e7
# window of a frame without content size: enough for any level at our frame sizes, never more than 128 MiB
_MIN_STREAM_WINDOW, _MAX_STREAM_WINDOW = 1 << 23, 1 << 27


_DTYPES = {d: np.dtype(d) for d in ARRAY_DTYPES}


def array_layout(storage: Any, *, dtypes: tuple[str, ...] = ARRAY_DTYPES) -> tuple[np.dtype, tuple[int, int], str, int]:
    """``(dtype, shape, filter, decoded bytes)`` of a storage record; CodecError unless every field is sound.

    The decoded size is checked against :func:`~defm_data.format.limits.max_decoded_bytes` here, before any
    allocation, so a record claiming a huge shape costs nothing.
    """
    if not isinstance(storage, dict):
        raise CodecError(f"storage record is {type(storage).__name__}, not an object")
    if storage.get("codec") != "zstd":
        raise CodecError(f"unsupported codec {storage.get('codec')!r}")
    dt = storage.get("dtype")
    if not isinstance(dt, str) or dt not in dtypes:
        raise CodecError(f"dtype {dt!r} is not one of {list(dtypes)}")
    shape = storage.get("shape")
    # every sample read comes here: plain comparisons, no generator (``type(v) is int`` also refuses a bool)
    if (not isinstance(shape, (list, tuple)) or len(shape) != 2 or type(shape[0]) is not int
            or type(shape[1]) is not int or shape[0] < 1 or shape[1] < 1):
        raise CodecError(f"shape {shape!r} is not [height, width] of positive integers")
    filt = storage.get("filter", "none")
    if not isinstance(filt, str) or filt not in FILTERS:
        raise CodecError(f"unknown filter {filt!r}")
    dtype = _DTYPES.get(dt) or np.dtype(dt)
    expected = shape[0] * shape[1] * dtype.itemsize  # Python ints: no overflow
    limit = max_decoded_bytes()
    if expected > limit:
        raise CodecError(f"shape {shape} × {dt} = {expected} bytes exceeds the {limit}-byte limit "
                         f"(DEFM_MAX_DECODED_BYTES)")
    return dtype, (shape[0], shape[1]), filt, expected


def _decompress_bounded(payload: bytes, expected: int, what: Callable[[], str]) -> bytes | np.ndarray:
    """The frame's content, which must be exactly ``expected`` bytes; never allocates more than that.

    python-zstandard sizes its output from the frame header, so the header is read first: a frame declaring
    another size is refused unread, and one declaring none is stream-decoded into a buffer of ``expected``
    bytes that stops at the first byte too many.
    """
    try:
        params = zstandard.get_frame_parameters(payload)
    except zstandard.ZstdError as e:
        raise CodecError(f"not a zstd frame ({e})") from e
    declared = params.content_size
    if declared != zstandard.CONTENTSIZE_UNKNOWN:
        if declared != expected:
            raise CodecError(f"zstd frame declares {declared} bytes, {what()} = {expected}")
        try:
            return _decompressor().decompress(payload, max_output_size=expected)
        except zstandard.ZstdError as e:
            raise CodecError(f"zstd: {e}") from e
    window = min(max(_MIN_STREAM_WINDOW, 1 << max(expected - 1, 1).bit_length()), _MAX_STREAM_WINDOW)
    out = np.empty(expected, np.uint8)  # pages are committed only as they are written
    view = memoryview(out)
    got = 0
    try:
        reader = zstandard.ZstdDecompressor(max_window_size=window).stream_reader(payload, read_across_frames=False)
        while got < expected:
            n = reader.readinto(view[got:])
            if not n:
                break
            got += n
        if got == expected and reader.read(1):  # also finishes the frame, which checks its checksum
            raise CodecError(f"zstd frame decodes to more than {what()} = {expected} bytes")
    except zstandard.ZstdError as e:
        raise CodecError(f"zstd: {e}") from e
    if got != expected:
        raise CodecError(f"decoded {got} bytes, {what()} = {expected}")
    return out


def decode_array(payload: bytes, storage: dict[str, Any], *, dtypes: tuple[str, ...] = ARRAY_DTYPES) -> np.ndarray:
    """Inverse of :func:`encode_array`; raises :class:`CodecError` on any mismatch, in bounded memory."""
    dtype, shape, filt, expected = array_layout(storage, dtypes=dtypes)
    # every sample read comes here: the message is made only for a frame that fails
    raw = _decompress_bounded(payload, expected, lambda: f"record says {list(shape)}×{dtype.str}")
    if len(raw) != expected:
        raise CodecError(f"decoded {len(raw)} bytes, record says {list(shape)}×{dtype.str} = {expected}")
    if filt != "shuffle" or dtype.itemsize == 1:
        return np.frombuffer(raw, dtype).reshape(shape)
    a = raw if isinstance(raw, np.ndarray) else np.frombuffer(raw, np.uint8)
    return np.ascontiguousarray(a.reshape(dtype.itemsize, -1).T.reshape(-1)).view(dtype).reshape(shape)


def check_divisor(divisor: Any) -> float:
    """A usable integer-depth divisor (codes per metre) or CodecError: a finite number in the accepted range."""
    if isinstance(divisor, bool) or not isinstance(divisor, (int, float)):
        raise CodecError(f"integer depth needs a numeric divisor, got {divisor!r}")
    if not (MIN_DIVISOR <= divisor <= MAX_DIVISOR):  # also refuses NaN and ±inf
        raise CodecError(f"divisor {divisor!r} outside [{MIN_DIVISOR:g}, {MAX_DIVISOR:g}]")
    return float(divisor)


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
    if arr.dtype.kind == "u":
        check_divisor(storage.get("divisor"))
    return arr


def stored_to_metres(arr: np.ndarray, storage: dict[str, Any]) -> np.ndarray:
    """The one decode of stored depth values to float32 metres (invalid = 0), for a whole frame or for any array
    of values in the frame's stored dtype."""
    if arr.dtype.kind == "u":
        return codes_to_metres(arr, check_divisor(storage.get("divisor")))
    out = arr.astype(np.float32)
    with np.errstate(invalid="ignore"):
        out[~((out > 0) & (out < np.inf))] = 0.0  # NaN, ±inf and negative values mean "no depth"
    return out
