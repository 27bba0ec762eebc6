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
    depth_type: str = "planar"  # always planar z once a converter is done; "ray" only if explicitly kept;
    # "range" (distance from the sensor) for a range image, which has a ``projection`` instead of intrinsics
    projection: dict[str, Any] | None = None  # a spherical range image's projection (FORMAT.md), else None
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


#: stored dtypes whose values are counted in a histogram of their bit patterns (at most 65 536 distinct values)
COUNTABLE = {np.dtype("<u2"): np.uint16, np.dtype("|u1"): np.uint8, np.dtype("<u1"): np.uint8,
             np.dtype("<f2"): np.uint16}
#: cv2.calcHist counts in float32, exact up to 2**24 per bin: larger frames are counted in pieces this long
_CV2_MAX_PIXELS = (1 << 24) - 1
#: where OpenCV counts (uint8 frames, or no C count built): a histogram taken in row order stalls where
#: neighbouring pixels repeat a value some of the time, as real depth does (the CPU keeps mispredicting whether an
#: increment waits for the last one): counting a real 640x480 frame took 0.52-0.57 ms, a noisy one 0.29 ms.
#: Visited across up to this many bands of the frame, a pixel of each in turn, either takes 0.25-0.30 ms, the
#: reordering included (the counts do not depend on the order)
_BANDS = 256
#: at most this many elements are reordered at a time
_BAND_ELEMENTS = 1 << 20

try:  # four interleaved histograms in C: 0.17 ms a real 640x480 frame, against 0.25 for the banded calcHist
    from ._counts import count_u16 as _count_u16
except ImportError:  # installed without a C compiler: OpenCV counts
    _count_u16 = None
#: the C count's limit per call (its per-value counters are uint32)
_C_MAX_PIXELS = (1 << 32) - 1


