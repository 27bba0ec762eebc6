"""``tum``: TUM RGB-D benchmark sequences (Sturm et al. 2012), uint16 PNG in units of 1/5000 m.

Layout (each sequence as unpacked from its ``.tgz``)::

    ROOT/rgbd_dataset_freiburg1_xyz/depth.txt              "# ..." header, then "timestamp depth/<timestamp>.png"
    ROOT/rgbd_dataset_freiburg1_xyz/depth/1305031102.160407.png
    ROOT/rgbd_dataset_freiburg1_xyz/rgb.txt                optional: pairs each depth frame with an RGB frame
    ROOT/rgbd_dataset_freiburg1_xyz/rgb/1305031102.175304.png

Depth: uint16, metres = value / 5000, 0 = invalid; registered to the RGB camera. The frames are the ones
``depth.txt`` lists (a sequence without ``depth.txt`` falls back to every ``depth/*.png``). When ``rgb.txt`` exists,
each depth frame is paired with an RGB frame the way TUM's ``associate.py`` does it: candidate pairs within
``--max-time-difference`` (0.02 s) are taken greedily, closest first, each frame used once; the RGB file and the
time offset go in ``extra``. ``--require-rgb`` drops depth frames without a partner (reason ``no_rgb_pair``).

Intrinsics **(U)**: the depth is registered to the RGB image, so the RGB calibration applies; ``--intrinsics
calibrated`` (default) uses TUM's published RGB calibration for the sequence's camera (freiburg1
517.3/516.5/318.6/255.3, freiburg2 520.9/521.0/325.1/249.7, freiburg3 535.4/539.2/320.1/247.6), ``ros-default``
uses 525/525/319.5/239.5 (the ROS / OpenNI defaults that many pipelines assume for these frames);
a sequence whose name names no freiburg camera gets ros-default.
"""
from __future__ import annotations

import bisect
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from defm_data.convert.converter import ConversionError, ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.common import SideFileError, Uint16PngConverter, read_text
from defm_data.format.sample import Intrinsics

CALIBRATED = {
    "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3),
    "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7),
    "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6),
}
ROS_DEFAULT = Intrinsics(525.0, 525.0, 319.5, 239.5)
_FREIBURG = re.compile(r"freiburg(\d)")


@dataclass
class TumOptions(ConverterOptions):
    intrinsics: str = option("calibrated", "calibrated (TUM's per-camera RGB calibration) or ros-default "
                                           "(525/525/319.5/239.5)", choices=("calibrated", "ros-default"))
    max_time_difference: float = option(0.02, "seconds: largest depth/RGB time offset accepted as a pair")
    require_rgb: bool = option(False, "skip depth frames that have no RGB partner in rgb.txt")
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


