"""``graspnet``: GraspNet-1Billion (Fang et al. 2020), RealSense D435 and Azure Kinect, uint16 millimetres.

Layout (the GraspNet-1Billion ``scenes`` download)::

    ROOT/scenes/scene_0000/{realsense,kinect}/depth/0000.png    uint16, 0 = invalid
    ROOT/scenes/scene_0000/{realsense,kinect}/meta/0000.mat     MATLAB v5: factor_depth (1000), intrinsic_matrix
    ROOT/scenes/scene_0000/{realsense,kinect}/camK.npy          3×3 K of that camera

Metres = value / ``factor_depth`` from the frame's ``meta/%04d.mat`` (graspnetAPI divides by it), 1000 when no
meta file exists. Intrinsics: the meta file's ``intrinsic_matrix``, else ``camK.npy``; a frame with neither is
skipped (``missing_calibration``), or kept with null intrinsics under ``--keep-uncalibrated``. Both cameras are
1280×720. Splits follow the scene number: 0–99 train, 100–129 test_seen, 130–159 test_similar,
160–189 test_novel.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from defm_data.convert.converter import ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.common import SideFileError, Uint16PngConverter, intrinsics_from_matrix
from defm_data.convert.sources.depthio import read_npy
from defm_data.format.sample import Intrinsics

CAMERAS = {"realsense": "realsense-d435", "kinect": "azure-kinect"}
SPLITS = ((100, "train"), (130, "test_seen"), (160, "test_similar"), (190, "test_novel"))
_SCENE = re.compile(r"scene_(\d+)")
DEFAULT_FACTOR = 1000.0


@dataclass
class GraspNetOptions(ConverterOptions):
    camera: str = option("both", "realsense, kinect or both", choices=("realsense", "kinect", "both"))
    keep_uncalibrated: bool = option(False, "keep frames with neither meta/*.mat intrinsics nor camK.npy, with "
                                            "null intrinsics (default: skip them as missing_calibration)")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


def read_meta(path: Path) -> tuple[float, Intrinsics | None]:
    """(factor_depth, intrinsics) from a GraspNet ``meta/%04d.mat`` (scipy.io: plain MATLAB arrays, no pickle)."""
    import scipy.io

    if not path.exists():
        raise SideFileError(f"{path}: missing", missing=True)
    try:
        meta = scipy.io.loadmat(str(path))
    except (OSError, ValueError, TypeError, NotImplementedError) as e:
        raise SideFileError(f"{path}: not a readable MATLAB file ({e})") from None
    if "factor_depth" not in meta:
        raise SideFileError(f"{path}: no factor_depth")
    factor = float(np.asarray(meta["factor_depth"]).reshape(-1)[0])
    if not (math.isfinite(factor) and factor > 0):
        raise SideFileError(f"{path}: factor_depth {factor} is not positive")
    intr = intrinsics_from_matrix(np.asarray(meta["intrinsic_matrix"]), where=str(path)) \
        if "intrinsic_matrix" in meta else None
    return factor, intr


def read_camk(path: Path) -> Intrinsics:
    if not path.exists():
        raise SideFileError(f"{path}: missing", missing=True)
    try:
        k = read_npy(path)  # header checked before allocating; never unpickles
    except SkipInput as e:
        raise SideFileError(f"{path}: not a plain .npy array ({e.detail})") from None
    return intrinsics_from_matrix(np.asarray(k, np.float64), where=str(path))


@register
class GraspNet(Uint16PngConverter):
    """GraspNet-1Billion: cluttered tabletop scenes seen by two RGB-D cameras."""

    name = "graspnet"
    summary = "GraspNet-1Billion: uint16 mm PNGs per camera, factor_depth + K from meta/*.mat (camK.npy fallback)"
    layout = """ROOT/scenes/scene_%04d/{realsense,kinect}/depth/%04d.png   uint16 / factor_depth (1000) m
    .../{realsense,kinect}/meta/%04d.mat (factor_depth, intrinsic_matrix), .../camK.npy"""
    Options = GraspNetOptions
    options: GraspNetOptions
    source_encoding = "uint16 png, 1/factor_depth m (mm)"

    def item_patterns(self) -> tuple[str, ...]:
        cams = tuple(CAMERAS) if self.options.camera == "both" else (self.options.camera,)
        return tuple(f"**/scene_*/{c}/depth/*.png" for c in cams)

    def _camera_dir(self, item: str) -> Path:
        return self.base / Path(item).parent.parent

    def _meta(self, item: str) -> tuple[float, Intrinsics | None] | None:
        f = self._camera_dir(item) / "meta" / (Path(item).stem + ".mat")
        return self.optional_side(f, read_meta)

    def divisor_for(self, item: str) -> float:
        meta = self._meta(item)
        return meta[0] if meta is not None else DEFAULT_FACTOR

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        meta = self._meta(item)
        if meta is not None and meta[1] is not None:
            return meta[1]
        f = self._camera_dir(item) / "camK.npy"
        intr = self.optional_side(f, read_camk)
        if intr is None and not self.options.keep_uncalibrated:
            raise SkipInput("missing_calibration", f"{item}: neither meta/{Path(item).stem}.mat nor camK.npy "
                                                   "(--keep-uncalibrated keeps such frames without intrinsics)")
        return intr

    def sensor_for(self, item: str) -> str | None:
        return CAMERAS.get(Path(item).parent.parent.name)

    def split_for(self, item: str) -> str:
        m = _SCENE.search(item)
        if m is None:
            return "train"
        n = int(m.group(1))
        return next((name for end, name in SPLITS if n < end), "extra")

    def extra_for(self, item: str) -> dict:
        m = _SCENE.search(item)
        return {"scene": int(m.group(1))} if m else {}
