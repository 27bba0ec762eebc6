"""``scannet``: ScanNet v2 (Dai et al. 2017), Structure Sensor depth: the ``.sens`` streams or exported PNGs.

Layout (the ScanNet v2 download)::

    ROOT/scans/scene0000_00/scene0000_00.sens       one stream per scan (also scans_test/, which becomes "test")
    ROOT/<export>/scene0000_00/depth/0.png          SensReader export: uint16 mm, frames numbered 0, 1, 2, ...
    ROOT/<export>/scene0000_00/intrinsic/intrinsic_depth.txt     4×4, row-major (or intrinsics_depth.txt)

``.sens`` (version 4, little-endian, ScanNet ``SensReader``): header = uint32 version, uint64 name length + sensor
name, four float32 4×4 matrices (intrinsic colour, extrinsic colour, intrinsic depth, extrinsic depth), int32
colour and depth compression (colour −1 unknown, 0 raw, 1 png, 2 jpeg; depth −1 unknown, 0 raw_ushort,
1 zlib_ushort, 2 occi_ushort), uint32 colour w, h, depth w, h, float32 depth_shift, uint64 frame count; then per
frame a float32 4×4 camera-to-world pose, uint64 colour and depth timestamps, uint64 colour and depth byte sizes,
the colour bytes and the depth bytes. Depth ``zlib_ushort`` inflates to uint16 H×W, metres = value / depth_shift
(1000), 0 = invalid; K = intrinsic_depth[:3, :3]. The stream is read frame by frame (colour bytes are skipped
with a seek, never loaded); one ``.sens`` is one input yielding all its frames, so a truncated stream keeps the
frames before the damage and records the skip. ``occi_ushort`` is not supported (skipped with its reason).

``--input-format auto`` takes the ``.sens`` files when the tree has any, else the exported PNG folders.
"""
from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

import numpy as np

from defm_data.convert.converter import ConversionError, ConverterOptions, SkipInput, option, register
from defm_data.convert.limits import check_pixels
from defm_data.convert.sources.common import (SideFileError, Uint16PngConverter, intrinsics_from_matrix, natural_key,
                                       read_matrix_intrinsics)
from defm_data.format.sample import DepthSample, Intrinsics, from_raw

SENS_VERSION = 4
COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
MAX_NAME = 4096
MAX_SIDE = 16384
_MAT = struct.Struct("<16f")
_FRAME_HEAD = struct.Struct("<16f4Q")  # pose, ts_color, ts_depth, color bytes, depth bytes


class SensFormatError(ValueError):
    """A .sens stream that does not follow the v4 layout (the message says where)."""


@dataclass(frozen=True)
class SensHeader:
    version: int
    sensor_name: str
    intrinsic_color: np.ndarray
    extrinsic_color: np.ndarray
    intrinsic_depth: np.ndarray
    extrinsic_depth: np.ndarray
    color_compression: str
    depth_compression: str
    color_width: int
    color_height: int
    depth_width: int
    depth_height: int
    depth_shift: float
    num_frames: int


@dataclass(frozen=True)
class SensFrame:
    index: int
    camera_to_world: np.ndarray
    timestamp_color: int
    timestamp_depth: int
    depth: np.ndarray  # uint16 (depth_height, depth_width), units of 1/depth_shift m


