"""Shared pieces of the real-sensor converters (``converters/{sun3d,kitti,tum,...}.py``).

* :func:`rotate_right_3` — the SUN3D / SUN RGB-D bit rotation;
* side-file parsers that raise :class:`SideFileError` naming the file: whitespace matrices (``intrinsics.txt``,
  ScanNet ``intrinsic_depth.txt``), ARKit ``.pincam``, KITTI-style ``key: numbers`` calibration, Open3D
  ``camera_intrinsic.json``, ROS-style ``camera_info`` JSON/YAML;
* :class:`Uint16PngConverter` — the base of every "folder of uint16 PNGs with a fixed divisor" source: a subclass
  states its globs, divisor and invalid codes and overrides only the hooks that differ (side files, masks).

Integer depth stays integer all the way (codes + divisor, bit-exact); only masks zero codes.
"""
from __future__ import annotations

import math
import os
import re
import stat
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterator, TypeVar

import numpy as np

from ..converter import Converter, SkipInput
from .depthio import read_png
from ...format.bounded import parse_json, parse_yaml
from ...format.sample import DEFAULT_MAX_DEPTH_M, DepthSample, Intrinsics, from_raw

T = TypeVar("T")


class SideFileError(ValueError):
    """A calibration / intrinsics / index file that is missing or malformed (the message names it)."""

    def __init__(self, message: str, *, missing: bool = False):
        super().__init__(message)
        self.missing = missing


# ---------------------------------------------------------------------------------------------------------
# encodings

def rotate_right_3(raw: np.ndarray) -> np.ndarray:
    """SUN3D / SUN RGB-D depth: the stored uint16 is the millimetre value rotated left by 3 bits; undo it.

    ``d = (v >> 3) | (v << 13)`` within 16 bits (SUN3Dsfm ``depthRead.m``).
    """
    if raw.dtype != np.uint16:
        raise ValueError(f"bit-rotated depth must be uint16, got {raw.dtype}")
    v = raw.astype(np.uint32)
    return (((v >> 3) | (v << 13)) & 0xFFFF).astype(np.uint16)


def natural_key(text: str) -> list[Any]:
    """Sort key that orders ``2.png`` before ``10.png`` (frame files without zero padding, e.g. ScanNet exports)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


def stem_timestamp(name: str) -> float | None:
    """The number after the last ``_`` of a file stem (``41069021_305.244.png`` → 305.244), else None."""
    stem = name.rsplit(".", 1)[0] if name.endswith((".png", ".pincam")) else name
    try:
        return float(stem.rsplit("_", 1)[-1])
    except ValueError:
        return None


# ---------------------------------------------------------------------------------------------------------
# side files

#: the largest side file (calibration, intrinsics, a frame list) read into memory
MAX_SIDE_FILE_BYTES = 1 << 26


def read_text(path: Path) -> str:
    """A side file as text, refused unread when it is not a regular file or holds over ``MAX_SIDE_FILE_BYTES``."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise SideFileError(f"{path}: not a regular file")
        if st.st_size > MAX_SIDE_FILE_BYTES:
            raise SideFileError(f"{path}: {st.st_size} bytes, over the {MAX_SIDE_FILE_BYTES}-byte limit for a "
                                "side file")
        return Path(path).read_text(encoding="utf-8", errors="strict")
    except (FileNotFoundError, NotADirectoryError):
        raise SideFileError(f"{path}: missing", missing=True) from None
    except (OSError, UnicodeDecodeError) as e:
        raise SideFileError(f"{path}: unreadable ({e})") from None


def read_json(path: Path) -> Any:
    """A side file's JSON (:func:`read_text`, then bounded parsing: :mod:`defm_data.format.bounded`)."""
    return parse_json(read_text(path), str(path), max_bytes=MAX_SIDE_FILE_BYTES, error=SideFileError)


_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def read_numbers(path: Path) -> np.ndarray:
    """Every number in a whitespace/comma separated text file, as float64 (comment lines with ``#`` skipped)."""
    lines = [ln.split("#", 1)[0] for ln in read_text(path).splitlines()]
    tokens = " ".join(lines).replace(",", " ").split()
    try:
        return np.array([float(t) for t in tokens], np.float64)
    except ValueError as e:
        raise SideFileError(f"{path}: not a plain list of numbers ({e})") from None


