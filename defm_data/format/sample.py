"""The sample: metric depth in metres plus a JSON record that describes it.

A converter produces :class:`DepthSample` objects. Depth is either

* integer codes in a native unit (``codes`` + ``divisor``: metres = codes / divisor), stored bit-exactly, or
* float metres (``depth``), stored as float16 (≤ 0.049 % relative error) unless asked otherwise.

Either way the reader returns float32 metres with every invalid pixel set to 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Depth beyond this is treated as invalid unless a converter says otherwise (SHIFT tops out at 1000 m).
DEFAULT_MAX_DEPTH_M = 1000.0


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float

    def to_json(self) -> dict[str, float]:
        return {"fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy)}

    def scaled(self, sx: float, sy: float) -> "Intrinsics":
        """Intrinsics after resizing the image by (sx, sy), pixel-centre convention."""
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)


@dataclass
class DepthSample:
    """One depth frame on its way from a source file to a shard.

    ``origin`` says where it came from: ``{"path": ...}`` relative to the input root, or
    ``{"bag": ..., "topic": ..., "stamp": ..., "frame_id": ...}``. It also determines the key.
    """

    origin: dict[str, Any]
    depth: np.ndarray | None = None  # float metres (any float dtype)
    codes: np.ndarray | None = None  # integer codes in the native unit
    divisor: float | None = None  # metres = codes / divisor (1000 for mm, 5000 for TUM, 256 for KITTI ...)
    source_encoding: str = ""  # human description of the on-disk encoding, e.g. "uint16 png, mm"
    sensor: str | None = ""  # None: unknown (null in the record)
    split: str = "train"
    intrinsics: Intrinsics | None = None
    depth_type: str = "planar"  # always planar z once a converter is done; "ray" only if explicitly kept
    labels: dict[str, Any] = field(default_factory=dict)  # e.g. {"class": 3, "class_name": "chair"}
    seg: np.ndarray | None = None  # optional per-pixel label map (uint8/uint16), same H×W as depth
    seg_classes: list[str] | None = None
    seg_ignore: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # converter-specific facts kept in the record
    max_depth: float = DEFAULT_MAX_DEPTH_M
    min_depth: float = 0.0

    def __post_init__(self) -> None:
        if (self.depth is None) == (self.codes is None):
            raise ValueError("a DepthSample needs exactly one of depth (float metres) or codes (integers)")
        if self.codes is not None:
            if self.divisor is None or not self.divisor > 0:
                raise ValueError("integer depth codes need a positive divisor (metres = codes / divisor)")
            if not np.issubdtype(self.codes.dtype, np.integer):
                raise ValueError(f"codes must be integers, got {self.codes.dtype}")
        arr = self.depth if self.depth is not None else self.codes
        if arr.ndim != 2:
            raise ValueError(f"depth must be 2-D (H×W), got shape {arr.shape}")
        if arr.shape[0] == 0 or arr.shape[1] == 0:
            raise ValueError(f"depth is empty: shape {arr.shape}")
        if self.seg is not None and self.seg.shape != arr.shape:
            raise ValueError(f"seg shape {self.seg.shape} differs from depth shape {arr.shape}")

    @property
    def shape(self) -> tuple[int, int]:
        arr = self.depth if self.depth is not None else self.codes
        return int(arr.shape[0]), int(arr.shape[1])


def sanitize_metres(depth: np.ndarray, *, min_depth: float = 0.0, max_depth: float = DEFAULT_MAX_DEPTH_M) -> np.ndarray:
    """float32 metres with NaN, ±inf, negative, below-min and above-max values set to 0 (invalid)."""
    d = np.asarray(depth, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(d) | (d <= 0) | (d < min_depth) | (d > max_depth)
    if bad.any():
        d = d.copy()
        d[bad] = 0.0
    return d


def codes_to_metres(codes: np.ndarray, divisor: float) -> np.ndarray:
    """The one documented decode of integer codes: float32(codes) / float32(divisor), correctly rounded."""
    # integer → float32 is exact for uint16, then one correctly rounded float32 division (same bits, one pass)
    return np.divide(codes, np.float32(divisor), dtype=np.float32)


def depth_summary(depth_m: np.ndarray, *, median: bool = True) -> dict[str, float]:
    """valid fraction and min/median/max of valid depth (0 when nothing is valid); ``median=False`` leaves out
    the median, the one costly statistic (a check can then afford to recompute the rest)."""
    valid = depth_m[depth_m > 0]
    n = depth_m.size
    out = {"valid_fraction": 0.0, "depth_min": 0.0, "depth_median": 0.0, "depth_max": 0.0}
    if valid.size:
        out = {
            "valid_fraction": round(valid.size / n, 6),
            "depth_min": _f(valid.min()),
            "depth_median": _f(np.median(valid)) if median else 0.0,
            "depth_max": _f(valid.max()),
        }
    if not median:
        del out["depth_median"]
    return out


def _f(x: Any) -> float:
    v = float(x)
    return v if math.isfinite(v) else 0.0


def divisor_from_scale(scale: float) -> float:
    """metres-per-unit → units-per-metre, cleaned of binary noise (0.001 → 1000.0, 1/6553.5 → 6553.5)."""
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    return float(f"{1.0 / scale:.9g}")


def from_raw(raw: np.ndarray, *, origin: dict[str, Any], divisor: float | None = None, scale: float = 1.0,
             invalid: tuple[float, ...] | list[float] = (), **fields: Any) -> DepthSample:
    """A sample from a raw array as read from disk.

    Integer arrays are kept as codes (metres = codes / divisor, bit-exact); listed ``invalid`` raw values become 0.
    Float arrays become metres = raw × scale (NaN/inf/negative → invalid later).
    """
    if np.issubdtype(raw.dtype, np.integer):
        if divisor is None:
            raise ValueError("integer depth needs a divisor (units per metre) or a scale")
        codes = raw.astype(np.int64)
        for v in invalid:
            codes[codes == int(v)] = 0
        if codes.min(initial=0) < 0 or codes.max(initial=0) > 65535:
            raise ValueError(f"integer depth values outside uint16 range: [{codes.min()}, {codes.max()}]")
        return DepthSample(origin=origin, codes=codes.astype(np.uint16), divisor=divisor, **fields)
    depth = raw.astype(np.float64)
    for v in invalid:
        depth[depth == v] = 0.0
    return DepthSample(origin=origin, depth=(depth * scale).astype(np.float32), **fields)