def _read_exact(f: BinaryIO, n: int, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise SensFormatError(f"truncated in {what} (needed {n} bytes, got {len(data)})")
    return data


def read_sens_header(f: BinaryIO) -> SensHeader:
    (version,) = struct.unpack("<I", _read_exact(f, 4, "the version"))
    if version != SENS_VERSION:
        raise SensFormatError(f"version {version}; only .sens version {SENS_VERSION} is supported")
    (name_len,) = struct.unpack("<Q", _read_exact(f, 8, "the sensor name length"))
    if name_len > MAX_NAME:
        raise SensFormatError(f"sensor name length {name_len} is implausible (corrupt header?)")
    name = _read_exact(f, name_len, "the sensor name").decode("utf-8", errors="replace")
    mats = [np.array(_MAT.unpack(_read_exact(f, _MAT.size, "the calibration matrices")), np.float64).reshape(4, 4)
            for _ in range(4)]
    color_c, depth_c = struct.unpack("<2i", _read_exact(f, 8, "the compression types"))
    cw, ch, dw, dh = struct.unpack("<4I", _read_exact(f, 16, "the image sizes"))
    (shift,) = struct.unpack("<f", _read_exact(f, 4, "depth_shift"))
    (n,) = struct.unpack("<Q", _read_exact(f, 8, "the frame count"))
    if color_c not in COLOR_COMPRESSION or depth_c not in DEPTH_COMPRESSION:
        raise SensFormatError(f"unknown compression enums (colour {color_c}, depth {depth_c})")
    if not (0 < dw <= MAX_SIDE and 0 < dh <= MAX_SIDE and cw <= MAX_SIDE and ch <= MAX_SIDE):
        raise SensFormatError(f"implausible image sizes colour {cw}x{ch}, depth {dw}x{dh}")
    if not (np.isfinite(shift) and shift > 0):
        raise SensFormatError(f"depth_shift {shift} is not positive")
    return SensHeader(version, name, *mats, COLOR_COMPRESSION[color_c], DEPTH_COMPRESSION[depth_c], cw, ch, dw, dh,
                      float(shift), int(n))


def decode_sens_depth(data: bytes, header: SensHeader) -> np.ndarray:
    need = header.depth_width * header.depth_height * 2
    if header.depth_compression == "zlib_ushort":
        d = zlib.decompressobj()
        try:
            raw = d.decompress(data, need + 1)  # bounded: a corrupt or hostile frame cannot inflate without limit
        except zlib.error as e:
            raise SensFormatError(f"depth does not inflate ({e})") from None
        if len(raw) != need or not d.eof:
            raise SensFormatError(f"depth inflates to {len(raw)}{'+' if not d.eof else ''} bytes, expected {need}")
    elif header.depth_compression == "raw_ushort":
        raw = data
        if len(raw) != need:
            raise SensFormatError(f"raw depth of {len(raw)} bytes, expected {need}")
    else:
        raise SensFormatError(f"depth compression {header.depth_compression!r} is not supported")
    return np.frombuffer(raw, "<u2").reshape(header.depth_height, header.depth_width).astype(np.uint16)


def iter_sens_frames(f: BinaryIO, header: SensHeader, *, file_size: int) -> Iterator[SensFrame]:
    """Frames in stream order; colour bytes are skipped with a seek. Raises SensFormatError at damage."""
    max_depth_bytes = header.depth_width * header.depth_height * 4 + 4096  # generous: zlib can expand a little
    for i in range(header.num_frames):
        head = _read_exact(f, _FRAME_HEAD.size, f"frame {i}'s header")
        vals = _FRAME_HEAD.unpack(head)
        pose = np.array(vals[:16], np.float64).reshape(4, 4)
        ts_color, ts_depth, color_size, depth_size = vals[16:]
        if depth_size > max_depth_bytes:
            raise SensFormatError(f"frame {i}: depth size {depth_size} bytes is implausible")
        pos = f.tell()
        if pos + color_size + depth_size > file_size:
            raise SensFormatError(f"truncated in frame {i} (needs {color_size + depth_size} bytes after offset {pos},"
                                  f" file has {file_size - pos})")
        f.seek(color_size, os.SEEK_CUR)
        depth = decode_sens_depth(_read_exact(f, depth_size, f"frame {i}'s depth"), header)
        yield SensFrame(i, pose, ts_color, ts_depth, depth)


@dataclass
class ScanNetOptions(ConverterOptions):
    input_format: str = option("auto", "auto (.sens if any, else exported PNGs), sens or png",
                               choices=("auto", "sens", "png"))
    split: str = option("train", "split recorded in each sample (scans_test/ is always test)")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


@register
class ScanNet(Uint16PngConverter):
    """ScanNet v2: 1513 RGB-D scans of indoor rooms (Structure Sensor)."""

    name = "scannet"
    summary = "ScanNet v2 .sens streams (zlib uint16 / depth_shift) or exported depth/*.png (mm) folders"
    layout = """ROOT/scans/<scene>/<scene>.sens   (v4: zlib_ushort depth / depth_shift, K = intrinsic_depth)
    or ROOT/<scene>/depth/<n>.png (uint16 mm) + <scene>/intrinsic/intrinsic_depth.txt (SensReader export)"""
    Options = ScanNetOptions
    options: ScanNetOptions
    ordered_items = True  # natural frame order (0, 1, 2, ..., 10) so near-duplicate removal sees the sequence
    patterns = ("**/depth/*.png",)
    divisor = 1000.0
    source_encoding = "uint16 png, mm (SensReader export)"
    sensor = "structure-sensor"

    def items(self) -> list[str]:
        fmt = self.options.input_format
        sens = [] if fmt == "png" else [p for p in self.rel_items("**/*.sens") if p.endswith(".sens")]
        if fmt == "sens" or (fmt == "auto" and sens):
            self.items_per_unit = 1  # one stream per unit; it yields all of its frames
            if not sens:
                raise ConversionError(f"scannet: no .sens files under {self.root}")
            return sorted(sens, key=natural_key)
        return sorted(super().items(), key=natural_key)

    def sequence_of(self, item: str) -> str:
        return item if item.endswith(".sens") else str(Path(item).parent.parent)

    def split_for(self, item: str) -> str:
        return "test" if "scans_test" in Path(item).parts else self.options.split

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        scene = self.base / Path(item).parent.parent
        for f in (scene / "intrinsic" / "intrinsic_depth.txt", scene / "intrinsics_depth.txt"):
            intr = self.optional_side(f, read_matrix_intrinsics)
            if intr is not None:
                return intr
        return None

    def read(self, item: str) -> Iterator[DepthSample]:
        if not item.endswith(".sens"):
            yield from super().read(item)
            return
        path = self.path(item)
        try:
            with open(path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                try:
                    header = read_sens_header(f)
                    intr = intrinsics_from_matrix(header.intrinsic_depth, where=f"{item} intrinsic_depth")
                except (SensFormatError, SideFileError) as e:
                    raise SkipInput("bad_sens_header", f"{item}: {e}") from None
                check_pixels(header.depth_width, header.depth_height, item)
                if header.depth_compression not in ("zlib_ushort", "raw_ushort"):
                    raise SkipInput("unsupported_compression", f"{item}: depth compression "
                                                               f"{header.depth_compression!r}")
                encoding = f".sens v{header.version} {header.depth_compression}, 1/{header.depth_shift:g} m"
                frames = iter_sens_frames(f, header, file_size=size)
                while True:
                    try:
                        fr = next(frames)
                    except StopIteration:
                        return
                    except SensFormatError as e:
                        raise SkipInput("bad_sens_frame", f"{item}: {e}") from None
                    yield from_raw(fr.depth, origin={"path": item, "frame": fr.index}, divisor=header.depth_shift,
                                   source_encoding=encoding, sensor=header.sensor_name or self.sensor,
                                   split=self.split_for(item), intrinsics=intr,
                                   extra={"timestamp_depth": fr.timestamp_depth}, max_depth=self.options.max_depth)
        except OSError as e:
            raise SkipInput("unreadable", f"{item}: {e.strerror or e}") from None