def intrinsics_from_matrix(m: np.ndarray, *, where: str = "matrix") -> Intrinsics:
    """fx, fy, cx, cy from a 3×3 K, a 3×4 projection P or a 4×4 homogeneous K (ScanNet); 9/12/16 flat values too."""
    a = np.asarray(m, np.float64)
    if a.ndim == 1:
        shapes = {9: (3, 3), 12: (3, 4), 16: (4, 4)}
        if a.size not in shapes:
            raise SideFileError(f"{where}: expected 9, 12 or 16 numbers for a camera matrix, got {a.size}")
        a = a.reshape(shapes[a.size])
    if a.shape not in ((3, 3), (3, 4), (4, 4)):
        raise SideFileError(f"{where}: camera matrix of shape {a.shape}")
    fx, fy, cx, cy = a[0, 0], a[1, 1], a[0, 2], a[1, 2]
    if not (fx > 0 and fy > 0 and math.isfinite(cx) and math.isfinite(cy)) or abs(a[2, 2] - 1.0) > 1e-6:
        raise SideFileError(f"{where}: not a pinhole camera matrix: {a.tolist()}")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy))


def read_matrix_intrinsics(path: Path) -> Intrinsics:
    """A text file holding K (3×3), P (3×4) or a 4×4 matrix, row-major (SUN3D/SUN RGB-D ``intrinsics.txt``,
    ScanNet ``intrinsic_depth.txt``)."""
    return intrinsics_from_matrix(read_numbers(path), where=str(path))


def read_pincam(path: Path) -> tuple[int, int, Intrinsics]:
    """ARKitScenes ``.pincam``: one line ``width height fx fy cx cy``."""
    v = read_numbers(path)
    if v.size != 6:
        raise SideFileError(f"{path}: a .pincam holds 6 numbers (w h fx fy cx cy), found {v.size}")
    w, h, fx, fy, cx, cy = v.tolist()
    if not (w >= 1 and h >= 1 and fx > 0 and fy > 0):
        raise SideFileError(f"{path}: implausible pincam values {v.tolist()}")
    return int(round(w)), int(round(h)), Intrinsics(fx, fy, cx, cy)


def read_calib_kv(path: Path) -> dict[str, np.ndarray]:
    """KITTI-style calibration (``P_rect_02: 7.2e+02 0 ...``): key → float64 vector. Lines whose values are
    not all numbers (``calib_time: 09-Jan-2012 13:57:47``) are left out."""
    out: dict[str, np.ndarray] = {}
    for line in read_text(path).splitlines():
        if ":" not in line:
            continue
        key, _, value = line.partition(":")
        try:
            out[key.strip()] = np.array([float(t) for t in value.split()], np.float64)
        except ValueError:
            continue
    if not out:
        raise SideFileError(f"{path}: no 'key: numbers' lines (not a KITTI-style calibration file)")
    return out


def calib_matrix(calib: dict[str, np.ndarray], key: str, shape: tuple[int, int], *, where: str) -> np.ndarray:
    if key not in calib:
        raise SideFileError(f"{where}: no {key} (has {', '.join(sorted(calib))})")
    v = calib[key]
    if v.size != shape[0] * shape[1]:
        raise SideFileError(f"{where}: {key} has {v.size} values, expected {shape[0] * shape[1]}")
    return v.reshape(shape)


def read_open3d_intrinsics(path: Path) -> tuple[int, int, Intrinsics]:
    """Open3D ``camera_intrinsic.json``: ``{"width", "height", "intrinsic_matrix": 9 values column-major}``."""
    data = read_json(path)
    try:
        w, h = int(data["width"]), int(data["height"])
        m = np.asarray(data["intrinsic_matrix"], np.float64).reshape(3, 3).T  # column-major on disk
    except (KeyError, TypeError, ValueError) as e:
        raise SideFileError(f"{path}: not an Open3D camera_intrinsic.json ({e})") from None
    return w, h, intrinsics_from_matrix(m, where=str(path))


