"""Reading depth image files exactly as stored (no unit conversion here; converters apply units).

Every reader returns the raw array in its on-disk dtype, or raises :class:`DepthReadError` naming the file.
"""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from ..converter import SkipInput

DEPTH_SUFFIXES = (".png", ".npy", ".pfm", ".tif", ".tiff", ".pgm")


class DepthReadError(SkipInput, ValueError):
    """A depth file that cannot be read. It is a ``SkipInput("unreadable", ...)``, so a converter lets it
    propagate and the engine records the input as skipped with this message."""

    def __init__(self, detail: str):
        super().__init__("unreadable", detail)

    def __str__(self) -> str:
        return self.detail


def read_png(path: str | Path, *, channels: str = "single") -> np.ndarray:
    """A PNG as stored: uint16 or uint8, H×W; ``channels="keep"`` keeps all channels (TartanAir v2, SHIFT)."""
    data = _read_bytes(path)
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise DepthReadError(f"{path}: not a decodable PNG")
    if channels == "keep" or arr.ndim == 2:
        return arr
    return single_channel(arr, path)


def single_channel(arr: np.ndarray, path: str | Path) -> np.ndarray:
    """H×W from H×W×C when all colour channels are equal (depth saved as grey RGB); else an error."""
    if arr.ndim == 2:
        return arr
    c = arr[..., :3] if arr.shape[2] >= 3 else arr
    if not all(np.array_equal(c[..., 0], c[..., i]) for i in range(1, c.shape[2])):
        raise DepthReadError(f"{path}: {arr.shape[2]}-channel image whose channels differ; not single-channel depth")
    return np.ascontiguousarray(c[..., 0])


def read_npy(path: str | Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)  # never unpickle
    except ValueError as e:
        raise DepthReadError(f"{path}: not a plain .npy array ({e})") from e
    except OSError as e:
        raise DepthReadError(f"{path}: {e}") from e
    if arr.dtype.kind not in "uif":
        raise DepthReadError(f"{path}: dtype {arr.dtype} is not numeric")
    return np.squeeze(arr)


_PFM_HEADER = re.compile(rb"^(P[fF])\s+(\d+)\s+(\d+)\s+(-?[0-9.eE+-]+)\s")


def read_pfm(path: str | Path) -> np.ndarray:
    """Portable float map: rows stored bottom-to-top; a negative scale means little-endian."""
    data = _read_bytes(path)
    m = _PFM_HEADER.match(data[:256])
    if not m:
        raise DepthReadError(f"{path}: not a PFM file (bad header)")
    kind, w, h, scale = m.group(1), int(m.group(2)), int(m.group(3)), float(m.group(4))
    ch = 3 if kind == b"PF" else 1
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    body = data[m.end():]
    need = w * h * ch * 4
    if len(body) < need:
        raise DepthReadError(f"{path}: PFM truncated ({len(body)} of {need} bytes)")
    arr = np.frombuffer(body[:need], dtype).reshape(h, w, ch)[::-1]
    arr = arr[..., 0] if ch == 1 else single_channel(np.ascontiguousarray(arr), path)
    return np.ascontiguousarray(arr.astype(np.float32))


def read_tiff(path: str | Path) -> np.ndarray:
    arr = cv2.imdecode(np.frombuffer(_read_bytes(path), np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise DepthReadError(f"{path}: not a decodable TIFF")
    return single_channel(arr, path)


def read_pgm_raw(path: str | Path, *, byteorder: str = ">") -> np.ndarray:
    """A binary PGM (P5) with its samples in the given byte order (the standard says big-endian; NYU's raw
    Kinect dumps are little-endian despite the header, so their converter passes ``"<"``)."""
    data = _read_bytes(path)
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        m = re.compile(rb"\s*(#[^\n]*\n\s*)*([^\s#]+)").match(data, pos)
        if not m:
            raise DepthReadError(f"{path}: bad PGM header")
        tokens.append(m.group(2))
        pos = m.end()
    if tokens[0] != b"P5":
        raise DepthReadError(f"{path}: not a binary PGM (magic {tokens[0]!r})")
    w, h, maxval = (int(t) for t in tokens[1:])
    pos += 1  # the single whitespace byte after maxval
    itemsize = 2 if maxval > 255 else 1
    need = w * h * itemsize
    body = data[pos:pos + need]
    if len(body) < need:
        raise DepthReadError(f"{path}: PGM truncated ({len(body)} of {need} bytes)")
    dt = np.dtype(f"{byteorder}u2") if itemsize == 2 else np.dtype("u1")
    return np.frombuffer(body, dt).reshape(h, w).astype(dt.newbyteorder("="))


def read_depth_file(path: str | Path) -> np.ndarray:
    suffix = Path(path).suffix.lower()
    if suffix == ".png":
        return read_png(path)
    if suffix == ".npy":
        return read_npy(path)
    if suffix == ".pfm":
        return read_pfm(path)
    if suffix in (".tif", ".tiff"):
        return read_tiff(path)
    if suffix == ".pgm":
        return read_pgm_raw(path)
    raise DepthReadError(f"{path}: unsupported depth file type {suffix!r}")


def _read_bytes(path: str | Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise DepthReadError(f"{path}: {e.strerror or e}") from e
