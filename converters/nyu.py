"""``nyu``: NYU Depth v2 (Silberman et al. 2012), Kinect v1: the labeled ``.mat`` and the raw PGM dumps.

Layout::

    ROOT/nyu_depth_v2_labeled.mat                       MATLAB v7.3 (HDF5): depths, rawDepths (N, 640, 480) float m
    ROOT/<scene>/d-<timestamp>-<frame>.pgm              raw dump: 640×480 16-bit PGM of Kinect disparity
    ROOT/<scene>/r-<timestamp>-<frame>.ppm              (RGB, INDEX.txt, a-*.dump: not used)

Labeled set: h5py sees MATLAB's column-major arrays as (N, 640, 480); each image is transposed to 480×640.
``--labeled-depth depths`` (default: the toolbox's colourised hole-filling) or ``rawDepths`` (projected raw
depth, 0 = hole). One item per image (``nyu_depth_v2_labeled.mat/00000``). Depth is registered to the RGB camera,
so the RGB intrinsics apply: fx 518.858, fy 519.470, cx 325.582, cy 253.736 (toolbox ``camera_params.m``).

Raw PGM: the samples are **little-endian despite the PGM header** (a standard reader byte-swaps them); values are
11-bit disparity, metres = 351.3 / (1092.5 − raw) (toolbox ``depth_rel2depth_abs``), raw 2047 = no return. The
toolbox clamps to 0–10 m; clamping invents depth, so depth beyond ``--max-depth`` (10 m) is invalid here. A file
with values above 2047 when read little-endian is refused (``not_kinect_disparity``); ``--pgm-byteorder big``
reads a re-saved, standard PGM. Raw frames are in the depth camera: fx 582.624, fy 582.691, cx 313.045,
cy 238.444. (The toolbox uses these with MATLAB's 1-based pixel grid in places **(U)**; they are recorded as
published.)

Splits: the official ``splits.mat`` (``trainNdxs``/``testNdxs``, 1-based) beside the labeled file sets train/test
per image; otherwise every sample gets ``--split``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from defm_data.convert.converter import ConversionError, Converter, ConverterOptions, SkipInput, option, register
from defm_data.convert.limits import check_pixels
from defm_data.convert.sources.depthio import read_pgm_raw
from defm_data.format.sample import DepthSample, Intrinsics

RGB_K = Intrinsics(5.1885790117450188e02, 5.1946961112127485e02, 3.2558244941119034e02, 2.5373616633400465e02)
DEPTH_K = Intrinsics(5.8262448167737955e02, 5.8269103270988637e02, 3.1304475870804731e02, 2.3844389626620386e02)
PARAM1, PARAM2 = 351.3, 1092.5
NO_RETURN = 2047


@dataclass
class NyuOptions(ConverterOptions):
    labeled_depth: str = option("depths", "labeled .mat field: depths (filled) or rawDepths (with holes)",
                                choices=("depths", "rawDepths"))
    pgm_byteorder: str = option("little", "raw PGM sample byte order: little (NYU's dumps) or big (standard PGM)",
                                choices=("little", "big"))
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(10.0, "depth beyond this many metres becomes invalid (toolbox range 0-10 m)")


def disparity_to_metres(raw: np.ndarray) -> np.ndarray:
    """NYU raw Kinect disparity → float32 metres; 2047 and non-positive results become 0 (invalid)."""
    r = raw.astype(np.float64)
    with np.errstate(divide="ignore"):
        m = PARAM1 / (PARAM2 - r)
    m[(raw == NO_RETURN) | ~(m > 0)] = 0.0
    return m.astype(np.float32)


@register
class Nyu(Converter):
    """NYU Depth v2: indoor Kinect v1 video of 464 scenes, 1449 densely labeled frames."""

    name = "nyu"
    kind = "real"
    summary = "NYU Depth v2: labeled .mat (h5py, depths/rawDepths) and raw little-endian disparity PGMs"
    layout = """ROOT/nyu_depth_v2_labeled.mat (HDF5: depths (N,640,480) float m, transposed per image)
    ROOT/<scene>/d-<timestamp>-<frame>.pgm   raw disparity, little-endian: m = 351.3/(1092.5 - raw), 2047 invalid"""
    Options = NyuOptions
    options: NyuOptions

    def validate(self) -> None:
        self._splits: dict[str, dict[int, str] | None] = {}

    @property
    def base(self) -> Path:
        assert self.root is not None
        return self.root if self.root.is_dir() else self.root.parent

    def items(self) -> list[str]:
        import h5py

        out: list[str] = []
        mats = [self.root.name] if self.root.is_file() and self.root.suffix == ".mat" else \
            self.rel_items("**/*.mat") if self.root.is_dir() else []
        key = self.options.labeled_depth
        for rel in mats:
            p = self.base / rel
            try:
                with h5py.File(p, "r") as f:
                    n = f[key].shape[0] if key in f else None
                    keys = sorted(f.keys())
            except OSError as e:  # e.g. splits.mat (MATLAB v5): not the labeled set
                if self.root.is_file():
                    raise ConversionError(f"nyu: {p} is not an HDF5 (MATLAB v7.3) file: {e}") from None
                continue
            if n is None:
                if self.root.is_file():
                    raise ConversionError(f"nyu: {p} has no {key!r} (keys {keys})")
                continue
            out.extend(f"{rel}/{i:05d}" for i in range(n))
        if self.root.is_file():
            out += [self.root.name] if self.root.suffix == ".pgm" else []
        else:
            out += self.rel_items("**/d-*.pgm")
        return sorted(out)

    def sequence_of(self, item: str) -> str:
        return item.rsplit("/", 1)[0] if ".mat/" in item else str(Path(item).parent)

    def read(self, item: str) -> Iterator[DepthSample]:
        if ".mat/" in item:
            yield self._read_labeled(item)
        else:
            yield self._read_pgm(item)

    def _read_labeled(self, item: str) -> DepthSample:
        import h5py

        rel, idx = item.rsplit("/", 1)
        key = self.options.labeled_depth
        try:
            with h5py.File(self.base / rel, "r") as f:
                ds = f[key]
                if ds.ndim != 3:
                    raise SkipInput("bad_array", f"{item}: {key} has shape {ds.shape}, expected (N, 640, 480)")
                check_pixels(0, 0, item, count=int(np.prod(ds.shape[1:], dtype=np.int64)))  # before reading it
                img = np.asarray(ds[int(idx)], np.float32).T  # MATLAB column-major: (W, H) → (H, W)
                scene = _scene_name(f, int(idx))
        except OSError as e:
            raise SkipInput("unreadable", f"{item}: {e}") from None
        extra = {"scene": scene} if scene else {}
        split = self._official_split(Path(rel).parent, int(idx))
        return DepthSample(origin={"path": rel, "index": int(idx)}, depth=np.ascontiguousarray(img),
                           source_encoding=f"float32 metres, labeled .mat {key}", sensor="kinect-v1",
                           split=split or self.options.split, intrinsics=RGB_K, extra=extra,
                           max_depth=self.options.max_depth)

    def _official_split(self, folder: Path, index: int) -> str | None:
        """train/test from the official ``splits.mat`` (1-based trainNdxs/testNdxs) next to the labeled file."""
        key = str(folder)
        if key not in self._splits:
            self._splits[key] = _read_splits(self.base / folder / "splits.mat")
        table = self._splits[key]
        return table.get(index + 1) if table else None

    def _read_pgm(self, item: str) -> DepthSample:
        order = "<" if self.options.pgm_byteorder == "little" else ">"
        raw = read_pgm_raw(self.base / item, byteorder=order)  # a DepthReadError is a SkipInput("unreadable")
        if raw.dtype != np.uint16:
            raise SkipInput("not_16bit", f"{item}: 8-bit PGM; NYU raw depth is 16-bit disparity")
        if raw.max(initial=0) > NO_RETURN:
            hint = _byteorder_hint(raw, self.options.pgm_byteorder)
            raise SkipInput("not_kinect_disparity", f"{item}: values up to {raw.max()} read "
                            f"{self.options.pgm_byteorder}-endian; Kinect disparity is 11-bit{hint}")
        return DepthSample(origin={"path": item}, depth=disparity_to_metres(raw),
                           source_encoding="16-bit PGM (little-endian) Kinect disparity, m = 351.3/(1092.5 - raw)",
                           sensor="kinect-v1", split=self.options.split, intrinsics=DEPTH_K,
                           max_depth=self.options.max_depth)


def _byteorder_hint(raw: np.ndarray, given: str) -> str:
    """What the other byte order would give, phrased for the order the user chose (never "try the option you
    already passed")."""
    if raw.byteswap().max(initial=0) > NO_RETURN:
        return " in either byte order (not a Kinect disparity dump)"
    if given == "little":
        return "; read big-endian they fit (a re-saved, standard PGM: pass --pgm-byteorder big)"
    return "; read little-endian, NYU's own byte order, they fit (leave out --pgm-byteorder big)"


def _read_splits(path: Path) -> dict[int, str] | None:
    if not path.exists():
        return None
    import scipy.io

    try:
        m = scipy.io.loadmat(str(path))
        table = {int(i): "train" for i in np.asarray(m["trainNdxs"]).reshape(-1)}
        table.update({int(i): "test" for i in np.asarray(m["testNdxs"]).reshape(-1)})
        return table
    except (OSError, ValueError, KeyError, TypeError, NotImplementedError):
        return None


def _scene_name(f, index: int) -> str | None:
    """The labeled set's ``scenes{index}`` string (a cell of char arrays), when present and readable."""
    try:
        ref = f["scenes"][0][index]
        chars = np.asarray(f[ref]).reshape(-1)
        return "".join(chr(int(c)) for c in chars)
    except (KeyError, IndexError, TypeError, ValueError, OSError):
        return None