def camera_info_intrinsics(data: Any, *, where: str) -> tuple[int | None, int | None, Intrinsics]:
    """K from a ROS-style camera_info mapping, found at the top level or under ``camera_info``:
    ``K``/``k`` (9 values, row-major) or ``camera_matrix: {data: [...]}`` (camera_calibration YAML), or plain
    ``fx, fy, cx, cy`` keys. Returns (width, height, intrinsics); width/height None when absent."""
    if isinstance(data, dict) and isinstance(data.get("camera_info"), dict):
        data = data["camera_info"]
    if not isinstance(data, dict):
        raise SideFileError(f"{where}: expected a mapping with camera info")
    k: Any = None
    for name in ("K", "k", "intrinsic_matrix"):
        if name in data:
            k = data[name]
            break
    if k is None and isinstance(data.get("camera_matrix"), dict):
        k = data["camera_matrix"].get("data")
    try:
        if k is not None:
            intr = intrinsics_from_matrix(np.asarray(k, np.float64).reshape(-1), where=where)
        elif all(n in data for n in ("fx", "fy", "cx", "cy")):
            intr = Intrinsics(float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]))
        else:
            raise SideFileError(f"{where}: no K / k / camera_matrix / fx,fy,cx,cy (keys {sorted(data)})")
        w = data.get("width", data.get("image_width"))
        h = data.get("height", data.get("image_height"))
        return (int(w) if w is not None else None), (int(h) if h is not None else None), intr
    except SideFileError:
        raise
    except (TypeError, ValueError) as e:
        raise SideFileError(f"{where}: bad camera info ({e})") from None


def read_mapping_file(path: Path) -> Any:
    """A JSON or YAML file (``yaml.safe_load`` only: never constructs objects; sizes, nesting and aliases
    bounded)."""
    if path.suffix.lower() == ".json" or path.name == ".zattrs":
        return read_json(path)
    return parse_yaml(read_text(path), str(path), max_bytes=MAX_SIDE_FILE_BYTES, error=SideFileError)


def fit_intrinsics(intr: Intrinsics, calib_wh: tuple[int, int] | None, image_wh: tuple[int, int]) -> Intrinsics:
    """Intrinsics for the image size actually read: unchanged when the calibration's size matches (or is
    unknown), else rescaled (pixel-centre convention), e.g. a full-size calibration for half-size maps."""
    if calib_wh is None or tuple(calib_wh) == tuple(image_wh):
        return intr
    return intr.scaled(image_wh[0] / calib_wh[0], image_wh[1] / calib_wh[1])


# ---------------------------------------------------------------------------------------------------------
# the base class

