"""``pointclouds``: a folder of point-cloud files (Livox exports, lab captures, any LiDAR) as depth frames.

Layout: one cloud per file, at any depth under the root::

    ROOT/**/*.pcd     PCL: DATA ascii, binary or binary_compressed; fields x, y, z (F 4 or F 8), others ignored
    ROOT/**/*.ply     ascii or binary (little/big-endian), element vertex with x, y, z
    ROOT/**/*.npy     N x 3 or more (x, y, z first), plain numeric, never unpickled
    CALIB.yaml        --calib: lidar_to_camera (matrix, or rotation/quaternion + translation) and camera
                      (width, height, fx, fy, cx, cy or K); read with yaml.safe_load

Points are in the LiDAR frame (x forward, y left, z up). ``--projection camera`` projects them into the
calibration's camera (planar depth, closest point per pixel; points behind or outside dropped and counted);
``--projection range`` makes spherical range images (rows from a ``ring`` field in ``.pcd`` / ``.ply`` where
present, else ``--lidar-model`` or ``--rows --cols --fov-up --fov-down``). The calibration is checked once, before
any file is read: a NaN, a matrix that is not a rotation or a camera without a size is a one-line error.

Origin: the file's path; a file sequence is its folder. Depth in 1/256 m (uint16), 0 = no point. Curation default
``--min-valid-fraction 0.01`` (a sparse cloud covers a few per cent of a camera image).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from defm_data.convert.converter import ConversionError, Converter, option, register
from defm_data.convert.sources.lidar.camera import CameraProjection
from defm_data.convert.sources.lidar.extrinsics import ExtrinsicsError, read_calibration
from defm_data.convert.sources.lidar.files import read_cloud
from defm_data.convert.sources.lidar.frames import LidarOptions, check_lidar_options, cloud_sample
from defm_data.format.sample import DepthSample

SUFFIXES = (".pcd", ".ply", ".npy")


@dataclass
class PointCloudsOptions(LidarOptions):
    projection: str | None = option(None, "camera: planar depth in the --calib camera; range: spherical range "
                                          "images", choices=("camera", "range"))
    calib: str | None = option(None, "calibration YAML: lidar_to_camera and camera (needed for --projection "
                                     "camera)", path=True)
    glob: str = option("**/*", "which files under the root (.pcd, .ply and .npy among them are read)")
    sensor: str | None = option(None, "sensor name recorded in each sample (default: the --lidar-model, else null)")
    split: str = option("train", "split recorded in each sample")


@register
class PointClouds(Converter):
    name = "pointclouds"
    kind = "generic"
    summary = "a folder of .pcd / .ply / .npy point clouds with a calibration YAML, into a camera or range images"
    layout = """ROOT/**/*.pcd (ascii | binary | binary_compressed), *.ply (ascii | binary), *.npy (N x 3+)
    --calib CALIB.yaml: lidar_to_camera {matrix | rotation/quaternion + translation}, camera {width, height, fx..}
    --projection camera | range (--lidar-model NAME or --rows --cols --fov-up --fov-down)"""
    Options = PointCloudsOptions
    options: PointCloudsOptions
    curation_defaults = {"min_valid_fraction": 0.01}

    def validate(self) -> None:
        o = self.options
        if o.projection is None:
            raise ConversionError("pointclouds: --projection camera or --projection range is required")
        check_lidar_options(o, self.name, o.projection)
        self.camera: CameraProjection | None = None
        if o.projection == "camera":
            if not o.calib:
                raise ConversionError("pointclouds: --projection camera needs --calib CALIB.yaml (lidar_to_camera "
                                      "and camera)")
            try:
                calib = read_calibration(o.calib)
            except ExtrinsicsError as e:
                raise ConversionError(str(e)) from None
            if calib.lidar_to_camera is None or calib.intrinsics is None or not (calib.width and calib.height):
                raise ConversionError(f"{o.calib}: --projection camera needs lidar_to_camera and a camera with "
                                      "width, height and intrinsics")
            try:
                self.camera = CameraProjection.pinhole(calib.intrinsics, calib.lidar_to_camera, calib.width,
                                                       calib.height)
            except ValueError as e:
                raise ConversionError(f"{o.calib}: {e}") from None

    def items(self) -> list[str]:
        return [p for p in self.rel_items(self.options.glob) if Path(p).suffix.lower() in SUFFIXES]

    def read(self, item: str) -> Iterator[DepthSample]:
        # a CloudError is the file's skip, counted under its reason
        o = self.options
        yield cloud_sample(read_cloud(self.path(item)), o, o.projection, origin={"path": item},
                           sensor=o.sensor if o.sensor is not None else o.lidar_model, split=o.split,
                           camera=self.camera, where=item)
