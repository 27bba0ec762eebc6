"""``hypersim``: Apple's Hypersim renders (float16 HDF5 **ray distance**, converted to planar depth).

Layout (as downloaded from ml-hypersim)::

    ROOT/ai_VVV_NNN/images/scene_cam_XX_geometry_hdf5/frame.IIII.depth_meters.hdf5   (HDF5 dataset "dataset")

Each file holds a float16 (768, 1024) array of **Euclidean distances to the optical centre** in metres, NaN where a
ray hits no geometry (ml-hypersim README). Planar depth is ``z = dist · |r_z| / ‖r‖`` with each pixel's exact ray
``r = M_cam_from_uv @ (u, v, 1)`` from the per-scene camera parameters (``--camera-params`` =
``metadata_camera_parameters.csv`` from ml-hypersim ``contrib/mikeroberts3000``). Many scenes use tilt-shift lenses
(about 58 % of the CSV's rows), where the single-focal-length formula ``f = 886.81`` is off by up to ±6 % at the
image edges; without the CSV that formula is used anyway, with a warning and ``extra.ray_model`` saying so.

Intrinsics: for a plain-pinhole scene they are derived exactly from ``M_cam_from_uv``; for a tilt-shift scene the
image plane is tilted, no (fx, fy, cx, cy) describes it, so ``intrinsics`` is null and ``extra`` carries the matrix
(``M_cam_from_uv``), ``camera_model: "tilt_shift"`` and the affine part as ``intrinsics_approx``.
"""
from __future__ import annotations

import csv
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from defm_data.convert.limits import check_pixels
from defm_data.convert.sources import raygeom
from defm_data.convert.converter import ConversionError, Converter, ConverterOptions, SkipInput, option, register
from defm_data.format.sample import DepthSample, Intrinsics

DEPTH_GLOB = "*/images/scene_cam_*_geometry_hdf5/frame.*.depth_meters.hdf5"
M_COLUMNS = [f"M_cam_from_uv_{i}{j}" for i in range(3) for j in range(3)]


@dataclass
class HypersimOptions(ConverterOptions):
    camera_params: str | None = option(None, "ml-hypersim metadata_camera_parameters.csv (exact per-scene rays; "
                                             "without it the single-focal formula is used, off by up to ~6 %)",
                                       path=True)
    fallback_hfov_deg: float = option(60.0, "horizontal field of view used without --camera-params "
                                            "(60° gives f = 886.81 px at 1024 px)")
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "planar depth beyond this many metres becomes invalid")


@dataclass(frozen=True)
class SceneCamera:
    width: int
    height: int
    m_cam_from_uv: np.ndarray