def count_values(arr: np.ndarray, guess: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """The distinct bit patterns of a uint8 / uint16 / float16 frame (ascending, in the frame's dtype) and how often
    each occurs (int64); None for other dtypes. Costs about what one pass over the frame does.

    ``guess``: the range of bit patterns the frame probably spans (from its record), which saves the pass that
    finds it. It is only a guess: when the counts in it do not add up to every pixel, the range is measured.
    """
    view = COUNTABLE.get(arr.dtype)
    if view is None:
        return None
    width = int(arr.shape[-1]) if arr.ndim else 1
    bits = np.ascontiguousarray(arr).view(view).reshape(1, -1)
    in_c = _count_u16 is not None and view is np.uint16 and bits.size <= _C_MAX_PIXELS
    if not in_c and bits.size > _CV2_MAX_PIXELS:
        present, counts = _count_in_pieces(bits, width)
    else:
        count = _count_in_c if in_c else _count_in_range
        full = (1 << (8 * bits.itemsize)) - 1
        for r in ([guess] if guess is not None and 0 <= guess[0] <= guess[1] <= full else []) + [None]:
            lo, hi = r if r is not None else _value_range(bits)
            present, counts = count(bits, lo, hi, width)
            if int(counts.sum()) == bits.size:
                break  # else pixels lie outside the guessed range: measure it
    return present.astype(view, copy=False).view(arr.dtype), counts


def _value_range(bits: np.ndarray) -> tuple[int, int]:
    """The smallest and largest value of ``bits``, in one pass."""
    import cv2

    lo, hi = cv2.minMaxLoc(bits)[:2]
    return int(lo), int(hi)


def _count_in_c(bits: np.ndarray, lo: int, hi: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_count_in_range` by the C count, which needs no reordering (``width`` is not used)."""
    values, counts = np.empty(hi - lo + 1, np.uint16), np.empty(hi - lo + 1, np.int64)
    distinct, _ = _count_u16(bits, lo, hi, values, counts)
    return values[:distinct].copy(), counts[:distinct].copy()  # not views of the whole range's buffers


def _count_in_range(bits: np.ndarray, lo: int, hi: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """The present values of ``bits`` in ``[lo, hi]`` and their int64 counts (pixels outside are not counted)."""
    hist = _histogram(bits, lo, hi, width)
    present = np.flatnonzero(hist != 0)  # a tenth of the time of flatnonzero on the float32 counts themselves
    return present + lo, hist[present].astype(np.int64)


def _count_in_pieces(bits: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_count_in_range` over the whole range of a frame too large for one float32 ``calcHist``."""
    pieces = [bits[:, i:i + _CV2_MAX_PIXELS] for i in range(0, bits.size, _CV2_MAX_PIXELS)]
    extremes = [_value_range(p) for p in pieces]
    lo, hi = min(e[0] for e in extremes), max(e[1] for e in extremes)
    hist = np.zeros(hi - lo + 1, np.int64)
    for p in pieces:
        hist += _histogram(p, lo, hi, width).astype(np.int64)
    present = np.flatnonzero(hist)
    return present + lo, hist[present]


def _histogram(bits: np.ndarray, lo: int, hi: int, width: int) -> np.ndarray:
    """float32 counts of the values ``lo..hi`` of ``bits`` (1, n), a frame with rows ``width`` long, visited
    across :data:`_BANDS` bands a pixel of each in turn (``calcHist``: a third of ``np.bincount``'s time, with no
    cast to intp, over the used range only)."""
    import cv2

    size, value_range = [hi - lo + 1], [lo, hi + 1]
    n = bits.shape[1]
    # bands 3.618 rows long: one band's pixel lies rows below the last and, as the golden ratio's fraction of a
    # row aside, in no column a recent visit was in (whole or half rows line up with what was just counted)
    band = 3 * width + (width * 618) // 1000 + 1
    bands = min(_BANDS, n // band, _BAND_ELEMENTS // band)
    if bands < 2:
        return cv2.calcHist([bits], [0], None, size, value_range).reshape(-1)
    span = bands * band
    reordered = np.empty((band, bands), bits.dtype)
    hist = None
    for start in range(0, n - span + 1, span):
        cv2.transpose(bits[0, start:start + span].reshape(bands, band), dst=reordered)
        hist = cv2.calcHist([reordered.reshape(1, -1)], [0], None, size, value_range, hist=hist,
                            accumulate=hist is not None)
    if n % span:
        hist = cv2.calcHist([bits[:, n - n % span:]], [0], None, size, value_range, hist=hist, accumulate=True)
    return hist.reshape(-1)


def summary_of_counts(values_m: np.ndarray, counts: np.ndarray) -> dict[str, float]:
    """:func:`depth_summary` of a frame given as its distinct float32 metres (ascending) and their counts.

    The median is ``np.median`` of the one or two middle values, which is what ``np.median`` of the whole frame
    computes once it has found them, so every field has the bits of :func:`depth_summary`.
    """
    n = int(counts.sum())
    valid = values_m > 0
    vals, cnt = values_m[valid], counts[valid]
    nv = int(cnt.sum())
    if nv == 0:
        return {"valid_fraction": 0.0, "depth_min": 0.0, "depth_median": 0.0, "depth_max": 0.0}
    ends = np.cumsum(cnt)  # sorted position of each value's last copy, + 1
    middle = [nv // 2 - 1, nv // 2] if nv % 2 == 0 else [nv // 2]
    mids = vals[np.searchsorted(ends, middle, side="right")]
    return {
        "valid_fraction": round(nv / n, 6),
        "depth_min": _f(vals[0]),
        "depth_median": _f(np.median(mids)),
        "depth_max": _f(vals[-1]),
    }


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
        if raw.dtype.kind == "u" and raw.dtype.itemsize <= 2:  # fits uint16 as it is: no int64 round trip
            codes16 = raw.astype(np.uint16, copy=bool(invalid))  # a copy only where invalid values are zeroed
            for v in invalid:
                if 0 <= int(v) <= 65535:
                    codes16[codes16 == int(v)] = 0
            return DepthSample(origin=origin, codes=codes16, divisor=divisor, **fields)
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
