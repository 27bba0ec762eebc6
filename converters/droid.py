"""``droid``: DROID robot-manipulation episodes (Khazatsky et al. 2024), depth frames exported from the ZED SVOs.

DROID publishes **no depth**: the RLDS release holds RGB only, and the raw release holds ZED 2 / ZED Mini ``.svo``
stereo recordings (+ MP4s). Depth must first be computed with the ZED SDK from each ``.svo`` (``pyzed``: open the
SVO with ``InitParameters.set_from_svo_file``, ``grab()`` each frame, ``retrieve_measure(..., MEASURE.DEPTH)``;
the SDK's default unit is millimetres) and written per camera in this layout **(U: this project's export layout;
nothing canonical exists)**::

    ROOT/<lab>/<outcome>/<date>/<episode>/depth/<camera_serial>/000000.png     uint16 millimetres, 0 = invalid
    ROOT/<lab>/<outcome>/<date>/<episode>/depth/<camera_serial>/000000.npy     or float32 (NaN/inf = invalid)
    ROOT/<lab>/<outcome>/<date>/<episode>/depth/<camera_serial>/intrinsics.json  {"fx","fy","cx","cy"} (or K)

(only the ``depth/<serial>/`` part is required; episodes may sit at any depth). ``--depth-unit`` says what the
exported numbers are: ``mm`` (default, the SDK's default) or ``m``. Intrinsics are the left rectified camera's
(``CameraInformation.camera_configuration.calibration_parameters.left_cam``), which the depth map is aligned to.

Pointing the converter at ``.svo`` files (or a tree that holds only them) stops with an error saying so.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from defm_data.convert.converter import ConversionError, ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.common import (SideFileError, Uint16PngConverter, camera_info_intrinsics, fit_intrinsics,
                                       read_mapping_file)
from defm_data.convert.sources.depthio import read_npy
from defm_data.format.sample import DepthSample, Intrinsics

SVO_SUFFIXES = (".svo", ".svo2")
NEEDS_EXPORT = ("DROID stores no depth, only ZED stereo recordings (.svo). Export depth first with the ZED SDK "
                "(pyzed: open the SVO, grab() each frame, retrieve_measure(MEASURE.DEPTH) in millimetres) into "
                "<episode>/depth/<camera_serial>/%06d.png (uint16 mm) or .npy (float32) with intrinsics.json from the "
                "left camera's calibration_parameters; see `defm-data convert droid --help` for the layout")


@dataclass
class DroidOptions(ConverterOptions):
    depth_unit: str = option("mm", "unit of the exported depth numbers: mm (ZED SDK default) or m",
                             choices=("mm", "m"))
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid (ZED range is ~20 m)")


@register
class Droid(Uint16PngConverter):
    """DROID: 76k teleoperated Franka episodes in 564 scenes; depth via the ZED SDK export."""

    name = "droid"
    summary = "DROID depth exported from the ZED .svo files (uint16 mm PNG or float .npy); raw .svo is refused"
    layout = """ROOT/**/<episode>/depth/<camera_serial>/%06d.png (uint16 mm) or .npy (float32, NaN invalid)
    ROOT/**/<episode>/depth/<camera_serial>/intrinsics.json {fx, fy, cx, cy}   (export from .svo with the ZED SDK)"""
    Options = DroidOptions
    options: DroidOptions
    patterns = ("**/depth/*/*.png", "**/depth/*/*.npy")
    sensor = "zed-stereo"

    def validate(self) -> None:
        assert self.root is not None
        if self.root.is_file() and self.root.suffix.lower() in SVO_SUFFIXES:
            raise ConversionError(f"droid: {self.root} is a ZED .svo recording. {NEEDS_EXPORT}")

    def items(self) -> list[str]:
        found: set[str] = set()
        for pattern in self.patterns:
            found.update(p for p in self.rel_items(pattern) if p.lower().endswith((".png", ".npy")))
        if not found and self.root.is_dir():
            svo = next((p for s in SVO_SUFFIXES for p in self.root.rglob(f"*{s}")), None)
            if svo is not None:
                raise ConversionError(f"droid: {self.root} holds .svo recordings (e.g. {svo.relative_to(self.root)})"
                                      f" but no exported depth frames. {NEEDS_EXPORT}")
        return sorted(found)

    def divisor_for(self, item: str) -> float:
        return 1000.0 if self.options.depth_unit == "mm" else 1.0

    def encoding_for(self, item: str) -> str:
        kind = "uint16 png" if item.lower().endswith(".png") else "float .npy"
        return f"{kind}, {'mm' if self.options.depth_unit == 'mm' else 'm'} (ZED SDK export)"

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        f = self.base / Path(item).parent / "intrinsics.json"
        data = self.optional_side(f, read_mapping_file)
        if data is None:
            return None
        try:
            w, h, intr = camera_info_intrinsics(data, where=str(f))
        except SideFileError as e:
            raise SkipInput("bad_intrinsics", f"{item}: {e}") from None
        return fit_intrinsics(intr, (w, h) if w and h else None, (shape[1], shape[0]))

    def read(self, item: str) -> Iterator[DepthSample]:
        if item.lower().endswith(".png"):
            yield from super().read(item)
            return
        raw = read_npy(self.path(item))  # a DepthReadError is a SkipInput("unreadable")
        if raw.ndim != 2 or raw.dtype.kind != "f":
            raise SkipInput("bad_array", f"{item}: {raw.dtype} array of shape {raw.shape}; expected 2-D float depth")
        scale = 0.001 if self.options.depth_unit == "mm" else 1.0
        with np.errstate(invalid="ignore", over="ignore"):
            metres = raw.astype(np.float64) * scale  # NaN / inf stay invalid
        yield DepthSample(origin={"path": item}, depth=metres.astype(np.float32),
                          source_encoding=self.encoding_for(item), sensor=self.sensor, split=self.options.split,
                          intrinsics=self.intrinsics_for(item, raw.shape), max_depth=self.options.max_depth)
