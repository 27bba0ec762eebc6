"""RVL ("run length, variable length") lossless depth codec of compressed_depth_image_transport.

Stream, as documented in ``shared/reference/depth_formats.md`` Part 2 (reimplemented from that definition):

* ``uint32 cols, uint32 rows`` (little-endian), then a stream of little-endian 32-bit words;
* the words carry 4-bit nibbles, read from the most significant end of each word;
* a VLE value is a run of nibbles, each with 3 data bits (least-significant group first) and a continuation
  bit (``0x8``) that is set on every nibble but the value's last;
* the values repeat ``{zero-run length, non-zero-run length, then one zigzag(delta) per non-zero pixel}``, where
  ``delta = current - previous non-zero value`` (``previous`` persists across runs and starts at 0), until
  ``rows * cols`` pixels are produced. ``zigzag(d) = (d << 1) ^ (d >> 31)``, undone by ``(p >> 1) ^ -(p & 1)``.

Both directions are vectorised with numpy: the stream is split into nibbles and VLE values in bulk; only the walk
over (zero run, non-zero run) pairs is a Python loop, one iteration per run, not per pixel.
"""
from __future__ import annotations

import struct

import numpy as np

from defm_data.convert.limits import check_pixels

#: nibble shifts inside one word, most significant nibble first
_SHIFTS = np.arange(28, -1, -4, dtype=np.uint32)
#: nibbles of the longest legitimate value (< 2**30); a longer one can only come from a corrupt stream
_MAX_NIBBLES = 10
#: refuse absurd sizes from a corrupt header before allocating anything (a 16k x 16k depth image is plenty)
MAX_PIXELS = 1 << 28


class RVLError(ValueError):
    """An RVL stream that does not decode; the message says why."""


def _zigzag(d: np.ndarray) -> np.ndarray:
    return (d << 1) ^ (d >> 63)  # int64 arithmetic shift: same bits as the int32 form for |d| < 2**31


def _unzigzag(p: np.ndarray) -> np.ndarray:
    return (p >> 1) ^ -(p & 1)


def _vle_nibbles(values: np.ndarray) -> np.ndarray:
    """Every value as its VLE nibbles, concatenated (uint8)."""
    v = values.astype(np.int64)
    count = np.ones(v.shape, np.int64)
    for k in range(1, _MAX_NIBBLES):
        count += (v >> (3 * k)) > 0
    first = np.cumsum(count) - count
    owner = np.repeat(np.arange(v.size), count)
    pos = np.arange(owner.size) - first[owner]
    nib = (v[owner] >> (3 * pos)) & 7
    more = pos < count[owner] - 1
    return (nib | (more << 3)).astype(np.uint8)


def encode_rvl(image: np.ndarray) -> bytes:
    """RVL bytes (``cols, rows`` then the word stream) of a 2-D integer image with values in 0..65535."""
    if image.ndim != 2:
        raise ValueError(f"RVL encodes 2-D images, got shape {image.shape}")
    if image.size > MAX_PIXELS:
        raise ValueError(f"RVL encodes at most {MAX_PIXELS} pixels, got {image.size}")
    if image.size and (image.min() < 0 or image.max() > 65535):
        raise ValueError("RVL encodes values in 0..65535")
    rows, cols = image.shape
    flat = image.reshape(-1).astype(np.int64)
    head = struct.pack("<II", cols, rows)
    if flat.size == 0:
        return head
    nz = flat != 0
    starts = np.concatenate(([0], np.flatnonzero(nz[1:] != nz[:-1]) + 1))
    lengths = np.diff(np.concatenate((starts, [flat.size])))
    is_nz = nz[starts]
    # runs strictly alternate; make them (zero, non-zero) pairs: a leading non-zero run gets a zero run of 0
    # before it, a trailing zero run gets a non-zero run of 0 after it (as the reference encoder writes them)
    if is_nz[0]:
        lengths = np.concatenate(([0], lengths))
    if len(lengths) % 2:
        lengths = np.concatenate((lengths, [0]))
    zeros, nonzeros = lengths[0::2], lengths[1::2]
    vals = flat[nz]
    deltas = _zigzag(vals - np.concatenate(([0], vals[:-1])))
    # value stream: z0, n0, n0 deltas, z1, n1, n1 deltas, ...
    pair_pos = 2 * np.arange(zeros.size) + np.concatenate(([0], np.cumsum(nonzeros)[:-1]))
    stream = np.empty(2 * zeros.size + deltas.size, np.int64)
    is_head = np.zeros(stream.size, bool)
    is_head[pair_pos] = True
    is_head[pair_pos + 1] = True
    stream[pair_pos] = zeros
    stream[pair_pos + 1] = nonzeros
    stream[~is_head] = deltas
    nib = _vle_nibbles(stream)
    nib = np.concatenate((nib, np.zeros(-nib.size % 8, np.uint8))).reshape(-1, 8).astype(np.uint32)
    words = (nib << _SHIFTS).sum(axis=1, dtype=np.uint32)
    return head + words.astype("<u4").tobytes()


