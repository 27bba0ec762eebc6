"""Point-cloud files → :class:`~.cloud.Cloud`: PCL ``.pcd``, ``.ply``, ``.npy`` (N×3 or more) and KITTI ``.bin``.

Every reader checks the point count its header declares against the file's size and the point limit before
allocating anything, and raises :class:`~.cloud.CloudError` naming the file (a counted skip) for a file that is
cut short, malformed or not what its name says.

* ``.pcd`` (PCL's format, pointclouds.org "The PCD (Point Cloud Data) file format"): a text header (``FIELDS``,
  ``SIZE``, ``TYPE`` I/U/F, ``COUNT``, ``WIDTH``, ``HEIGHT``, ``POINTS``, ``DATA``) then ``ascii`` rows,
  ``binary`` little-endian point records (``SIZE · COUNT`` bytes per field, packed), or ``binary_compressed``:
  two uint32 (compressed and uncompressed size) and an LZF block that holds the fields one after another
  (every point's first field, then every point's second, ...). LZF is decoded by ``python-lzf`` where it is
  installed, else by :func:`lzf_decompress` here.
* ``.ply`` (Turk's format): ``format ascii | binary_little_endian | binary_big_endian 1.0``, an ``element vertex``
  with ``x``, ``y``, ``z`` properties; elements before it must be of fixed size in the binary formats.
* ``.npy``: a plain numeric array of N rows, columns x, y, z first (more columns are ignored); never unpickled.
* KITTI ``velodyne_points/data/*.bin``: float32 little-endian ``x, y, z, reflectance`` records.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from ...limits import check_file_size
from ..depthio import read_npy
from .cloud import Cloud, CloudError, check_point_count
from .pointcloud2 import RING_FIELDS

CLOUD_SUFFIXES = (".pcd", ".ply", ".npy", ".bin")
_MAX_HEADER = 1 << 16  # bytes of text header a .pcd / .ply may have
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_cloud(path: str | Path) -> Cloud:
    """The cloud in a ``.pcd``, ``.ply``, ``.npy`` or KITTI ``.bin`` file (by suffix)."""
    p = Path(path)
    suffix = p.suffix.lower()
    readers = {".pcd": read_pcd, ".ply": read_ply, ".npy": read_npy_cloud, ".bin": read_kitti_bin}
    if suffix not in readers:
        raise CloudError("unsupported_file", f"{p}: not a point-cloud file ({', '.join(CLOUD_SUFFIXES)})")
    return readers[suffix](p)


def _file_bytes(path: Path) -> bytes:
    try:
        size = check_file_size(path)
        if size == 0:
            raise CloudError("empty_file", f"{path}: empty file (0 bytes)")
        return path.read_bytes()
    except OSError as e:
        raise CloudError("unreadable", f"{path}: {e.strerror or e}") from None


def _header_lines(data: bytes, path: Path, end_keyword: bytes) -> tuple[list[str], int]:
    """The text header's lines up to and including the one starting with ``end_keyword``, and the offset of the
    byte after it."""
    pos = 0
    lines: list[str] = []
    while True:
        nl = data.find(b"\n", pos, pos + _MAX_HEADER)
        if nl < 0 or pos > _MAX_HEADER:
            raise CloudError("bad_header", f"{path}: no complete header (no {end_keyword.decode()} line)")
        raw = data[pos:nl].rstrip(b"\r")
        pos = nl + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise CloudError("bad_header", f"{path}: header bytes that are not ASCII") from None
        lines.append(line)
        if line.split(" ", 1)[0].encode() == end_keyword:
            return lines, pos


def _columns_from_struct(arr: np.ndarray, names: list[str]) -> Cloud:
    """x, y, z (and a ring) of a structured array, in its float precision."""
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        raise CloudError("no_xyz", f"no {'/'.join(missing)} field (fields: {', '.join(names)})")
    kinds = [arr.dtype[c] for c in "xyz"]
    dtype = np.float64 if any(k.itemsize == 8 or k.kind != "f" for k in kinds) else np.float32
    points = np.empty((arr.shape[0], 3), dtype)
    for i, c in enumerate("xyz"):
        points[:, i] = arr[c]
    ring = next((arr[r].astype(np.int64) for r in RING_FIELDS if r in names and arr.dtype[r].kind in "iu"), None)
    return Cloud(points, ring)


# ------------------------------------------------------------------------------------------------------------
# .pcd

def read_pcd(path: str | Path) -> Cloud:
    path = Path(path)
    data = _file_bytes(path)
    lines, start = _header_lines(data, path, b"DATA")
    head: dict[str, list[str]] = {}
    for line in lines:
        if line and not line.startswith("#"):
            key, *values = line.split()
            head[key.upper()] = values
    try:
        names = head["FIELDS"]
        sizes = [int(v) for v in head["SIZE"]]
        types = [t.upper() for t in head["TYPE"]]
        counts = [int(v) for v in head.get("COUNT", ["1"] * len(names))]
        width, height = int(head["WIDTH"][0]), int(head.get("HEIGHT", ["1"])[0])
        n = int(head.get("POINTS", [str(width * height)])[0])
        mode = head["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as e:
        raise CloudError("bad_header", f"{path}: malformed PCD header ({type(e).__name__}: {e})") from None
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise CloudError("bad_header", f"{path}: FIELDS, SIZE, TYPE and COUNT differ in length")
    check_point_count(n, str(path))
    if n != width * height:
        raise CloudError("bad_header", f"{path}: POINTS {n} is not WIDTH x HEIGHT = {width}x{height}")
    fmts = []
    for name, size, typ, count in zip(names, sizes, types, counts):
        if (typ, size) not in _PCD_TYPES or count < 1:
            raise CloudError("bad_header", f"{path}: field {name!r} has TYPE {typ} SIZE {size} COUNT {count}")
        fmts.append((name, "<" + _PCD_TYPES[(typ, size)], (count,)) if count > 1 else (name, "<" + _PCD_TYPES[(typ, size)]))
    # unique names: PCL writes padding fields as "_"
    seen: dict[str, int] = {}
    fields = []
    for f in fmts:
        k = seen.get(f[0], 0)
        seen[f[0]] = k + 1
        fields.append((f[0] if k == 0 else f"{f[0]}__{k}",) + f[1:])
    st = np.dtype(fields)
    body = memoryview(data)[start:]
    if mode == "ascii":
        arr = _pcd_ascii(body, st, n, path)
    elif mode == "binary":
        need = n * st.itemsize
        if len(body) < need:
            raise CloudError("truncated", f"{path}: {len(body)} data bytes, {n} points of {st.itemsize} need {need}")
        arr = np.frombuffer(body, st, count=n)
    elif mode == "binary_compressed":
        arr = _pcd_compressed(body, st, n, path)
    else:
        raise CloudError("bad_header", f"{path}: DATA {mode!r} (expected ascii, binary or binary_compressed)")
    try:
        return _columns_from_struct(arr, list(st.names))
    except CloudError as e:
        raise CloudError(e.reason, f"{path}: {e.detail}") from None


def _pcd_ascii(body: memoryview, st: np.dtype, n: int, path: Path) -> np.ndarray:
    per_point = sum(int(np.prod(st[name].shape)) if st[name].shape else 1 for name in st.names)
    text = bytes(body)
    try:
        values = np.array(text.split(), dtype=np.float64) if text.strip() else np.zeros(0)
    except ValueError as e:
        raise CloudError("bad_data", f"{path}: ascii data that is not numbers ({e})") from None
    if values.size < n * per_point:
        raise CloudError("truncated", f"{path}: {values.size} ascii values, {n} points of {per_point} need "
                                      f"{n * per_point}")
    flat = values[:n * per_point].reshape(n, per_point)
    arr = np.zeros(n, st)
    col = 0
    for name in st.names:
        k = int(np.prod(st[name].shape)) if st[name].shape else 1
        arr[name] = flat[:, col] if k == 1 else flat[:, col:col + k]
        col += k
    return arr


def _pcd_compressed(body: memoryview, st: np.dtype, n: int, path: Path) -> np.ndarray:
    if len(body) < 8:
        raise CloudError("truncated", f"{path}: binary_compressed data without its two size words")
    packed, unpacked = struct.unpack_from("<II", body, 0)
    if unpacked != n * st.itemsize:
        raise CloudError("bad_data", f"{path}: compressed block unpacks to {unpacked} bytes, {n} points of "
                                     f"{st.itemsize} bytes are {n * st.itemsize}")
    if len(body) - 8 < packed:
        raise CloudError("truncated", f"{path}: compressed block of {packed} bytes, the file holds {len(body) - 8}")
    raw = decompress_lzf(bytes(body[8:8 + packed]), unpacked, where=str(path))
    arr = np.empty(n, st)
    pos = 0
    for name in st.names:  # field-major: all points' values of one field, then the next field
        sub = st[name]
        size = n * sub.itemsize
        arr[name] = np.frombuffer(raw, sub.base, count=n * max(1, int(np.prod(sub.shape))), offset=pos).reshape(
            (n,) + sub.shape)
        pos += size
    return arr


def decompress_lzf(data: bytes, size: int, *, where: str = "LZF block") -> bytes:
    """An LZF block that decompresses to exactly ``size`` bytes (python-lzf where installed)."""
    try:
        import lzf  # python-lzf: liblzf in C
    except ImportError:
        return lzf_decompress(data, size, where=where)
    out = lzf.decompress(data, size + 1) if size else b""
    if out is None or len(out) != size:
        raise CloudError("bad_data", f"{where}: LZF data does not decompress to {size} bytes")
    return out


def lzf_decompress(data: bytes, size: int, *, where: str = "LZF block") -> bytes:
    """liblzf's format, in Python: a control byte < 32 starts a literal run of ``ctrl + 1`` bytes; otherwise its
    top 3 bits are a length (7: one more length byte follows) and, with the next byte, a back-reference distance.
    Refuses data that would write past ``size`` or reference before the start."""
    out = bytearray(size)
    i = o = 0
    n = len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:
            run = ctrl + 1
            if i + run > n or o + run > size:
                raise CloudError("bad_data", f"{where}: LZF literal run past the end")
            out[o:o + run] = data[i:i + run]
            i += run
            o += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise CloudError("bad_data", f"{where}: LZF back-reference cut short")
            length += data[i]
            i += 1
        if i >= n:
            raise CloudError("bad_data", f"{where}: LZF back-reference cut short")
        ref = o - ((ctrl & 0x1F) << 8) - data[i] - 1
        i += 1
        length += 2
        if ref < 0 or o + length > size:
            raise CloudError("bad_data", f"{where}: LZF back-reference outside the output")
        for k in range(length):  # may overlap its own output: byte by byte
            out[o + k] = out[ref + k]
        o += length
    if o != size:
        raise CloudError("bad_data", f"{where}: LZF data decompresses to {o} bytes, not {size}")
    return bytes(out)


# ------------------------------------------------------------------------------------------------------------
# .ply

def read_ply(path: str | Path) -> Cloud:
    path = Path(path)
    data = _file_bytes(path)
    if not data.startswith(b"ply"):
        raise CloudError("bad_header", f"{path}: not a PLY file (no 'ply' magic)")
    lines, start = _header_lines(data, path, b"end_header")
    fmt = ""
    elements: list[tuple[str, int, list[tuple[str, str | None, str]]]] = []  # name, count, [(prop, list_count, type)]
    try:
        for line in lines[1:]:
            words = line.split()
            if not words or words[0] in ("comment", "obj_info", "end_header"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property":
                if not elements:
                    raise ValueError("property before any element")
                if words[1] == "list":
                    elements[-1][2].append((words[4], _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
                else:
                    elements[-1][2].append((words[2], None, _PLY_TYPES[words[1]]))
    except (IndexError, ValueError, KeyError) as e:
        raise CloudError("bad_header", f"{path}: malformed PLY header ({type(e).__name__}: {e})") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise CloudError("bad_header", f"{path}: PLY format {fmt!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise CloudError("no_xyz", f"{path}: no vertex element (elements: {', '.join(names) or 'none'})")
    body = memoryview(data)[start:]
    order = ">" if fmt == "binary_big_endian" else "<"
    offset = 0
    rows_before = 0
    for name, count, props in elements:
        if name == "vertex":
            check_point_count(count, str(path))
            if any(p[1] is not None for p in props):
                raise CloudError("bad_header", f"{path}: list properties in the vertex element")
            st = np.dtype([(p[0], order + p[2]) for p in props])
            try:
                if fmt == "ascii":
                    arr = _ply_ascii(body, rows_before, count, st, path)
                else:
                    need = count * st.itemsize
                    if len(body) - offset < need:
                        raise CloudError("truncated", f"{path}: {len(body) - offset} bytes left, {count} vertices "
                                                      f"of {st.itemsize} bytes need {need}")
                    arr = np.frombuffer(body, st, count=count, offset=offset)
                return _columns_from_struct(arr, list(st.names))
            except CloudError as e:
                raise CloudError(e.reason, e.detail if e.detail.startswith(str(path)) else f"{path}: {e.detail}") \
                    from None
        if fmt != "ascii":
            if any(p[1] is not None for p in props):
                raise CloudError("bad_header", f"{path}: element {name!r} with list properties before the vertices")
            offset += count * sum(np.dtype(p[2]).itemsize for p in props)
        rows_before += count
    raise AssertionError("unreachable")


def _ply_ascii(body: memoryview, skip_rows: int, count: int, st: np.dtype, path: Path) -> np.ndarray:
    rows = bytes(body).split(b"\n", skip_rows + count)
    if len(rows) < skip_rows + count:
        raise CloudError("truncated", f"{path}: {len(rows)} data lines, {skip_rows + count} needed")
    try:
        values = np.array(b" ".join(rows[skip_rows:skip_rows + count]).split(), np.float64)
    except ValueError as e:
        raise CloudError("bad_data", f"{path}: ascii vertices that are not numbers ({e})") from None
    k = len(st.names)
    if values.size != count * k:
        raise CloudError("bad_data", f"{path}: {values.size} vertex values, {count} x {k} expected")
    flat = values.reshape(count, k)
    arr = np.zeros(count, st)
    for i, name in enumerate(st.names):
        arr[name] = flat[:, i]
    return arr


# ------------------------------------------------------------------------------------------------------------
# .npy and KITTI .bin

def read_npy_cloud(path: str | Path) -> Cloud:
    path = Path(path)
    arr = read_npy(path)  # header checked against the file size and the limit; never unpickled
    if arr.ndim == 1 and arr.size >= 3 and arr.size <= 16:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise CloudError("bad_shape", f"{path}: array of shape {arr.shape}, expected N x 3 or more (x, y, z, ...)")
    dtype = np.float32 if arr.dtype == np.float32 else np.float64
    return Cloud(np.ascontiguousarray(arr[:, :3], dtype))


def read_kitti_bin(path: str | Path) -> Cloud:
    """KITTI raw ``velodyne_points/data/*.bin``: float32 x, y, z, reflectance per point, little-endian."""
    path = Path(path)
    try:
        size = os.stat(path).st_size
    except OSError as e:
        raise CloudError("unreadable", f"{path}: {e.strerror or e}") from None
    if size == 0:
        raise CloudError("empty_file", f"{path}: empty file (0 bytes)")
    if size % 16:
        raise CloudError("truncated", f"{path}: {size} bytes is not a whole number of 16-byte points "
                                      "(float32 x, y, z, reflectance)")
    check_point_count(size // 16, str(path))
    try:
        raw = np.fromfile(path, "<f4")
    except OSError as e:
        raise CloudError("unreadable", f"{path}: {e.strerror or e}") from None
    if raw.size * 4 != size:
        raise CloudError("truncated", f"{path}: read {raw.size * 4} of {size} bytes")
    return Cloud(np.ascontiguousarray(raw.reshape(-1, 4)[:, :3]))
