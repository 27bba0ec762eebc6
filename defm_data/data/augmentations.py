"""Depth-specific augmentations in metric space (no colour jitter: depth has no colour).

Every op works on a float32 (H, W) array of metres with 0 = hole and follows two invariants, enforced once in
:meth:`DepthAug.__call__` so that no op can break them:

* a hole stays a hole: every pixel that is 0 on input is 0 on output (never filled, never blended);
* no negative, NaN or infinite depth is produced: such values become holes.

Ops may *create* holes (dropout, far clipping, Kinect edge loss). Randomness comes only from the explicit
``np.random.Generator`` passed to each call, so a pipeline is reproducible from its seed. The input array is never
modified.

Each op draws ``rng.random()`` first and applies itself when that is below ``p``. Range parameters accept a number
or a ``(low, high)`` pair; the value is drawn uniformly per call.
"""
from __future__ import annotations

import math
from typing import Any, ClassVar, Iterable, Mapping, Sequence

import cv2
import numpy as np

Range = float | tuple[float, float] | Sequence[float]


def _range(value: Range, name: str, *, low: float = -math.inf, high: float = math.inf) -> tuple[float, float]:
    if isinstance(value, (int, float)):
        lo = hi = float(value)
    else:
        vals = [float(v) for v in value]
        if len(vals) != 2:
            raise ValueError(f"{name}: expected a number or a (low, high) pair, got {value!r}")
        lo, hi = vals
    if not (low <= lo <= hi <= high):
        raise ValueError(f"{name}: need {low} <= low <= high <= {high}, got ({lo}, {hi})")
    return lo, hi


