"""Reading depth image files exactly as stored (no unit conversion here; converters apply units).

Every reader returns the raw array in its on-disk dtype, or raises :class:`DepthReadError` naming the file.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..converter import SkipInput
from ..limits import check_file_size, check_pixels
from .imageheader import PnmHeader, image_size, pnm_header

DEPTH_SUFFIXES = (".png", ".npy", ".pfm", ".tif", ".tiff", ".pgm")


class DepthReadError(SkipInput, ValueError):
    """A depth file that cannot be read. It is a ``SkipInput`` (reason ``unreadable`` unless given), so a converter
    lets it propagate and the engine records the input as skipped with this message."""

    def __init__(self, detail: str, reason: str = "unreadable"):
        super().__init__(reason, detail)

    def __str__(self) -> str:
        return self.detail


def decode_image(data: bytes | memoryview, where: str | Path, *, flags: int = cv2.IMREAD_UNCHANGED,
                 what: str = "image") -> np.ndarray:
    """Decode image bytes with OpenCV after checking the size their header declares against the pixel limit.

    Every failure is a :class:`DepthReadError` naming ``where``: no bytes, a header this tool cannot read (so the
    size is unknown and nothing is decoded), too many pixels, or OpenCV refusing the data (``cv2.error`` included).
    """
    if len(data) == 0:
        raise DepthReadError(f"{where}: empty file (0 bytes)", reason="empty_file")
    size = image_size(data)
    if size is None:
        raise DepthReadError(f"{where}: not a {what} this tool can read (unrecognised header)")
    check_pixels(size[0], size[1], str(where))
    try:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as e:
        raise DepthReadError(f"{where}: OpenCV cannot decode this {what} ({_first_line(e)})") from None
    if arr is None:
        raise DepthReadError(f"{where}: not a decodable {what}")
    return arr


def read_png(path: str | Path, *, channels: str = "single") -> np.ndarray:
    """A PNG as stored: uint16 or uint8, H×W; ``channels="keep"`` keeps all channels (TartanAir v2, SHIFT)."""
    arr = decode_image(_read_bytes(path), path, what="PNG")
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
    """A plain numeric ``.npy`` array. The header is read first and checked against the file's size and the pixel
    limit, so a small file declaring a huge array allocates nothing; nothing is ever unpickled."""
    try:
        size = check_file_size(path)
        with open(path, "rb") as f:
            shape, fortran, dtype = _checked_npy_header(f, size, str(path))
            flat = np.fromfile(f, dtype=dtype, count=_count(shape))
    except OSError as e:
        raise DepthReadError(f"{path}: {e.strerror or e}") from None
    return np.squeeze(_shaped(flat, shape, fortran))


def read_npz_member(path: str | Path, name: str) -> np.ndarray:
    """Array ``name`` of a ``.npz`` archive, its header checked like :func:`read_npy`'s against the member's
    declared size and the pixel limit before anything is allocated."""
    import zipfile

    member = name if name.endswith(".npy") else f"{name}.npy"
    try:
        check_file_size(path)
        with zipfile.ZipFile(path) as z:
            try:
                info = z.getinfo(member)
            except KeyError:
                raise DepthReadError(f"{path}: no {name!r} in the archive (holds {', '.join(z.namelist()[:8])})",
                                     reason="missing_member") from None
            with z.open(info) as f:
                shape, fortran, dtype = _checked_npy_header(f, info.file_size, f"{path}::{member}")
                need = _count(shape) * dtype.itemsize
                data = f.read(need)
    except (OSError, zipfile.BadZipFile, EOFError) as e:
        raise DepthReadError(f"{path}: not a readable .npz ({e})") from None
    if len(data) != need:
        raise DepthReadError(f"{path}::{member}: truncated ({len(data)} of {need} bytes)", reason="truncated")
    return _shaped(np.frombuffer(data, dtype).copy(), shape, fortran)


def _count(shape: tuple[int, ...]) -> int:
    return int(np.prod(shape, dtype=np.int64)) if shape else 1


def _shaped(flat: np.ndarray, shape: tuple[int, ...], fortran: bool) -> np.ndarray:
    return flat.reshape(shape[::-1]).transpose() if fortran else flat.reshape(shape)


def _checked_npy_header(f, size: int, where: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """Read an ``.npy`` header from ``f`` (at its start) and refuse what would allocate more than the data holds:
    a dtype that is not plain numbers, a shape whose bytes exceed ``size``, more elements than the pixel limit."""
    fmt = np.lib.format
    if size == 0:
        raise DepthReadError(f"{where}: empty file (0 bytes)", reason="empty_file")
    start = f.tell()
    head = f.read(6)
    f.seek(start)
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(f)
        else:
            raise ValueError(f"format version {version} holds no plain numeric array")
    except ValueError as e:
        hint = " (a zip archive: an .npz saved under a .npy name?)" if head.startswith(b"PK") else ""
        raise DepthReadError(f"{where}: not a plain .npy array ({e}){hint}") from None
    if dtype.hasobject or dtype.kind not in "uif":
        raise DepthReadError(f"{where}: dtype {dtype} is not numeric")
    count = _count(shape)
    need = count * dtype.itemsize
    have = size - (f.tell() - start)
    if have < need:
        raise DepthReadError(f"{where}: .npy truncated: header declares {shape} {dtype} ({need} bytes), the file "
                             f"holds {have}", reason="truncated")
    check_pixels(0, 0, where, count=count)
    return shape, fortran, dtype


def read_pfm(path: str | Path) -> np.ndarray:
    """Portable float map: rows stored bottom-to-top; a negative scale means little-endian."""
    head, scale, body = _netpbm_samples(path, (b"PF", b"Pf"), "PFM")
    ch = 3 if head.magic == b"PF" else 1
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    samples = _exactly(body, head.width * head.height * ch * 4, path, "PFM")
    arr = np.frombuffer(samples, dtype).reshape(head.height, head.width, ch)[::-1]
    arr = arr[..., 0] if ch == 1 else single_channel(np.ascontiguousarray(arr), path)
    return np.ascontiguousarray(arr.astype(np.float32))


def read_tiff(path: str | Path) -> np.ndarray:
    return single_channel(decode_image(_read_bytes(path), path, what="TIFF"), path)


def read_pgm_raw(path: str | Path, *, byteorder: str = ">") -> np.ndarray:
    """A binary PGM (P5) with its samples in the given byte order (the standard says big-endian; NYU's raw
    Kinect dumps are little-endian despite the header, so their converter passes ``"<"``)."""
    head, maxval, body = _netpbm_samples(path, (b"P5",), "binary PGM")
    itemsize = 2 if maxval > 255 else 1
    samples = _exactly(body, head.width * head.height * itemsize, path, "PGM")
    dt = np.dtype(f"{byteorder}u2") if itemsize == 2 else np.dtype("u1")
    return np.frombuffer(samples, dt).reshape(head.height, head.width).astype(dt.newbyteorder("="))


def _netpbm_samples(path: str | Path, magics: tuple[bytes, ...], what: str) -> tuple[PnmHeader, float, memoryview]:
    """(header, its third value: maxval or scale, the bytes after it) of a PGM/PFM file, its size checked against
    the pixel limit before any sample is touched."""
    data = _read_bytes(path)
    head = pnm_header(data)
    if head is None:
        raise DepthReadError(f"{path}: not a {what} file (bad header)")
    if head.magic not in magics:
        raise DepthReadError(f"{path}: not a {what} (magic {head.magic!r})")
    try:
        third = float(head.third)
    except ValueError:
        raise DepthReadError(f"{path}: {what} header value {head.third!r} is not a number") from None
    check_pixels(head.width, head.height, str(path))
    return head, third, memoryview(data)[head.data_offset:]


def _exactly(body: memoryview, need: int, path: str | Path, what: str) -> memoryview:
    if len(body) < need:
        raise DepthReadError(f"{path}: {what} truncated ({len(body)} of {need} bytes)", reason="truncated")
    return body[:need]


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
    """The whole file, after checking its size (an image file larger than the pixel limit allows is refused)."""
    try:
        size = check_file_size(path)
        if size == 0:
            raise DepthReadError(f"{path}: empty file (0 bytes)", reason="empty_file")
        return Path(path).read_bytes()
    except OSError as e:
        raise DepthReadError(f"{path}: {e.strerror or e}") from e


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[-1].strip() if text else type(e).__name__