class Uint16PngConverter(Converter):
    """A source whose depth is a tree of uint16 PNGs, metres = code / divisor.

    Subclasses set ``patterns`` (globs relative to the root), ``divisor``, ``invalid_codes`` and
    ``source_encoding`` and override hooks where the source differs: :meth:`decode` (bit rotation),
    :meth:`divisor_for` (per-frame factor), :meth:`intrinsics_for` (side files), :meth:`invalid_mask`
    (confidence maps), :meth:`sensor_for`, :meth:`encoding_for`, :meth:`split_for`, :meth:`labels_for`,
    :meth:`extra_for`.
    """

    kind = "real"
    patterns: ClassVar[tuple[str, ...]] = ()
    divisor: ClassVar[float] = 1000.0
    invalid_codes: ClassVar[tuple[int, ...]] = ()
    source_encoding: ClassVar[str] = "uint16 png"
    sensor: ClassVar[str | None] = None  # null in the record when the source does not say

    def __init__(self, root: Path | None, options: Any = None):
        self._cache: dict[Any, Any] = {}
        super().__init__(root, options)

    # enumeration -------------------------------------------------------------------------------------------
    def item_patterns(self) -> tuple[str, ...]:
        return self.patterns

    def accept(self, item: str) -> bool:
        """Last filter on enumerated files (e.g. the chosen cameras)."""
        return True

    def items(self) -> list[str]:
        found: set[str] = set()
        for pattern in self.item_patterns():
            found.update(p for p in self.rel_items(pattern) if p.lower().endswith(".png"))
        return sorted(it for it in found if self.accept(it))

    # hooks -------------------------------------------------------------------------------------------------
    def decode(self, raw: np.ndarray, item: str) -> np.ndarray:
        """Stored uint16 → codes in the native unit (identity unless the source packs its values)."""
        return raw

    def divisor_for(self, item: str) -> float:
        return float(self.divisor)

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        return None

    def invalid_mask(self, item: str, codes: np.ndarray) -> np.ndarray | None:
        """Boolean map of pixels to invalidate beyond ``invalid_codes`` (confidence maps), or None."""
        return None

    def sensor_for(self, item: str) -> str | None:
        return self.sensor

    def encoding_for(self, item: str) -> str:
        return self.source_encoding

    def split_for(self, item: str) -> str:
        return str(getattr(self.options, "split", "train"))

    def labels_for(self, item: str) -> dict[str, Any]:
        return {}

    def extra_for(self, item: str) -> dict[str, Any]:
        return {}

    def max_depth_for(self, item: str) -> float:
        return float(getattr(self.options, "max_depth", DEFAULT_MAX_DEPTH_M))

    # helpers -----------------------------------------------------------------------------------------------
    @property
    def base(self) -> Path:
        """The folder items are relative to (the root, or the folder of a single-file root)."""
        assert self.root is not None
        return self.root if self.root.is_dir() else self.root.parent

    def cached(self, key: Any, make: Callable[[], T], *, deps: tuple[Path, ...] = ()) -> T:
        """``make()`` once per converter instance and state of the files in ``deps`` (a work unit reads many
        frames of one scene; the engine may reuse an instance for a later conversion, so a side file that was
        added or changed since is read again). A :class:`SideFileError` is cached like a result."""
        full = (key, tuple(_stat_signature(p) for p in deps))
        if full not in self._cache:
            try:
                self._cache[full] = make()
            except SideFileError as e:
                self._cache[full] = e
        value = self._cache[full]
        if isinstance(value, SideFileError):
            raise value
        return value

    def required_side(self, path: Path, parse: Callable[[Path], T], *, reason: str, item: str) -> T:
        """A side file the input needs: any failure skips the input with ``reason`` (counted in the manifest).
        ``parse`` must be a plain function of the path (it is part of the cache key)."""
        try:
            return self.cached((parse, str(path)), lambda: parse(path), deps=(path,))
        except SideFileError as e:
            raise SkipInput(reason, f"{item}: {e}") from None

    def optional_side(self, path: Path, parse: Callable[[Path], T]) -> T | None:
        """A side file that may be absent: None when missing; malformed still skips the input (bad_side_file)."""
        try:
            return self.cached((parse, str(path)), lambda: parse(path), deps=(path,))
        except SideFileError as e:
            if e.missing:
                return None
            raise SkipInput("bad_side_file", str(e)) from None

    def read_uint16(self, item: str) -> np.ndarray:
        raw = read_png(self.path(item))  # a DepthReadError is a SkipInput("unreadable")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise SkipInput("not_uint16", f"{item}: {raw.dtype} image of shape {raw.shape}; this source stores "
                                          "single-channel uint16 depth")
        return raw

    # reading -----------------------------------------------------------------------------------------------
    def read(self, item: str) -> Iterator[DepthSample]:
        codes = self.decode(self.read_uint16(item), item)
        h, w = codes.shape
        intr = self.intrinsics_for(item, (h, w))
        mask = self.invalid_mask(item, codes)
        if mask is not None:
            if mask.shape != codes.shape:
                raise SkipInput("mask_shape", f"{item}: mask of shape {mask.shape} for depth of shape {codes.shape}")
            codes = np.where(mask, np.uint16(0), codes)
        yield from_raw(codes, origin={"path": item}, divisor=self.divisor_for(item), invalid=self.invalid_codes,
                       source_encoding=self.encoding_for(item), sensor=self.sensor_for(item),
                       split=self.split_for(item), intrinsics=intr, labels=self.labels_for(item),
                       extra=self.extra_for(item), max_depth=self.max_depth_for(item))


def _stat_signature(path: Path) -> tuple[str, int, int] | tuple[str]:
    try:
        st = Path(path).stat()
    except OSError:
        return (str(path),)
    return (str(path), st.st_mtime_ns, st.st_size)


def find_part(item: str, names: tuple[str, ...] | set[str]) -> int | None:
    """Index of the last path component of ``item`` that is one of ``names`` (None when absent)."""
    parts = Path(item).parts
    for i in range(len(parts) - 1, -1, -1):
        if parts[i] in names:
            return i
    return None