def rvl_shape(data: bytes | memoryview) -> tuple[int, int]:
    """``(rows, cols)`` from the first 8 bytes of an RVL payload."""
    if len(data) < 8:
        raise RVLError(f"RVL payload of {len(data)} bytes is shorter than its 8-byte size header")
    cols, rows = struct.unpack_from("<II", data, 0)
    return rows, cols


def _values(body: bytes | memoryview) -> np.ndarray:
    """All complete VLE values of a word stream, in order (uint32).

    Legitimate values stay below 2**30 (run lengths <= MAX_PIXELS, zigzag deltas < 2**17), i.e. at most 10
    nibbles, so uint32 arithmetic is exact.
    """
    # little-endian words, most significant nibble first: reverse each word's bytes, then high nibble, low nibble
    b = np.frombuffer(body, np.uint8).reshape(-1, 4)[:, ::-1].reshape(-1)
    nib = np.empty(b.size * 2, np.uint8)
    nib[0::2] = b >> 4
    nib[1::2] = b & 15
    last = np.flatnonzero(nib < 8)  # every value's final nibble (no continuation bit); padding ends as zeros
    value = (nib[last] & 7).astype(np.uint32)
    # walk back from each final nibble over the continuation nibbles before it; most values have none, so the
    # working set shrinks fast (total work ~ number of nibbles)
    # (index arrays via flatnonzero + take: boolean-mask indexing is several times slower on irregular masks)
    sel = np.flatnonzero(last > 0)
    at = last.take(sel) - 1
    for _ in range(_MAX_NIBBLES - 1):
        more = np.flatnonzero(nib.take(at) >= 8)
        sel, at = sel.take(more), at.take(more)
        if sel.size == 0:
            return value
        value[sel] = (value.take(sel) << np.uint32(3)) | (nib.take(at) & 7)
        keep = np.flatnonzero(at > 0)
        sel, at = sel.take(keep), at.take(keep) - 1
    if sel.size and bool((nib.take(at) >= 8).any()):
        raise RVLError(f"RVL stream holds a value longer than {_MAX_NIBBLES} nibbles (corrupt data)")
    return value


def decode_rvl(data: bytes | memoryview) -> np.ndarray:
    """The uint16 image (rows × cols) of an RVL payload; raises :class:`RVLError` on a corrupt stream."""
    rows, cols = rvl_shape(data)
    total = rows * cols
    if total == 0 or total > MAX_PIXELS:
        raise RVLError(f"RVL header gives an implausible size {cols}x{rows}")
    check_pixels(cols, rows, "RVL payload")
    body = memoryview(data)[8:]
    if len(body) % 4:
        raise RVLError(f"RVL stream of {len(body)} bytes is not a whole number of 32-bit words")
    vals = _values(body)
    seq = memoryview(np.ascontiguousarray(vals))  # single-item reads give Python ints, far cheaper than numpy's
    nvals = len(seq)
    heads: list[int] = []  # index of each pair's zero-run length in the value stream
    starts: list[int] = []  # first pixel of each non-zero run
    i = pix = 0
    while pix < total:  # one iteration per (zero run, non-zero run) pair
        if i + 2 > nvals:
            raise RVLError(f"RVL stream ends after {pix} of {total} pixels (truncated)")
        z, n = seq[i], seq[i + 1]
        if pix + z + n > total:
            raise RVLError(f"RVL runs overrun the image ({pix + z + n} > {total} pixels)")
        heads.append(i)
        starts.append(pix + z)
        i += 2 + n
        pix += z + n
    if i > nvals:
        raise RVLError("RVL stream ends inside a run of non-zero pixels (truncated)")
    h = np.asarray(heads, np.int64)
    counts = vals[h + 1].astype(np.int64)
    # the deltas are every value up to i that is not a run header; the non-zero pixels are the runs' ranges
    is_delta = np.ones(i, bool)
    is_delta[h] = False
    is_delta[h + 1] = False
    values = np.cumsum(_unzigzag(vals.take(np.flatnonzero(is_delta)).astype(np.int64)))
    if values.size and (values.min() < 0 or values.max() > 65535):
        raise RVLError("RVL values leave the uint16 range (corrupt data)")
    # pixel index of every non-zero value: its run's first pixel plus its place in the run
    first = np.asarray(starts, np.int64) - (np.cumsum(counts) - counts)
    out = np.zeros(total, np.uint16)
    out.put(np.repeat(first, counts) + np.arange(values.size, dtype=np.int64), values)
    return out.reshape(rows, cols)