def read_frame_list(path: Path) -> list[tuple[float, str]]:
    """TUM ``depth.txt`` / ``rgb.txt``: ``timestamp filename`` per line, ``#`` comments."""
    out: list[tuple[float, str]] = []
    for n, line in enumerate(read_text(path).splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (IndexError, ValueError):
            raise SideFileError(f"{path} line {n}: expected 'timestamp filename', got {line!r}") from None
    return out


def associate(first: list[tuple[float, str]], second: list[tuple[float, str]],
              max_difference: float) -> dict[str, tuple[str, float]]:
    """Greedy one-to-one pairing by time (TUM ``associate.py``'s rule): all pairs closer than ``max_difference``,
    closest first, each entry used once. Returns first-filename → (second-filename, offset in s)."""
    order = sorted(range(len(second)), key=lambda j: second[j][0])
    times = [second[j][0] for j in order]
    cands = []
    for i, (a, _) in enumerate(first):  # only neighbours in time can pair: scan a window, not all pairs
        for k in range(bisect.bisect_left(times, a - max_difference), bisect.bisect_right(times, a + max_difference)):
            j = order[k]
            if abs(a - second[j][0]) < max_difference:
                cands.append((abs(a - second[j][0]), i, j))
    used_i: set[int] = set()
    used_j: set[int] = set()
    out: dict[str, tuple[str, float]] = {}
    for _, i, j in sorted(cands):
        if i in used_i or j in used_j:
            continue
        used_i.add(i)
        used_j.add(j)
        out[first[i][1]] = (second[j][1], second[j][0] - first[i][0])
    return out


@register
class Tum(Uint16PngConverter):
    """TUM RGB-D: Kinect sequences with ground-truth trajectories."""

    name = "tum"
    summary = "TUM RGB-D sequences: uint16 /5000 PNGs listed in depth.txt, paired with rgb.txt"
    layout = """ROOT/rgbd_dataset_freiburgN_*/depth.txt + depth/<timestamp>.png (uint16, 1/5000 m, 0 = invalid)
    optional rgb.txt + rgb/<timestamp>.png for pairing; intrinsics per freiburg camera (--intrinsics)"""
    Options = TumOptions
    options: TumOptions
    divisor = 5000.0
    source_encoding = "uint16 png, 1/5000 m"
    sensor = "kinect-v1"

    def validate(self) -> None:
        if not self.options.max_time_difference > 0:
            raise ConversionError("tum: --max-time-difference must be positive")

    def items(self) -> list[str]:
        if self.root.is_file():
            return [self.root.name] if self.root.suffix == ".png" else []
        listings = self.rel_items("**/depth.txt")
        pngs = self.rel_items("**/depth/*.png")
        sequences = sorted({Path(p).parent for p in listings} | {Path(p).parent.parent for p in pngs})
        by_seq: dict[Path, list[str]] = {}
        for p in pngs:
            by_seq.setdefault(Path(p).parent.parent, []).append(p)
        out: list[str] = []
        for seq in sequences:
            listing = self.base / seq / "depth.txt"
            if listing.exists():
                try:
                    frames = read_frame_list(listing)
                except SideFileError as e:  # this sequence's list is broken: count it, convert the others
                    self.skip_at_enumeration(str(seq / "depth.txt"), "bad_frame_list", str(e))
                    continue
                out.extend(str(seq / name) for _, name in frames)
            else:
                out.extend(by_seq.get(seq, []))
        return sorted(set(out))

    def sequence_of(self, item: str) -> str:
        return str(Path(item).parent.parent)

    def _pairs(self, seq: str) -> dict[str, tuple[str, float]] | None:
        def make() -> dict[str, tuple[str, float]] | None:
            rgb_list = self.base / seq / "rgb.txt"
            if not rgb_list.exists():
                return None
            depth_list = self.base / seq / "depth.txt"
            depth = read_frame_list(depth_list) if depth_list.exists() else []
            return associate(depth, read_frame_list(rgb_list), self.options.max_time_difference)

        deps = (self.base / seq / "rgb.txt", self.base / seq / "depth.txt")
        try:
            return self.cached(("pairs", seq), make, deps=deps)
        except SideFileError as e:
            raise SkipInput("bad_frame_list", str(e)) from None

    def extra_for(self, item: str) -> dict[str, Any]:
        seq = self.sequence_of(item)
        pairs = self._pairs(seq)
        name = str(Path(item).relative_to(seq)) if seq != "." else item
        if pairs is None:
            return {}
        if name not in pairs:
            if self.options.require_rgb:
                raise SkipInput("no_rgb_pair", f"{item}: no rgb.txt frame within {self.options.max_time_difference} s")
            return {"rgb": None}
        rgb, dt = pairs[name]
        return {"rgb": str(Path(seq) / rgb) if seq != "." else rgb, "rgb_time_offset": round(dt, 6)}

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        if self.options.intrinsics == "ros-default":
            return ROS_DEFAULT
        m = _FREIBURG.search(item if not self.root.is_file() else str(self.root))
        return CALIBRATED.get(f"freiburg{m.group(1)}", ROS_DEFAULT) if m else ROS_DEFAULT
