"""``kitti-lidar``: KITTI raw Velodyne scans (Geiger et al. 2013) as depth, projected into a camera or as range images.

Layout (the raw data's ``<date>_drive_<n>_sync.zip`` and ``<date>_calib.zip``, unpacked side by side)::

    ROOT/2011_09_26/2011_09_26_drive_0001_sync/velodyne_points/data/0000000000.bin
    ROOT/2011_09_26/calib_velo_to_cam.txt
    ROOT/2011_09_26/calib_cam_to_cam.txt

A ``.bin`` scan is float32 ``x, y, z, reflectance`` per point (Velodyne HDL-64E, x forward, y left, z up).

``--projection camera`` (``--camera image_02`` or ``image_03``): the dev kit's ``y = P_rect_0i · R_rect_00 ·
Tr_velo_to_cam · x``; planar depth is y's third coordinate, the pixel ``(floor(u + 0.5), floor(v + 0.5))`` with
``u, v = y₁/y₃, y₂/y₃`` (pixel centres on integers, this project's convention), the image ``S_rect_0i`` (e.g.
1242×375), the intrinsics ``P_rect_0i``'s. Points behind the camera or outside the image are dropped and
counted; the closest point wins a pixel. This differs from monodepth2's ``generate_depth_map`` (kitti_utils.py),
the usual reference, in three places: it shifts every point by ``round(u) − 1`` (a MATLAB-style one-based
correction applied to zero-based pixels, so its depth maps sit one pixel up and left of their image); its
``sub2ind`` computes ``row · (W − 1) + col − 1`` instead of ``row · W + col`` (monodepth2 issue #506), so points
on different pixels are taken for duplicates of one another; and it drops points by the Velodyne's ``x < 0``
rather than by depth in the camera.

``--projection range``: a spherical range image (FORMAT.md "Projection models"), rows and field of view from
``--lidar-model`` (default ``velodyne-hdl64e``: 64 × 2048, the HDL-64E's +2° to −24.8° beams) or ``--rows --cols
--fov-up --fov-down`` (RangeNet++'s KITTI grid is ``--rows 64 --cols 2048 --fov-up 3 --fov-down -25``). Points
outside the field of view are dropped and counted.

Depth is stored in 1/256 m (uint16, KITTI's own ``velodyne_raw`` unit), 0 = no point. Origin: the scan's path;
``extra.lidar`` counts the points dropped by reason. A scan without its day's calibration files is skipped
(``no_calibration``; range images need none). Curation default ``--min-valid-fraction 0.01``: one sweep covers
about 4-5 % of a camera image.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from defm_data.convert.converter import ConversionError, Converter, SkipInput, option, register
from defm_data.convert.sources.common import SideFileError
from defm_data.convert.sources.lidar.camera import CameraProjection
from defm_data.convert.sources.lidar.files import read_kitti_bin
from defm_data.convert.sources.lidar.frames import LidarOptions, check_lidar_options, cloud_sample
from defm_data.convert.sources.lidar.kitti_calib import kitti_camera
from defm_data.format.sample import DepthSample

CALIB_FILES = ("calib_velo_to_cam.txt", "calib_cam_to_cam.txt")


@dataclass
class KittiLidarOptions(LidarOptions):
    projection: str | None = option(None, "camera: planar depth in --camera; range: a spherical range image",
                                    choices=("camera", "range"))
    camera: str = option("image_02", "the rectified camera to project into", choices=("image_02", "image_03"))
    split: str = option("train", "split recorded in each sample")


@register
class KittiLidar(Converter):
    name = "kitti-lidar"
    kind = "real"
    summary = "KITTI raw Velodyne scans (velodyne_points/data/*.bin) into image_02/03 or as range images"
    layout = """ROOT/<date>/<date>_drive_NNNN_sync/velodyne_points/data/%010d.bin (float32 x, y, z, reflectance)
    ROOT/<date>/calib_velo_to_cam.txt, ROOT/<date>/calib_cam_to_cam.txt
    --projection camera: P_rect_0i · R_rect_00 · Tr_velo_to_cam into --camera image_02|image_03
    --projection range: --lidar-model (default velodyne-hdl64e) or --rows --cols --fov-up --fov-down"""
    Options = KittiLidarOptions
    options: KittiLidarOptions
    curation_defaults = {"min_valid_fraction": 0.01}

    def validate(self) -> None:
        o = self.options
        if o.projection is None:
            raise ConversionError("kitti-lidar: --projection camera or --projection range is required")
        if o.projection == "range" and not (o.lidar_model or o.rows or o.cols):
            o.lidar_model = "velodyne-hdl64e"  # the sensor of every KITTI raw recording
        check_lidar_options(o, self.name, o.projection)
        self._cameras: dict[tuple, CameraProjection] = {}

    def items(self) -> list[str]:
        return self.rel_items("**/velodyne_points/data/*.bin")

    def sequence_of(self, item: str) -> str:
        return str(Path(item).parents[2]) if len(Path(item).parts) >= 3 else super().sequence_of(item)

    def _day(self, item: str) -> Path:
        """``ROOT/<date>``: the folder above the drive folder, where the day's calibration lies."""
        assert self.root is not None
        parts = Path(item).parts
        base = self.root if self.root.is_dir() else self.root.parent
        return base.joinpath(*parts[:-4]) if len(parts) >= 4 else base

    def _camera(self, item: str) -> CameraProjection:
        day = self._day(item)
        files = tuple(day / f for f in CALIB_FILES)
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise SkipInput("no_calibration", f"{item}: {', '.join(missing)} not found in {day}")
        key = (self.options.camera,) + tuple((str(f), os.stat(f).st_mtime_ns, os.stat(f).st_size) for f in files)
        if key not in self._cameras:
            try:
                self._cameras[key] = kitti_camera(files[0], files[1], self.options.camera)
            except SideFileError as e:
                raise SkipInput("bad_calibration", f"{item}: {e}") from None
        return self._cameras[key]

    def read(self, item: str) -> Iterator[DepthSample]:
        # a CloudError is the scan's skip, counted under its reason
        o = self.options
        cloud = read_kitti_bin(self.path(item))
        camera = self._camera(item) if o.projection == "camera" else None
        extra = {"camera": o.camera} if camera is not None else {}
        yield cloud_sample(cloud, o, o.projection, origin={"path": item}, sensor="velodyne-hdl64e", split=o.split,
                           camera=camera, where=item, extra=extra)
