"""``taskonomy``: Taskonomy renders (Zamir et al. 2018), uint16 in units of 1/512 m, 65535 = invalid.

Layout (per building, as unpacked from the Taskonomy / Omnidata downloads)::

    ROOT/<building>/depth_zbuffer/point_<p>_view_<v>_domain_depth_zbuffer.png      planar z
    ROOT/<building>/depth_euclidean/point_<p>_view_<v>_domain_depth_euclidean.png  ray distance
    ROOT/<building>/point_info/point_<p>_view_<v>_domain_point_info.json           "field_of_view_rads", ...

(also the Omnidata nesting ``ROOT/depth_zbuffer/taskonomy/<building>/...`` with ``ROOT/point_info/taskonomy/
<building>/...``, and the sample model's ``points/*_domain_fixatedpose.json``). Depth: uint16, metres =
value / 512 (128 m range), 65535 = no geometry. 512×512 images; the per-image horizontal field of view gives
fx = fy = (W/2) / tan(fov/2), cx = (W−1)/2, cy = (H−1)/2.

``--domain zbuffer`` (default) converts the planar z-buffer bit-exactly. ``euclidean`` converts the ray-distance
maps to planar z, ``z = dist / sqrt(((x−cx)/fx)² + ((y−cy)/fy)² + 1)`` (float metres), which needs the image's
FoV: a frame without its point_info JSON takes ``--fov`` (degrees) when given, else it is skipped
(``missing_fov``); a z-buffer frame without either is converted with no intrinsics. ``both`` converts both (they
are two views of the same geometry). A point_info JSON always wins over ``--fov``; each sample records which was
used (``extra.fov_from``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from defm_data.convert.sources import raygeom
from defm_data.convert.converter import ConversionError, ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.common import SideFileError, Uint16PngConverter, find_part, read_json
from defm_data.format.sample import DepthSample, Intrinsics

DOMAINS = {"zbuffer": "depth_zbuffer", "euclidean": "depth_euclidean"}
INVALID = 65535
DIVISOR = 512.0
INFO_DIRS = (("point_info", "point_info.json"), ("points", "fixatedpose.json"))


@dataclass
class TaskonomyOptions(ConverterOptions):
    domain: str = option("zbuffer", "zbuffer (planar, exact), euclidean (ray distance -> planar) or both",
                         choices=("zbuffer", "euclidean", "both"))
    fov: float | None = option(None, "horizontal field of view in degrees for frames without a point_info JSON "
                                     "(needed to turn depth_euclidean into planar depth)")
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


def read_fov(path: Path) -> float:
    """``field_of_view_rads`` from a Taskonomy point-info JSON."""
    data = read_json(path)
    try:
        fov = float(data["field_of_view_rads"])
    except (KeyError, TypeError, ValueError):
        raise SideFileError(f"{path}: no numeric field_of_view_rads") from None
    if not 0 < fov < math.pi:
        raise SideFileError(f"{path}: field_of_view_rads {fov} is not in (0, π)")
    return fov


@register
class Taskonomy(Uint16PngConverter):
    """Taskonomy: 4.5M renders of 600 scanned buildings."""

    name = "taskonomy"
    kind = "real"  # renders of real building scans, grouped with the real sensors' sources
    summary = "Taskonomy zbuffer (/512, 65535 invalid) or depth_euclidean ray distance -> planar; FoV per image"
    layout = """ROOT/<building>/depth_zbuffer/point_<p>_view_<v>_domain_depth_zbuffer.png   uint16 /512 m, 65535 invalid
    ROOT/<building>/depth_euclidean/..._domain_depth_euclidean.png (ray distance; --domain euclidean)
    ROOT/<building>/point_info/point_<p>_view_<v>_domain_point_info.json (field_of_view_rads)"""
    Options = TaskonomyOptions
    options: TaskonomyOptions
    divisor = DIVISOR
    invalid_codes = (INVALID,)
    source_encoding = "uint16 png, 1/512 m, 65535 invalid (z-buffer, planar)"
    sensor = "taskonomy-render"

    def validate(self) -> None:
        fov = self.options.fov
        if fov is not None and not 0 < fov < 180:
            raise ConversionError(f"taskonomy: --fov must be in (0, 180) degrees, got {fov}")

    def item_patterns(self) -> tuple[str, ...]:
        d = self.options.domain
        domains = list(DOMAINS.values()) if d == "both" else [DOMAINS[d]]
        return tuple(f"**/{dom}/**/point_*_domain_{dom}.png" for dom in domains)

    def _domain_dir(self, item: str) -> str:
        i = find_part(item, set(DOMAINS.values()))
        return Path(item).parts[i] if i is not None else ""

    def sequence_of(self, item: str) -> str:
        return str(Path(item).parent)

    def _fov(self, item: str) -> tuple[float, str] | None:
        """(field of view in radians, where it came from): the image's point_info JSON, else ``--fov``."""
        parts = list(Path(item).parts)
        i = find_part(item, set(DOMAINS.values()))
        if i is not None:
            dom = parts[i]
            prefix = parts[-1][: -len(f"{dom}.png")]  # "point_<p>_view_<v>_domain_"
            for folder, suffix in INFO_DIRS:
                f = self.base / Path(*parts[:i], folder, *parts[i + 1:-1], prefix + suffix)
                fov = self.optional_side(f, read_fov)
                if fov is not None:
                    return fov, folder
        if self.options.fov is not None:
            return math.radians(self.options.fov), "--fov"
        return None

    def extra_for(self, item: str) -> dict:
        got = self._fov(item)
        return {"fov_from": got[1]} if got else {}

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        got = self._fov(item)
        if got is None:
            return None
        fov = got[0]
        h, w = shape
        f = raygeom.fx_from_fov(w, fov)
        return Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2)

    def read(self, item: str) -> Iterator[DepthSample]:
        if self._domain_dir(item) != DOMAINS["euclidean"]:
            yield from super().read(item)
            return
        codes = self.read_uint16(item)
        h, w = codes.shape
        intr = self.intrinsics_for(item, (h, w))
        if intr is None:
            raise SkipInput("missing_fov", f"{item}: no point_info JSON with field_of_view_rads and no --fov; ray "
                                           "distance cannot become planar depth without the focal length")
        dist = codes.astype(np.float64) / DIVISOR
        dist[codes == INVALID] = np.nan  # NaN stays NaN through the conversion → invalid
        with np.errstate(invalid="ignore"):
            planar = raygeom.ray_to_planar(dist, intr.fx, intr.fy, intr.cx, intr.cy)
        yield DepthSample(origin={"path": item}, depth=planar, source_encoding="uint16 png, 1/512 m, 65535 invalid "
                          "(euclidean ray distance, converted to planar)", sensor=self.sensor, split=self.options.split,
                          intrinsics=intr, extra={"stored_as": "ray distance (converted to planar)",
                                                  **self.extra_for(item)},
                          max_depth=self.options.max_depth)
