"""``metagraspnet``: MetaGraspNet simulated bin-picking scenes (float depth in **centimetres** in ``.npz``).

Layout (the repository's ``dataset_sim``; ROOT may be ``dataset_sim`` or a folder above it)::

    ROOT/**/scene{N}/{viewpt}.npz                 key "depth": float, centimetres, NaN = no depth
    ROOT/**/scene{N}/{viewpt}_camera_params.json  "fx", "fy" in pixels

Intrinsics follow the publisher's loader (``Scripts/colored_pcl.py``): fx, fy from the JSON and the principal
point at ``cx = W/2``, ``cy = H/2``; metres = value / 100 (its ``depth_scale=100``). Only ``{viewpt}.npz`` is
read: ``{viewpt}_depth.png`` (also in ``dataset_real``) is probably a visualisation **(U)** and is never taken.
The MetaGraspNet "V2" paper uses the same repository and layout **(U)**.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from defm_data.convert.converter import ConversionError, Converter, ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.common import SideFileError, read_json
from defm_data.convert.sources.depthio import DepthReadError, read_npz_member
from defm_data.format.sample import DepthSample, Intrinsics


@dataclass
class MetaGraspNetOptions(ConverterOptions):
    glob: str = option("**/scene*/*.npz", "which files to take (relative glob); only {viewpt}.npz with an "
                                          "integer viewpoint name")
    max_depth: float = option(10.0, "depth beyond this many metres becomes invalid (the bin is within ~1.5 m)")
    split: str = option("train", "split recorded in each sample")


@register
class MetaGraspNet(Converter):
    """MetaGraspNet (Gilles et al.): physics-simulated cluttered bins seen from many viewpoints."""

    name = "metagraspnet"
    kind = "synthetic"
    summary = "MetaGraspNet sim .npz 'depth' in centimetres (NaN invalid) + {viewpt}_camera_params.json"
    layout = """ROOT/**/scene{N}/{viewpt}.npz  (key "depth", float cm, NaN = invalid)
    ROOT/**/scene{N}/{viewpt}_camera_params.json  (fx, fy; cx = W/2, cy = H/2)"""
    Options = MetaGraspNetOptions
    # degenerate (constant) renders
    curation_defaults = {"min_depth_spread": 0.01}
    options: MetaGraspNetOptions

    def validate(self) -> None:
        o = self.options
        if not o.max_depth > 0:
            raise ConversionError(f"metagraspnet: --max-depth must be positive, got {o.max_depth}")

    def items(self) -> list[str]:
        return [it for it in self.rel_items(self.options.glob) if Path(it).stem.isdigit()]

    def _intrinsics(self, item: str, w: int, h: int) -> Intrinsics:
        p = self.path(item)
        cam = p.with_name(f"{p.stem}_camera_params.json")
        try:
            data = read_json(cam)
            fx, fy = float(data["fx"]), float(data["fy"])
        except SideFileError as e:
            if e.missing:
                raise SkipInput("no_camera_params", f"{item}: {cam.name} is missing") from None
            raise SkipInput("bad_camera_params", f"{item}: {e}") from None
        except (ValueError, KeyError, TypeError) as e:
            raise SkipInput("bad_camera_params", f"{item}: {cam.name}: {e!r}") from None
        if not (fx > 0 and fy > 0):
            raise SkipInput("bad_camera_params", f"{item}: {cam.name}: fx={fx}, fy={fy}")
        return Intrinsics(fx, fy, w / 2, h / 2)

    def read(self, item: str) -> Iterator[DepthSample]:
        try:  # header checked before allocating; never unpickles
            raw = read_npz_member(self.path(item), "depth")
        except DepthReadError as e:
            if e.reason == "missing_member":
                raise SkipInput("no_depth_key", e.detail) from None
            raise
        raw = np.squeeze(raw)
        if raw.ndim != 2 or raw.dtype.kind != "f":
            raise SkipInput("bad_array", f"{item}: expected a 2-D float array in cm, got {raw.dtype} {raw.shape}")
        h, w = raw.shape
        intr = self._intrinsics(item, w, h)
        with np.errstate(invalid="ignore"):
            metres = (raw.astype(np.float64) / 100.0).astype(np.float32)  # NaN stays NaN → invalid
        scene = Path(item).parent.name
        yield DepthSample(origin={"path": item}, depth=metres, source_encoding=f"{raw.dtype} npz 'depth', cm",
                          sensor="metagraspnet-sim", split=self.options.split, intrinsics=intr,
                          extra={"scene": scene, "viewpoint": int(Path(item).stem)}, max_depth=self.options.max_depth)