def load_camera_params(path: Path) -> dict[str, SceneCamera]:
    """scene name → camera, from ml-hypersim's metadata_camera_parameters.csv."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            missing = [c for c in ["scene_name", "settings_output_img_width", "settings_output_img_height",
                                   *M_COLUMNS] if c not in (reader.fieldnames or [])]
            if missing:
                raise ConversionError(f"hypersim: {path} lacks column(s) {missing}; "
                                      "is it ml-hypersim's metadata_camera_parameters.csv?")
            out: dict[str, SceneCamera] = {}
            for n, row in enumerate(reader, start=2):
                try:
                    m = np.array([float(row[c]) for c in M_COLUMNS], np.float64).reshape(3, 3)
                    cam = SceneCamera(int(float(row["settings_output_img_width"])),
                                      int(float(row["settings_output_img_height"])), m)
                except (TypeError, ValueError) as e:
                    raise ConversionError(f"hypersim: {path} line {n}: bad camera parameters ({e})") from None
                out[row["scene_name"]] = cam
    except OSError as e:
        raise ConversionError(f"hypersim: cannot read --camera-params {path}: {e.strerror or e}") from None
    return out


@register
class Hypersim(Converter):
    """Hypersim (Roberts et al. 2021): photorealistic indoor renders; depth is ray distance, written as planar z."""

    name = "hypersim"
    kind = "synthetic"
    summary = "Hypersim float16 HDF5 ray distance -> planar z with exact per-scene (tilt-shift) rays; NaN invalid"
    layout = """ROOT/ai_VVV_NNN/images/scene_cam_XX_geometry_hdf5/frame.IIII.depth_meters.hdf5  (dataset "dataset")
    float16 metres, Euclidean distance to the optical centre, NaN = no geometry.
    --camera-params metadata_camera_parameters.csv (ml-hypersim contrib/mikeroberts3000) gives exact rays."""
    Options = HypersimOptions
    # degenerate (constant) renders
    curation_defaults = {"min_depth_spread": 0.01}
    options: HypersimOptions

    def validate(self) -> None:
        o = self.options
        if not 0 < o.fallback_hfov_deg < 180:
            raise ConversionError(f"hypersim: --fallback-hfov-deg must be in (0, 180), got {o.fallback_hfov_deg}")
        self._cameras: dict[str, SceneCamera] | None = None
        if o.camera_params:
            self._cameras = load_camera_params(Path(o.camera_params))
        else:
            warnings.warn("hypersim: no --camera-params given; using the single-focal-length formula "
                          f"(hfov {o.fallback_hfov_deg}°), which is off by several per cent for tilt-shift scenes",
                          stacklevel=2)
        self._factors: dict[tuple, np.ndarray] = {}

    def items(self) -> list[str]:
        return self.rel_items(DEPTH_GLOB)

    def sequence_of(self, item: str) -> str:
        parts = Path(item).parts  # scene / images / scene_cam_XX_geometry_hdf5 / frame
        return "/".join(parts[:3])

    def _factor(self, key: tuple, make) -> np.ndarray:
        # one (H, W) cosine map per scene camera; a unit holds frames of few scenes, so keep a handful
        if key not in self._factors:
            if len(self._factors) >= 8:
                self._factors.pop(next(iter(self._factors)))
            self._factors[key] = make()
        return self._factors[key]

    def read(self, item: str) -> Iterator[DepthSample]:
        import h5py

        o = self.options
        p = self.path(item)
        try:
            with h5py.File(p, "r") as f:
                if "dataset" not in f:
                    raise SkipInput("no_dataset", f"{item}: HDF5 has no 'dataset' (keys {sorted(f.keys())})")
                ds = f["dataset"]
                check_pixels(0, 0, item, count=int(np.prod(ds.shape, dtype=np.int64)))  # before reading it
                raw = ds[()]
        except OSError as e:
            raise SkipInput("unreadable", f"{item}: not a readable HDF5 file ({e})") from None
        if raw.ndim != 2 or raw.dtype.kind != "f":
            raise SkipInput("bad_array", f"{item}: expected a 2-D float array, got {raw.dtype} {raw.shape}")
        h, w = raw.shape
        parts = Path(item).parts
        scene = parts[0] if len(parts) >= 4 else ""
        camera = parts[2].replace("scene_", "").replace("_geometry_hdf5", "") if len(parts) >= 4 else ""
        extra: dict = {"scene": scene, "camera": camera, "stored_as": "ray distance (converted to planar)"}
        intr: Intrinsics | None
        if self._cameras is not None:
            cam = self._cameras.get(scene)
            if cam is None:
                raise SkipInput("no_camera_params", f"{item}: scene {scene!r} is not in {o.camera_params}")
            if (cam.height, cam.width) != (h, w):
                raise SkipInput("shape_mismatch", f"{item}: depth is {w}x{h}, camera parameters say "
                                                  f"{cam.width}x{cam.height}")
            m = cam.m_cam_from_uv
            factor = self._factor(("csv", scene, h, w),
                                  lambda: raygeom.planar_factor(raygeom.rays_from_cam_from_uv(m, h, w)))
            intr = raygeom.pinhole_from_cam_from_uv(m, h, w)
            extra.update(ray_model="M_cam_from_uv", M_cam_from_uv=m.tolist(),
                         camera_model="pinhole" if intr is not None else "tilt_shift")
            if intr is None:
                extra["intrinsics_approx"] = raygeom.pinhole_from_cam_from_uv(m, h, w, force=True).to_json()
        else:
            f_px = raygeom.fx_from_fov(w, math.radians(o.fallback_hfov_deg))
            intr = Intrinsics(f_px, f_px, (w - 1) / 2, (h - 1) / 2)
            factor = self._factor(("fov", h, w), lambda: raygeom.planar_factor(
                raygeom.pinhole_rays(h, w, intr.fx, intr.fy, intr.cx, intr.cy)))
            extra.update(ray_model="single_focal_fallback", camera_model="assumed_pinhole")
        with np.errstate(invalid="ignore"):
            planar = (raw.astype(np.float64) * factor).astype(np.float32)  # NaN stays NaN → invalid
        yield DepthSample(origin={"path": item}, depth=planar, source_encoding="float16 hdf5 'dataset', metres, "
                          "ray distance", sensor=f"hypersim-{camera}" if camera else "hypersim", split=o.split,
                          intrinsics=intr, extra=extra, max_depth=o.max_depth)
