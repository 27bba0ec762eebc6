"""``grandtour``: the GrandTour dataset (ANYmal D with the Boxi payload), its Hugging Face image export.

Layout (one folder per mission, as downloaded from the ``leggedrobotics/grand_tour_dataset`` Hugging Face repo)::

    ROOT/<mission>/images/<tag>/000000.png       uint16 depth, millimetres, 0 = invalid
    ROOT/<mission>/data/<tag>/.zattrs            zarr attributes; "camera_info": {K, D, width, height, ...}
    ROOT/<mission>/metadata/<name>.yaml          camera_info side files, e.g. zed2i_depth_caminfo.yaml

Depth tags are the ``images/`` folders whose name contains "depth" (e.g. ``zed2i_depth_image``; confidence tags
are left out), or the ones given with ``--tags``. Metres = value / 1000. The ZED 2i depth (1920×1080) is
registered to the right camera but has **its own intrinsics**, so K is looked up per tag.

Intrinsics side files **(U: assumed layout)**: for tag T, the first that exists of ``data/T/.zattrs`` (zarr v2
attributes, ``camera_info.K`` row-major 3×3), ``data/T/zarr.json`` (zarr v3, under ``attributes``),
``metadata/T.yaml``, ``metadata/<T without its last _word>_caminfo.yaml`` (``zed2i_depth_image`` →
``zed2i_depth_caminfo.yaml``); or one file for every tag with ``--camera-info FILE`` (JSON or YAML with
``camera_info: {K: [...]}`` or ``K``/``k``). A depth frame with no K is converted without intrinsics.

GrandTour's ROS 1 bags (``*_jetson_zed2i_depth.bag``, compressedDepth topics) go through the ``rosbag``
converter, not this one.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from defm_data.convert.converter import ConversionError, ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.common import (SideFileError, Uint16PngConverter, camera_info_intrinsics, fit_intrinsics,
                                       read_mapping_file)
from defm_data.format.sample import Intrinsics


@dataclass
class GrandTourOptions(ConverterOptions):
    tags: list[str] = option([], "image tags to convert (repeatable); default every images/*depth* tag")
    camera_info: str | None = option(None, "one JSON/YAML camera_info file used for every tag", path=True)
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


def _zarr_attrs(path: Path) -> Any:
    data = read_mapping_file(path)
    if path.name == "zarr.json" and isinstance(data, dict):
        return data.get("attributes", {})
    return data


@register
class GrandTour(Uint16PngConverter):
    """GrandTour: ANYmal legged-robot missions in the Alps, cities and industry (HF image export)."""

    name = "grandtour"
    summary = "GrandTour HF export: images/<depth tag>/%06d.png uint16 mm, K per tag from zarr attrs / metadata"
    layout = """ROOT/<mission>/images/<tag>/%06d.png   uint16 mm, 0 = invalid (tags containing 'depth')
    K: <mission>/data/<tag>/.zattrs camera_info, or metadata/*_caminfo.yaml, or --camera-info FILE
    (bags: use the rosbag converter)"""
    Options = GrandTourOptions
    options: GrandTourOptions
    patterns = ("**/images/*/*.png",)
    divisor = 1000.0
    source_encoding = "uint16 png, mm"

    def validate(self) -> None:
        self._fixed: tuple[int | None, int | None, Intrinsics] | None = None
        if self.options.camera_info:
            p = Path(self.options.camera_info)
            try:
                self._fixed = camera_info_intrinsics(read_mapping_file(p), where=str(p))
            except SideFileError as e:
                raise ConversionError(f"grandtour: --camera-info: {e}") from None

    @staticmethod
    def _tag(item: str) -> str:
        return Path(item).parent.name

    def accept(self, item: str) -> bool:
        tag = self._tag(item)
        if self.options.tags:
            return tag in self.options.tags
        return "depth" in tag and "conf" not in tag and not tag.endswith("_mask")

    def sensor_for(self, item: str) -> str:
        return self._tag(item)

    def _camera_info(self, mission: Path, tag: str) -> tuple[int | None, int | None, Intrinsics] | None:
        stem = tag.rsplit("_", 1)[0] if "_" in tag else tag
        candidates = [(mission / "data" / tag / ".zattrs", _zarr_attrs),
                      (mission / "data" / tag / "zarr.json", _zarr_attrs),
                      (mission / "metadata" / f"{tag}.yaml", read_mapping_file),
                      (mission / "metadata" / f"{stem}_caminfo.yaml", read_mapping_file)]
        for path, load in candidates:
            data = self.optional_side(path, load)
            if data is None:
                continue
            if isinstance(data, dict) and ("camera_info" in data or "K" in data or "k" in data):
                try:
                    return camera_info_intrinsics(data, where=str(path))
                except SideFileError as e:
                    raise SkipInput("bad_camera_info", str(e)) from None
        return None

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        got = self._fixed
        if got is None:
            mission = self.base / Path(item).parent.parent.parent  # <mission>/images/<tag>/file
            got = self._camera_info(mission, self._tag(item))
        if got is None:
            return None
        w, h, intr = got
        return fit_intrinsics(intr, (w, h) if w and h else None, (shape[1], shape[0]))