def _draw(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return r[0] if r[0] == r[1] else float(rng.uniform(r[0], r[1]))


class DepthAug:
    """Base class: probability handling and the hole / non-negativity invariants."""

    name: ClassVar[str] = ""

    def __init__(self, p: float = 1.0) -> None:
        if not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"{type(self).__name__}: p must be in [0, 1], got {p}")
        self.p = float(p)

    def __call__(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if depth.ndim != 2:
            raise ValueError(f"{type(self).__name__}: depth must be (H, W), got shape {depth.shape}")
        if rng.random() >= self.p:
            return depth
        d = np.asarray(depth, dtype=np.float32)
        holes = ~(d > 0)  # NaN counts as a hole
        out = np.asarray(self.apply(d, holes, rng), dtype=np.float32)
        if out is d:
            out = d.copy()
        with np.errstate(invalid="ignore"):
            bad = holes | ~np.isfinite(out) | (out <= 0)
        out[bad] = 0.0
        return out

    def apply(self, depth: np.ndarray, holes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Return a new array; holes / negatives are cleaned up by the caller."""
        raise NotImplementedError

    def params(self) -> dict[str, Any]:
        return {"p": self.p}

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, **self.params()}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params()})"


class GaussianNoise(DepthAug):
    """Additive N(0, σ) metres on valid pixels, σ drawn per image from ``sigma``."""

    name = "gaussian_noise"

    def __init__(self, p: float = 0.5, sigma: Range = (0.0, 0.01)) -> None:
        super().__init__(p)
        self.sigma = _range(sigma, "GaussianNoise.sigma", low=0.0)

    def apply(self, depth, holes, rng):
        s = _draw(rng, self.sigma)
        return depth + rng.standard_normal(depth.shape, dtype=np.float32) * np.float32(s)

    def params(self):
        return {"p": self.p, "sigma": list(self.sigma)}


class AxialNoise(DepthAug):
    """Distance-dependent axial noise of structured-light / ToF sensors (Nguyen et al. 2012):
    ``σ_z = a + b·(z − z0)²`` metres (a = 0.0012, b = 0.0019, z0 = 0.4), times a per-image ``scale``."""

    name = "axial_noise"

    def __init__(self, p: float = 0.5, scale: Range = (0.5, 1.5), a: float = 0.0012, b: float = 0.0019,
                 z0: float = 0.4) -> None:
        super().__init__(p)
        self.scale = _range(scale, "AxialNoise.scale", low=0.0)
        self.a, self.b, self.z0 = float(a), float(b), float(z0)

    def sigma(self, z: np.ndarray) -> np.ndarray:
        return np.float32(self.a) + np.float32(self.b) * (z - np.float32(self.z0)) ** 2

    def apply(self, depth, holes, rng):
        k = np.float32(_draw(rng, self.scale))
        return depth + rng.standard_normal(depth.shape, dtype=np.float32) * (self.sigma(depth) * k)

    def params(self):
        return {"p": self.p, "scale": list(self.scale), "a": self.a, "b": self.b, "z0": self.z0}


class PixelDropout(DepthAug):
    """Independent per-pixel dropout to holes at a rate drawn from ``rate``."""

    name = "pixel_dropout"

    def __init__(self, p: float = 0.5, rate: Range = (0.0, 0.01)) -> None:
        super().__init__(p)
        self.rate = _range(rate, "PixelDropout.rate", low=0.0, high=1.0)

    def apply(self, depth, holes, rng):
        r = _draw(rng, self.rate)
        out = depth.copy()
        out[rng.random(depth.shape) < r] = 0.0
        return out

    def params(self):
        return {"p": self.p, "rate": list(self.rate)}


class RandomHoles(DepthAug):
    """Random invalid rectangles and (rotated) ellipses, sizes as fractions of min(H, W)."""

    name = "random_holes"

    def __init__(self, p: float = 0.3, count: Range = (1, 4), size: Range = (0.03, 0.2),
                 shapes: Sequence[str] = ("rect", "ellipse")) -> None:
        super().__init__(p)
        self.count = _range(count, "RandomHoles.count", low=0)
        self.size = _range(size, "RandomHoles.size", low=0.0, high=1.0)
        self.shapes = tuple(shapes)
        if not self.shapes or set(self.shapes) - {"rect", "ellipse"}:
            raise ValueError(f"RandomHoles.shapes must be a non-empty subset of ('rect', 'ellipse'), got {shapes!r}")

    def apply(self, depth, holes, rng):
        h, w = depth.shape
        n = int(rng.integers(int(self.count[0]), int(self.count[1]) + 1))
        mask = np.zeros((h, w), np.uint8)
        base = min(h, w)
        for _ in range(n):
            shape = self.shapes[int(rng.integers(len(self.shapes)))]
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
            ry = max(0.5, 0.5 * base * _draw(rng, self.size))
            rx = max(0.5, 0.5 * base * _draw(rng, self.size))
            if shape == "rect":
                y0, y1 = int(max(0, round(cy - ry))), int(min(h, round(cy + ry)))
                x0, x1 = int(max(0, round(cx - rx))), int(min(w, round(cx + rx)))
                mask[y0:y1, x0:x1] = 1
            else:
                angle = float(rng.uniform(0.0, 180.0))
                cv2.ellipse(mask, (int(round(cx)), int(round(cy))), (int(round(rx)), int(round(ry))), angle,
                            0.0, 360.0, 1, thickness=-1)
        out = depth.copy()
        out[mask.astype(bool)] = 0.0
        return out

    def params(self):
        return {"p": self.p, "count": list(self.count), "size": list(self.size), "shapes": list(self.shapes)}


class Speckle(DepthAug):
    """Random-value speckles: seed pixels (rate per pixel) grown to ``blob``×``blob`` blobs that take a depth drawn
    uniformly within the image's valid range. Only valid pixels are overwritten (holes are never filled)."""

    name = "speckle"

    def __init__(self, p: float = 0.3, rate: Range = (0.0, 0.003), blob: int = 1) -> None:
        super().__init__(p)
        self.rate = _range(rate, "Speckle.rate", low=0.0, high=1.0)
        if int(blob) < 1:
            raise ValueError(f"Speckle.blob must be >= 1, got {blob}")
        self.blob = int(blob)

    def apply(self, depth, holes, rng):
        valid = ~holes
        if not valid.any():
            return depth.copy()
        lo, hi = float(depth[valid].min()), float(depth[valid].max())
        seeds = rng.random(depth.shape) < _draw(rng, self.rate)
        values = np.where(seeds, rng.uniform(lo, hi, depth.shape), 0.0).astype(np.float32)
        if self.blob > 1:
            kernel = np.ones((self.blob, self.blob), np.uint8)
            values = cv2.dilate(values, kernel)  # each blob takes the largest nearby seed value
        hit = (values > 0) & valid
        out = depth.copy()
        out[hit] = values[hit]
        return out

    def params(self):
        return {"p": self.p, "rate": list(self.rate), "blob": self.blob}


class Sticks(DepthAug):
    """Thin random line segments ("stick noise"): ``rate`` sticks per pixel, length ≤ ``max_length`` px, width
    ≤ ``max_width`` px, set to holes (``value="hole"``) or to one random in-range depth per stick
    (``value="random"``, valid pixels only)."""

    name = "sticks"

    def __init__(self, p: float = 0.3, rate: Range = (0.0, 0.00025), max_length: int = 12, max_width: int = 2,
                 value: str = "hole") -> None:
        super().__init__(p)
        self.rate = _range(rate, "Sticks.rate", low=0.0, high=1.0)
        if max_length < 1 or max_width < 1:
            raise ValueError(f"Sticks: max_length and max_width must be >= 1, got {max_length}, {max_width}")
        if value not in ("hole", "random"):
            raise ValueError(f"Sticks.value must be 'hole' or 'random', got {value!r}")
        self.max_length, self.max_width, self.value = int(max_length), int(max_width), value

    def apply(self, depth, holes, rng):
        h, w = depth.shape
        n = int(rng.poisson(_draw(rng, self.rate) * h * w))
        out = depth.copy()
        if n == 0:
            return out
        valid = ~holes
        lo, hi = (float(depth[valid].min()), float(depth[valid].max())) if valid.any() else (0.0, 0.0)
        canvas = np.zeros((h, w), np.float32)  # 0 = untouched; -1 = hole stick; > 0 = stick depth
        for _ in range(n):
            x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
            length = rng.uniform(1.0, self.max_length)
            ang = rng.uniform(0.0, math.pi)
            x1, y1 = x0 + length * math.cos(ang), y0 + length * math.sin(ang)
            width = int(rng.integers(1, self.max_width + 1))
            v = -1.0 if self.value == "hole" else float(rng.uniform(lo, hi)) if hi > 0 else -1.0
            cv2.line(canvas, (int(x0), int(y0)), (int(x1), int(y1)), v, thickness=width)
        out[canvas < 0] = 0.0
        put = (canvas > 0) & valid
        out[put] = canvas[put]
        return out

    def params(self):
        return {"p": self.p, "rate": list(self.rate), "max_length": self.max_length, "max_width": self.max_width,
                "value": self.value}


def _max_neighbour_jump(depth: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """Per pixel, the largest |z - z_n| over its valid 4-neighbours (0 where none)."""
    jump = np.zeros_like(depth)
    for axis in (0, 1):
        a = np.take(depth, np.arange(1, depth.shape[axis]), axis=axis)
        b = np.take(depth, np.arange(0, depth.shape[axis] - 1), axis=axis)
        ok = ~(np.take(holes, np.arange(1, depth.shape[axis]), axis=axis)
               | np.take(holes, np.arange(0, depth.shape[axis] - 1), axis=axis))
        diff = np.where(ok, np.abs(a - b), 0.0).astype(np.float32)
        if axis == 0:
            jump[1:] = np.maximum(jump[1:], diff)
            jump[:-1] = np.maximum(jump[:-1], diff)
        else:
            jump[:, 1:] = np.maximum(jump[:, 1:], diff)
            jump[:, :-1] = np.maximum(jump[:, :-1], diff)
    return jump


class EdgeDropout(DepthAug):
    """Flying-pixel dropout at depth discontinuities: pixels whose largest jump to a valid 4-neighbour exceeds
    ``threshold·z`` (relative, so it scales with range) are dropped with probability ``drop``, after growing the
    edge mask by ``width − 1`` px."""

    name = "edge_dropout"

    def __init__(self, p: float = 0.5, threshold: float = 0.05, drop: Range = (0.5, 1.0), width: int = 1) -> None:
        super().__init__(p)
        if threshold <= 0:
            raise ValueError(f"EdgeDropout.threshold must be > 0, got {threshold}")
        if int(width) < 1:
            raise ValueError(f"EdgeDropout.width must be >= 1, got {width}")
        self.threshold, self.width = float(threshold), int(width)
        self.drop = _range(drop, "EdgeDropout.drop", low=0.0, high=1.0)

    def edge_mask(self, depth: np.ndarray, holes: np.ndarray) -> np.ndarray:
        edges = (_max_neighbour_jump(depth, holes) > np.float32(self.threshold) * depth) & ~holes
        if self.width > 1:
            edges = cv2.dilate(edges.astype(np.uint8), np.ones((self.width, self.width), np.uint8)).astype(bool)
        return edges

    def apply(self, depth, holes, rng):
        q = _draw(rng, self.drop)
        out = depth.copy()
        out[self.edge_mask(depth, holes) & (rng.random(depth.shape) < q)] = 0.0
        return out

    def params(self):
        return {"p": self.p, "threshold": self.threshold, "drop": list(self.drop), "width": self.width}


class KinectNoise(DepthAug):
    """Kinect-style structured-light noise (after Handa et al. 2014 / Barron & Malik 2013), reimplemented:

    1. sub-pixel jitter: every pixel samples its value from a Gaussian-shifted position (σ = ``shift_std`` px),
       nearest-neighbour so holes are moved, never blended;
    2. disparity ``d = f·b / z`` px (``focal`` px, ``baseline`` m);
    3. window consistency, standing in for the 9×9 dot-pattern correlation window: on a stride-2 lattice of
       ``window``×``window`` offsets ("dots"), a pixel survives only if at least a ``min_inliers`` fraction of the
       dots that fall inside the image are valid and within ``inlier_px`` of its disparity; survivors take the mean
       disparity of those inliers. This drops pixels at depth edges (about 2 px on each side of a step with the
       defaults) and beside holes, as the sensor does, but not along the image border;
    4. disparity noise N(0, ``disparity_std``) px, then quantisation to ``1/subpixel`` px;
    5. back to depth ``z = f·b / d`` (non-positive disparity → hole).
    """

    name = "kinect"

    def __init__(self, p: float = 0.3, focal: float = 480.0, baseline: float = 0.075, shift_std: float = 0.5,
                 disparity_std: float = 1.0 / 6.0, subpixel: int = 8, window: int = 9, inlier_px: float = 1.0,
                 min_inliers: float = 0.7) -> None:
        super().__init__(p)
        if focal <= 0 or baseline <= 0 or subpixel < 1 or shift_std < 0 or disparity_std < 0:
            raise ValueError("KinectNoise: focal, baseline, subpixel must be > 0 and the stds >= 0")
        if window < 1 or window % 2 == 0:
            raise ValueError(f"KinectNoise.window must be odd and >= 1, got {window}")
        if not 0.0 <= min_inliers <= 1.0 or inlier_px <= 0:
            raise ValueError("KinectNoise: min_inliers must be in [0, 1] and inlier_px > 0")
        self.focal, self.baseline, self.shift_std = float(focal), float(baseline), float(shift_std)
        self.disparity_std, self.subpixel, self.window = float(disparity_std), int(subpixel), int(window)
        self.inlier_px, self.min_inliers = float(inlier_px), float(min_inliers)
        r = self.window // 2
        self._dots = [(dy, dx) for dy in range(-r, r + 1, 2) for dx in range(-r, r + 1, 2)]
        if (0, 0) not in self._dots:
            self._dots.append((0, 0))
        self._cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _grid(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates and the number of in-image dots per pixel, cached per crop shape."""
        key = (h, w)
        if key not in self._cache:
            if len(self._cache) > 8:
                self._cache.clear()
            gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
            seen = np.zeros((h, w), np.float32)
            for dy, dx in self._dots:
                seen[max(0, -dy):h - max(0, dy), max(0, -dx):w - max(0, dx)] += 1.0
            self._cache[key] = (gy, gx, seen)
        return self._cache[key]

    def _jitter(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.shift_std == 0:
            return depth
        gy, gx, _ = self._grid(*depth.shape)
        s = np.float32(self.shift_std)
        mx = gx + rng.standard_normal(depth.shape, dtype=np.float32) * s
        my = gy + rng.standard_normal(depth.shape, dtype=np.float32) * s
        return cv2.remap(depth, mx, my, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)

    def _window_filter(self, disp: np.ndarray) -> np.ndarray:
        r = self.window // 2
        h, w = disp.shape
        # Holes and the outside get sentinels far from any disparity, so one |Δ| test rejects them.
        src = np.where(disp > 0, disp, np.float32(-1e6))
        pad = cv2.copyMakeBorder(src, r, r, r, r, cv2.BORDER_CONSTANT, value=-2e6)
        count = np.zeros((h, w), np.float32)
        total = np.zeros((h, w), np.float32)
        thr = float(self.inlier_px)
        for dy, dx in self._dots:
            nb = pad[r + dy:r + dy + h, r + dx:r + dx + w]
            inl = cv2.absdiff(nb, disp) < thr
            count += inl
            total += nb * inl
        seen = self._grid(h, w)[2]  # dots inside the image: the border is not evidence of an edge
        keep = (disp > 0) & (count >= np.float32(self.min_inliers) * seen)
        return np.where(keep, total / np.maximum(count, 1.0), 0.0).astype(np.float32)

    def apply(self, depth, holes, rng):
        fb = np.float32(self.focal * self.baseline)
        z = self._jitter(depth, rng)
        with np.errstate(divide="ignore"):
            disp = np.where(z > 0, fb / np.where(z > 0, z, 1.0), 0.0).astype(np.float32)
        disp = self._window_filter(disp)
        noisy = disp + rng.standard_normal(disp.shape, dtype=np.float32) * np.float32(self.disparity_std)
        q = np.round(noisy * self.subpixel) / np.float32(self.subpixel)
        ok = (disp > 0) & (q > 0)
        return np.where(ok, fb / np.where(ok, q, 1.0), 0.0).astype(np.float32)

    def params(self):
        return {"p": self.p, "focal": self.focal, "baseline": self.baseline, "shift_std": self.shift_std,
                "disparity_std": self.disparity_std, "subpixel": self.subpixel, "window": self.window,
                "inlier_px": self.inlier_px, "min_inliers": self.min_inliers}


class FarClip(DepthAug):
    """Depth beyond a range limit drawn from ``max_depth`` (metres) becomes a hole, like a sensor's max range."""

    name = "far_clip"

    def __init__(self, p: float = 0.2, max_depth: Range = (5.0, 20.0)) -> None:
        super().__init__(p)
        self.max_depth = _range(max_depth, "FarClip.max_depth", low=0.0)

    def apply(self, depth, holes, rng):
        t = np.float32(_draw(rng, self.max_depth))
        return np.where(depth > t, np.float32(0), depth)

    def params(self):
        return {"p": self.p, "max_depth": list(self.max_depth)}


class GlobalScale(DepthAug):
    """Multiply all depth by one factor from ``scale``. Keep it mild: a global scale changes metric cues."""

    name = "global_scale"

    def __init__(self, p: float = 0.2, scale: Range = (0.97, 1.03)) -> None:
        super().__init__(p)
        self.scale = _range(scale, "GlobalScale.scale", low=0.0)
        if self.scale[0] <= 0:
            raise ValueError(f"GlobalScale.scale must be > 0, got {self.scale}")

    def apply(self, depth, holes, rng):
        return depth * np.float32(_draw(rng, self.scale))

    def params(self):
        return {"p": self.p, "scale": list(self.scale)}


REGISTRY: dict[str, type[DepthAug]] = {
    cls.name: cls
    for cls in (GaussianNoise, AxialNoise, PixelDropout, RandomHoles, Speckle, Sticks, EdgeDropout, KinectNoise,
                FarClip, GlobalScale)
}


def make_aug(name: str, **kwargs: Any) -> DepthAug:
    if name not in REGISTRY:
        raise ValueError(f"unknown depth augmentation {name!r}; known: {sorted(REGISTRY)}")
    try:
        return REGISTRY[name](**kwargs)
    except TypeError as e:
        raise ValueError(f"depth augmentation {name!r}: bad parameters {sorted(kwargs)} ({e})") from e


class DepthAugment:
    """Applies a sequence of :class:`DepthAug` in order with one generator."""

    def __init__(self, ops: Iterable[DepthAug] = ()) -> None:
        self.ops = list(ops)
        for op in self.ops:
            if not isinstance(op, DepthAug):
                raise TypeError(f"DepthAugment: {op!r} is not a DepthAug")

    def __call__(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        for op in self.ops:
            depth = op(depth, rng)
        return depth

    def __len__(self) -> int:
        return len(self.ops)

    @classmethod
    def from_dict(cls, cfg: Any) -> "DepthAugment":
        """Build from YAML-style config: a list ``[{"name": "axial_noise", "p": 0.5, ...}, ...]``, a mapping
        ``{"axial_noise": {"p": 0.5}, ...}`` (applied in the mapping's order), ``{"ops": [...]}``, or None/empty.
        List items may also be :class:`DepthAug` instances."""
        if cfg is None:
            return cls()
        if isinstance(cfg, DepthAugment):
            return cfg
        if isinstance(cfg, Mapping) and set(cfg) == {"ops"}:
            cfg = cfg["ops"]
        ops: list[DepthAug] = []
        if isinstance(cfg, Mapping):
            for name, kw in cfg.items():
                ops.append(make_aug(str(name), **dict(kw or {})))
        elif isinstance(cfg, (list, tuple)):
            for i, item in enumerate(cfg):
                if isinstance(item, DepthAug):
                    ops.append(item)
                    continue
                if not isinstance(item, Mapping) or "name" not in item:
                    raise ValueError(f"DepthAugment config item {i} needs a 'name': {item!r}")
                kw = {k: v for k, v in item.items() if k != "name"}
                ops.append(make_aug(str(item["name"]), **kw))
        else:
            raise ValueError(f"DepthAugment config must be a list or mapping, got {type(cfg).__name__}")
        return cls(ops)

    def to_json(self) -> list[dict[str, Any]]:
        return [op.to_json() for op in self.ops]

    def __repr__(self) -> str:
        return f"DepthAugment({self.ops!r})"


#: A starting point for global crops: sensor-like noise and dropout, no strong geometry changes.
DEFAULT_GLOBAL_AUGMENT: list[dict[str, Any]] = [
    {"name": "global_scale", "p": 0.2, "scale": [0.97, 1.03]},
    {"name": "kinect", "p": 0.2},
    {"name": "axial_noise", "p": 0.5, "scale": [0.5, 1.5]},
    {"name": "gaussian_noise", "p": 0.3, "sigma": [0.0, 0.01]},
    {"name": "edge_dropout", "p": 0.4, "threshold": 0.05},
    {"name": "pixel_dropout", "p": 0.3, "rate": [0.0, 0.01]},
    {"name": "random_holes", "p": 0.3},
    {"name": "speckle", "p": 0.2},
    {"name": "sticks", "p": 0.2},
    {"name": "far_clip", "p": 0.1, "max_depth": [5.0, 20.0]},
]

#: Local crops: the same families, lighter (the crop is small and already a strong view change).
DEFAULT_LOCAL_AUGMENT: list[dict[str, Any]] = [
    {"name": "axial_noise", "p": 0.5, "scale": [0.5, 1.5]},
    {"name": "gaussian_noise", "p": 0.3, "sigma": [0.0, 0.01]},
    {"name": "edge_dropout", "p": 0.3, "threshold": 0.05},
    {"name": "pixel_dropout", "p": 0.3, "rate": [0.0, 0.01]},
    {"name": "random_holes", "p": 0.2},
]
