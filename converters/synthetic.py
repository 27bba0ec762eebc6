"""``synthetic``: the embedded default, procedurally ray-cast depth at three metric regimes (no input needed)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

from defm_data.convert.converter import ConversionError, Converter, ConverterOptions, option, register
from defm_data.format.sample import DepthSample, Intrinsics
from defm_data.convert.sources.synth import REGIME_PARAMS, REGIMES, SEG_CLASSES, SEG_IGNORE, SHAPES, Frame, render


@dataclass
class SyntheticOptions(ConverterOptions):
    count: int = option(1000, "number of frames")
    seed: int = option(0, "random seed (same seed, same frames, same bytes)")
    regime: str = option("all", "tabletop | rooms | outdoor | all (cycles through the three)")
    width: int = option(160, "image width in pixels")
    height: int = option(128, "image height in pixels")
    artifacts: bool = option(True, "add sensor artefacts (axial noise, edge dropout, holes)")
    split: str = option("train", "split recorded in each sample")


@register
class Synthetic(Converter):
    name = "synthetic"
    kind = "synthetic"
    summary = "procedural ray-cast scenes: tabletop 0.2-1.5 m, rooms 1-10 m, outdoor 5-100 m; 9 shape classes"
    layout = "(no input) frames are generated from --seed; class = the dominant object's shape"
    needs_input = False
    Options = SyntheticOptions
    options: SyntheticOptions
    curation_defaults = {"min_valid_fraction": 0.0}

    def validate(self) -> None:
        o = self.options
        if o.regime != "all" and o.regime not in REGIMES:
            raise ConversionError(f"synthetic: --regime must be one of {REGIMES + ('all',)}, got {o.regime!r}")
        if o.count < 0 or o.width < 16 or o.height < 16:
            raise ConversionError("synthetic: need count >= 0 and an image of at least 16x16")

    def _regime(self, i: int) -> str:
        return REGIMES[i % 3] if self.options.regime == "all" else self.options.regime

    def items(self) -> list[str]:
        # index first, so sorted order interleaves the regimes
        return [f"{i:08d}_{self._regime(i)}" for i in range(self.options.count)]

    def sequence_of(self, item: str) -> str:
        return item.split("_", 1)[1]

    def frame(self, index: int, regime: str) -> Frame:
        """The rendered frame of an item (a subclass may render other frames under the same record)."""
        o = self.options
        return render(o.seed, regime, index, width=o.width, height=o.height, artifacts=o.artifacts)

    def read(self, item: str) -> Iterator[DepthSample]:
        o = self.options
        idx, regime = item.split("_", 1)
        f = self.frame(int(idx), regime)
        yield DepthSample(
            origin={"path": item, "seed": o.seed}, depth=f.depth, source_encoding="float32 metres (rendered)",
            sensor=f"synthetic-{regime}", split=o.split, intrinsics=Intrinsics(f.fx, f.fy, f.cx, f.cy),
            labels={"class": f.label, "class_name": SHAPES[f.label], "regime": regime},
            seg=f.seg, seg_classes=list(SEG_CLASSES), seg_ignore=SEG_IGNORE,
            max_depth=REGIME_PARAMS[regime].max_depth)
