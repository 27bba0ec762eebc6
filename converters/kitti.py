"""``kitti``: KITTI depth completion / prediction ground truth (Uhrig et al. 2017), uint16 / 256.

Layout (``data_depth_annotated.zip`` / ``data_depth_velodyne.zip``; calibration from the KITTI raw data)::

    ROOT/{train,val}/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02/0000000005.png
    ROOT/{train,val}/2011_09_26_drive_0001_sync/proj_depth/velodyne_raw/image_03/0000000005.png
    CALIB/2011_09_26/calib_cam_to_cam.txt        (raw-data calibration; --calib-root, default ROOT)

and the benchmark selection (``data_depth_selection.zip``), 1216×352 crops with their own intrinsics::

    ROOT/depth_selection/val_selection_cropped/groundtruth_depth/2011_09_26_drive_0002_sync_groundtruth_depth_0000000005_image_02.png
    ROOT/depth_selection/val_selection_cropped/velodyne_raw/2011_09_26_drive_0002_sync_velodyne_raw_0000000005_image_02.png
    ROOT/depth_selection/val_selection_cropped/intrinsics/2011_09_26_drive_0002_sync_image_0000000005_image_02.txt
    ROOT/depth_selection/test_depth_completion_anonymous/{velodyne_raw,intrinsics}/0000000000.{png,txt}

Frame IDs start at 5 (the first and last 5 frames of each drive have no accumulated ground truth). Depth is
projected LiDAR in the rectified camera frame: uint16, metres = value / 256, 0 = invalid. Intrinsics are
``P_rect_02`` / ``P_rect_03`` of that day's ``calib_cam_to_cam.txt`` (looked for under ``CALIB/<date>/``, then
``CALIB/``); without it no intrinsics are recorded. Selection frames take the 3×3 K of their own
``intrinsics/<name>.txt`` (the crop's, not the raw calibration's); ``val_selection_cropped`` is split ``val``,
``test_depth_completion_anonymous`` split ``test`` (its ``velodyne_raw`` inputs only: it has no ground truth).
``--maps`` chooses groundtruth (the default), velodyne_raw or both. Curation default: ``--min-valid-fraction
0.01`` (sparse LiDAR; the generic default is 0.05).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from defm_data.convert.converter import ConversionError, ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.common import (SideFileError, Uint16PngConverter, calib_matrix, find_part, fit_intrinsics,
                                       intrinsics_from_matrix, read_calib_kv, read_matrix_intrinsics)
from defm_data.format.sample import Intrinsics

MAPS = ("groundtruth", "velodyne_raw")
SENSORS = {"groundtruth": "velodyne-hdl64e-accumulated", "velodyne_raw": "velodyne-hdl64e"}
#: benchmark selection folders → (split, {map: folder of depth PNGs})
SELECTIONS = {"val_selection_cropped": ("val", {"groundtruth": "groundtruth_depth", "velodyne_raw": "velodyne_raw"}),
              "test_depth_completion_anonymous": ("test", {"velodyne_raw": "velodyne_raw"})}
#: ``<drive>_<map name>_<frame>_image_0N.png`` in val_selection_cropped
_SELECTION_NAME = re.compile(r"(?P<drive>\d{4}_\d\d_\d\d_drive_\d{4}_sync)_(?P<map>groundtruth_depth|velodyne_raw)_"
                             r"(?P<frame>\d+)_(?P<camera>image_0[23])\.png")


@dataclass
class KittiOptions(ConverterOptions):
    maps: str = option("groundtruth", "groundtruth (accumulated, cleaned), velodyne_raw (one sweep) or both",
                       choices=("groundtruth", "velodyne_raw", "both"))
    calib_root: str | None = option(None, "folder with <date>/calib_cam_to_cam.txt (KITTI raw); default the input",
                                    path=True)
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


@register
class Kitti(Uint16PngConverter):
    """KITTI depth: projected Velodyne depth for the raw drives."""

    name = "kitti"
    summary = "KITTI depth: uint16 /256 PNGs (proj_depth/{groundtruth,velodyne_raw}/image_0{2,3}), K from P_rect"
    layout = """ROOT/{train,val}/<date>_drive_NNNN_sync/proj_depth/{groundtruth,velodyne_raw}/image_0{2,3}/%010d.png
    uint16 /256 m, 0 = invalid; K from CALIB/<date>/calib_cam_to_cam.txt P_rect_02/03 (--calib-root)
    or ROOT/depth_selection/val_selection_cropped/{groundtruth_depth,velodyne_raw}/*.png + intrinsics/*.txt"""
    Options = KittiOptions
    options: KittiOptions
    divisor = 256.0
    source_encoding = "uint16 png, 1/256 m"
    # projected LiDAR covers ~15 % (groundtruth) / ~4-5 % (velodyne_raw) of the pixels: the generic 5 % minimum
    # would silently drop most single sweeps
    curation_defaults = {"min_valid_fraction": 0.01}

    def validate(self) -> None:
        if self.options.calib_root and not Path(self.options.calib_root).is_dir():
            raise ConversionError(f"kitti: --calib-root {self.options.calib_root} is not a folder")

    def _maps(self) -> tuple[str, ...]:
        return MAPS if self.options.maps == "both" else (self.options.maps,)

    def item_patterns(self) -> tuple[str, ...]:
        raw = tuple(f"**/proj_depth/{m}/image_0[23]/*.png" for m in self._maps())
        selection = tuple(f"**/{sel}/{folders[m]}/*.png" for sel, (_, folders) in SELECTIONS.items()
                          for m in self._maps() if m in folders)
        return raw + selection

    @staticmethod
    def _selection(item: str) -> str | None:
        """The benchmark selection folder an item lies in, or None for the raw-drive layout."""
        parts = Path(item).parts
        return parts[-3] if len(parts) >= 3 and parts[-3] in SELECTIONS else None

    def _drive(self, item: str) -> tuple[str, str]:
        """(split, drive) from the path; empty strings when the path is shallower than the layout."""
        if self._selection(item):
            m = _SELECTION_NAME.fullmatch(Path(item).name)
            return SELECTIONS[self._selection(item)][0], m.group("drive") if m else ""
        parts = Path(item).parts
        i = find_part(item, {"proj_depth"})
        if i is None or i < 1:
            return "", ""
        return (parts[i - 2] if i >= 2 else ""), parts[i - 1]

    def split_for(self, item: str) -> str:
        split, _ = self._drive(item)
        return split if split in ("train", "val", "test") else "train"

    def _map_of(self, item: str) -> str:
        folder = Path(item).parent.name
        return "groundtruth" if folder == "groundtruth_depth" else folder if self._selection(item) else \
            Path(item).parent.parent.name

    def _camera_of(self, item: str) -> str | None:
        if self._selection(item):
            m = _SELECTION_NAME.fullmatch(Path(item).name)
            return m.group("camera") if m else None
        return Path(item).parent.name

    def sequence_of(self, item: str) -> str:
        if self._selection(item):  # one folder holds every drive: a drive and camera is the sequence
            _, drive = self._drive(item)
            return f"{Path(item).parent}/{drive}/{self._camera_of(item)}" if drive else str(Path(item).parent)
        return super().sequence_of(item)

    def sensor_for(self, item: str) -> str | None:
        return SENSORS.get(self._map_of(item))

    def extra_for(self, item: str) -> dict:
        cam = self._camera_of(item)
        return {"camera": cam} if cam else {}

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        if self._selection(item):
            return self._selection_intrinsics(item)
        _, drive = self._drive(item)
        date = drive[:10]
        cam = Path(item).parent.name[-2:]  # "02" / "03"
        base = Path(self.options.calib_root) if self.options.calib_root else self.base
        for f in (base / date / "calib_cam_to_cam.txt", base / "calib_cam_to_cam.txt"):
            calib = self.optional_side(f, read_calib_kv)
            if calib is None:
                continue
            try:
                intr = intrinsics_from_matrix(calib_matrix(calib, f"P_rect_{cam}", (3, 4), where=str(f)), where=str(f))
            except SideFileError as e:
                raise SkipInput("bad_calibration", f"{item}: {e}") from None
            size = calib.get(f"S_rect_{cam}")
            wh = (int(size[0]), int(size[1])) if size is not None and size.size == 2 else None
            return fit_intrinsics(intr, wh, (shape[1], shape[0]))
        return None

    def _selection_intrinsics(self, item: str) -> Intrinsics | None:
        """The crop's 3×3 K from ``intrinsics/<name>.txt`` (map name replaced by ``image``), or None if absent."""
        p = Path(item)
        m = _SELECTION_NAME.fullmatch(p.name)
        stem = f"{m.group('drive')}_image_{m.group('frame')}_{m.group('camera')}" if m else p.stem
        return self.optional_side(self.base / p.parent.parent / "intrinsics" / f"{stem}.txt", read_matrix_intrinsics)
