"""DINO-style multi-crop for metric depth: random resized crops on metres, depth augmentations, then log1p3.

Per crop, in this order (all randomness from the one ``np.random.Generator`` passed in, so a sample's crops are
reproducible from its seed):

1. random resized crop parameters (area fraction from ``*_scale``, log-uniform aspect from ``ratio``; 10 tries,
   then a centre crop with the aspect clamped into ``ratio``, as in the usual RandomResizedCrop);
2. resize of the crop **in metres** to the output size, with
   * ``"nearest"``: centre-aligned nearest neighbour (every output value is an input value), or
   * ``"hole_aware"``: area (down-scaling) / bilinear (up-scaling) average over *valid* source pixels only
     (normalised convolution: ``resize(D·valid) / resize(valid)``). An output pixel is a hole exactly when its
     nearest source pixel is a hole, so both modes give the same hole mask and holes are never blended in;
3. horizontal flip with ``hflip_p``;
4. depth augmentations of the crop type (global crop *i* may have its own list, as DINOv2 does);
5. the transform (default: :class:`~defm_data.data.transforms.Log1p3Transform` ``defm``) per crop, so its min-max
   channel is per crop.

The input is float metres (H, W) with 0 = hole; NaN, ±inf and negative values are treated as holes.

**Range images** (a LiDAR's 360° scan, 64 × 1024 to 128 × 2048; FORMAT.md "Projection models") are cropped as
*azimuth windows* instead: the crop's area fraction is taken of an H × H window (the frame's full height, not its
whole area), its aspect from ``ratio`` as usual, its left edge at any column, and a crop that runs past the last
column continues at the first (azimuth is periodic). A global crop is then 0.57–1 × the scan's height tall, a
local one 0.22–0.57 ×, and pixels keep the shape they have in the scan. The whole scan squashed into a square
would shrink azimuth 16–32× against elevation; crops of the usual kind can never reach their area fraction of so
wide a frame and would all fall back to the same centred crop. Which frames: ``spherical=True`` (the trainer
passes the record's projection), or, when not said, frames at least :data:`~.transforms.PANORAMA_ASPECT` times
wider than tall, which no camera makes.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from .augmentations import DepthAugment
from .resample import RESAMPLE, resize_depth, resize_hole_aware, resize_nearest  # noqa: F401 (public names)
from .transforms import Log1p3Transform, is_panorama


def random_resized_crop_params(
    h: int, w: int, scale: tuple[float, float], ratio: tuple[float, float], rng: np.random.Generator
) -> tuple[int, int, int, int]:
    """(top, left, height, width) of a crop covering a ``scale`` fraction of the area at aspect (w/h) in ``ratio``."""
    area = h * w
    log_r = (math.log(ratio[0]), math.log(ratio[1]))
    for _ in range(10):
        target = area * rng.uniform(scale[0], scale[1])
        aspect = math.exp(rng.uniform(log_r[0], log_r[1]))
        cw = int(round(math.sqrt(target * aspect)))
        ch = int(round(math.sqrt(target / aspect)))
        if 0 < cw <= w and 0 < ch <= h:
            top = int(rng.integers(0, h - ch + 1))
            left = int(rng.integers(0, w - cw + 1))
            return top, left, ch, cw
    # Fallback: the largest centred crop whose aspect lies in the allowed range.
    in_ratio = w / h
    if in_ratio < ratio[0]:
        cw, ch = w, int(round(w / ratio[0]))
    elif in_ratio > ratio[1]:
        ch, cw = h, int(round(h * ratio[1]))
    else:
        cw, ch = w, h
    ch, cw = max(1, min(ch, h)), max(1, min(cw, w))
    return (h - ch) // 2, (w - cw) // 2, ch, cw


def window_crop_params(
    h: int, w: int, scale: tuple[float, float], ratio: tuple[float, float], rng: np.random.Generator
) -> tuple[int, int, int, int]:
    """(top, left, height, width) of an azimuth window of a 360° frame: ``scale`` is a fraction of an h × h window,
    ``left`` any column (the crop may wrap past the last one); see the module docstring."""
    log_r = (math.log(ratio[0]), math.log(ratio[1]))
    for _ in range(10):
        target = h * h * rng.uniform(scale[0], scale[1])
        aspect = math.exp(rng.uniform(log_r[0], log_r[1]))
        cw = int(round(math.sqrt(target * aspect)))
        ch = int(round(math.sqrt(target / aspect)))
        if 0 < cw <= w and 0 < ch <= h:
            return int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w)), ch, cw
    return 0, int(rng.integers(0, w)), h, min(h, w)


def _window(depth: np.ndarray, top: int, left: int, ch: int, cw: int) -> np.ndarray:
    """Rows ``top:top+ch`` and the ``cw`` columns from ``left``, continuing at column 0 past the last."""
    w = depth.shape[1]
    rows = depth[top:top + ch]
    if left + cw <= w:
        return rows[:, left:left + cw]
    return np.concatenate([rows[:, left:], rows[:, :left + cw - w]], axis=1)


def _resize(crop: np.ndarray, size: int, mode: str) -> np.ndarray:
    return resize_depth(crop, size, size, mode)


def _pair(v: Sequence[float], name: str, low: float, high: float) -> tuple[float, float]:
    a, b = (float(x) for x in v)
    if not (low < a <= b <= high):
        raise ValueError(f"DepthMultiCrop.{name}: need {low} < low <= high <= {high}, got ({a}, {b})")
    return a, b


def _augment(cfg: Any) -> DepthAugment:
    return cfg if isinstance(cfg, DepthAugment) else DepthAugment.from_dict(cfg)


class DepthMultiCrop:
    """``__call__(depth, rng) -> {"global": [Tensor(3,G,G)] * n_global, "local": [Tensor(3,L,L)] * n_local}``.

    ``global_augment`` is one augmentation config for every global crop, or a list with one config per global crop
    (a list of per-crop configs is recognised when its length is ``n_global`` and every item is itself a list,
    mapping or DepthAugment). ``local_augment`` is one config. ``transform`` is any callable mapping numpy (N,H,W)
    metres to (N,3,H,W) (a :class:`Log1p3Transform` by default, ``defm`` preset).
    """

    def __init__(
        self,
        global_size: int = 224,
        local_size: int = 98,
        n_global: int = 2,
        n_local: int = 8,
        global_scale: Sequence[float] = (0.32, 1.0),
        local_scale: Sequence[float] = (0.05, 0.32),
        ratio: Sequence[float] = (3 / 4, 4 / 3),
        hflip_p: float = 0.5,
        resample: str = "nearest",
        global_augment: Any = None,
        local_augment: Any = None,
        transform: Callable[[np.ndarray], Any] | None = None,
    ) -> None:
        if int(global_size) < 1 or int(local_size) < 1:
            raise ValueError(f"DepthMultiCrop: sizes must be >= 1, got {global_size}, {local_size}")
        if int(n_global) < 1 or int(n_local) < 0:
            raise ValueError(f"DepthMultiCrop: need n_global >= 1 and n_local >= 0, got {n_global}, {n_local}")
        if resample not in RESAMPLE:
            raise ValueError(f"DepthMultiCrop.resample must be one of {RESAMPLE}, got {resample!r}")
        if not 0.0 <= float(hflip_p) <= 1.0:
            raise ValueError(f"DepthMultiCrop.hflip_p must be in [0, 1], got {hflip_p}")
        self.global_size, self.local_size = int(global_size), int(local_size)
        self.n_global, self.n_local = int(n_global), int(n_local)
        self.global_scale = _pair(global_scale, "global_scale", 0.0, 1.0)
        self.local_scale = _pair(local_scale, "local_scale", 0.0, 1.0)
        self.ratio = _pair(ratio, "ratio", 0.0, math.inf)
        self.hflip_p, self.resample = float(hflip_p), resample
        per_crop = (
            isinstance(global_augment, (list, tuple))
            and len(global_augment) == self.n_global
            and all(isinstance(c, (list, tuple, Mapping, DepthAugment)) or c is None for c in global_augment)
            and not all(isinstance(c, Mapping) and "name" in c for c in global_augment)
        )
        if per_crop:
            self.global_augment = [_augment(c) for c in global_augment]
        else:
            aug = _augment(global_augment)
            self.global_augment = [aug] * self.n_global
        self.local_augment = _augment(local_augment)
        self.transform = transform if transform is not None else Log1p3Transform("defm")

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any]) -> "DepthMultiCrop":
        """Build from a YAML mapping with the constructor's keys; ``transform`` may be a Log1p3Transform config."""
        cfg = dict(cfg)
        known = {"global_size", "local_size", "n_global", "n_local", "global_scale", "local_scale", "ratio",
                 "hflip_p", "resample", "global_augment", "local_augment", "transform"}
        unknown = set(cfg) - known
        if unknown:
            raise ValueError(f"DepthMultiCrop config: unknown keys {sorted(unknown)}; known: {sorted(known)}")
        t = cfg.get("transform")
        if isinstance(t, Mapping):
            cfg["transform"] = Log1p3Transform.from_dict(t)
        return cls(**cfg)

    def _crops(self, depth: np.ndarray, n: int, size: int, scale: tuple[float, float],
               augs: Sequence[DepthAugment], rng: np.random.Generator, spherical: bool = False) -> np.ndarray:
        h, w = depth.shape
        out = np.empty((n, size, size), np.float32)
        for i in range(n):
            if spherical:
                top, left, ch, cw = window_crop_params(h, w, scale, self.ratio, rng)
                crop = _resize(np.ascontiguousarray(_window(depth, top, left, ch, cw)), size, self.resample)
            else:
                top, left, ch, cw = random_resized_crop_params(h, w, scale, self.ratio, rng)
                crop = _resize(depth[top:top + ch, left:left + cw], size, self.resample)
            if rng.random() < self.hflip_p:
                crop = crop[:, ::-1]
            out[i] = augs[i](np.ascontiguousarray(crop), rng)
        return out

    def _finish(self, crops: np.ndarray) -> list[torch.Tensor]:
        if crops.shape[0] == 0:
            return []
        x = self.transform(crops)
        x = torch.from_numpy(x) if isinstance(x, np.ndarray) else x
        return list(x.to(torch.float32).unbind(0))

    def __call__(self, depth: np.ndarray, rng: np.random.Generator, *,
                 spherical: bool | None = None) -> dict[str, list[torch.Tensor]]:
        """The crops of one frame; ``spherical``: whether it is a 360° range image (cropped as azimuth windows),
        None to decide by its shape (:func:`~.transforms.is_panorama`)."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"DepthMultiCrop needs an np.random.Generator, got {type(rng).__name__}")
        d = np.asarray(depth)
        if d.ndim != 2 or d.dtype.kind != "f":
            raise ValueError(f"DepthMultiCrop: depth must be float metres (H, W), got {d.dtype} {d.shape}")
        d = d.astype(np.float32, copy=True)
        with np.errstate(invalid="ignore"):
            d[~(np.isfinite(d) & (d > 0))] = 0.0
        wrap = is_panorama(d.shape) if spherical is None else bool(spherical)
        g = self._crops(d, self.n_global, self.global_size, self.global_scale, self.global_augment, rng, wrap)
        loc = self._crops(d, self.n_local, self.local_size, self.local_scale, [self.local_augment] * self.n_local,
                          rng, wrap)
        return {"global": self._finish(g), "local": self._finish(loc)}

    def to_json(self) -> dict[str, Any]:
        t = self.transform.to_json() if hasattr(self.transform, "to_json") else repr(self.transform)
        return {
            "global_size": self.global_size, "local_size": self.local_size,
            "n_global": self.n_global, "n_local": self.n_local,
            "global_scale": list(self.global_scale), "local_scale": list(self.local_scale),
            "ratio": list(self.ratio), "hflip_p": self.hflip_p, "resample": self.resample,
            "global_augment": [a.to_json() for a in self.global_augment],
            "local_augment": self.local_augment.to_json(), "transform": t,
        }
