"""The RGB-style baseline input (:func:`defm_data.eval.compare_presets` runs the probes once per input preset).

The DeFM paper feeds RGB-pretrained baselines (DINOv2, DINOv3, ...) a depth image that is min-max normalised,
stacked into three identical channels and normalised with the ImageNet mean/std. :class:`RgbMinMaxTransform`
is that input (preset name ``"rgb_minmax"``, usable wherever an evaluation takes a ``preset``), so a user can
run the probes on ``rgb_minmax`` next to ``defm`` / ``paper`` and see what the three-channel log1p transform buys.

Definition (per image): with ``V`` the valid pixels (finite and > 0),
``x = (D - min_V D) / (max_V D - min_V D)`` on ``V``; a flat image (max == min, or one valid pixel) gives 0;
holes are set to 0 (the usual black of an RGB image) *before* the ImageNet normalisation
``(x - mean_c) / std_c``. The paper does not say how it treats holes; min-max over valid pixels only keeps a hole
from pinning the minimum to 0 (same reasoning as the ``paper`` preset of :mod:`defm_data.data.transforms`).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..data.transforms import apply_mean_std

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
RGB_PRESET = "rgb_minmax"


def rgb_minmax(depth: np.ndarray | torch.Tensor, *, normalize: bool = True) -> np.ndarray | torch.Tensor:
    """Depth (H,W) / (B,H,W) / (B,1,H,W) in metres → (3,H,W) / (B,3,H,W) float32, see the module docstring."""
    is_numpy = isinstance(depth, np.ndarray)
    if is_numpy:
        if depth.dtype.kind != "f":
            raise TypeError(f"rgb_minmax: depth must be float metres, got dtype {depth.dtype}")
        t = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))
    elif isinstance(depth, torch.Tensor):
        if not depth.is_floating_point():
            raise TypeError(f"rgb_minmax: depth must be float metres, got dtype {depth.dtype}")
        t = depth.detach().to(torch.float32)
    else:
        raise TypeError(f"rgb_minmax: expected a numpy array or torch tensor, got {type(depth).__name__}")
    single = t.ndim == 2
    if t.ndim == 4 and t.shape[1] == 1:
        t = t[:, 0]
    elif single:
        t = t.unsqueeze(0)
    elif t.ndim != 3:
        raise ValueError(f"rgb_minmax: depth must be (H,W), (B,H,W) or (B,1,H,W), got shape {tuple(depth.shape)}")
    n = t.shape[0]
    valid = torch.isfinite(t) & (t > 0)
    d = torch.where(valid, t, torch.zeros_like(t))
    inf = torch.tensor(float("inf"), dtype=t.dtype, device=t.device)
    flat, vflat = d.reshape(n, -1), valid.reshape(n, -1)
    lo = torch.where(vflat, flat, inf).amin(dim=1).view(n, 1, 1)
    hi = torch.where(vflat, flat, -inf).amax(dim=1).view(n, 1, 1)
    ok = torch.isfinite(lo) & (hi > lo)
    span = torch.where(ok, hi - lo, torch.ones_like(hi))
    base = torch.where(ok, lo, torch.zeros_like(lo))
    x = torch.where(ok & valid, (d - base) / span, torch.zeros_like(d))
    x = x.unsqueeze(1).expand(n, 3, *x.shape[-2:]).contiguous()
    if normalize:
        x = apply_mean_std(x, (IMAGENET_MEAN, IMAGENET_STD))
    x = x[0] if single else x
    return x.numpy() if is_numpy else x


class RgbMinMaxTransform:
    """Picklable callable for the ``rgb_minmax`` preset (same calling convention as ``Log1p3Transform``)."""

    preset = RGB_PRESET

    def __init__(self, *, normalize: bool = True) -> None:
        self.normalize = bool(normalize)

    def __call__(self, depth: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        return rgb_minmax(depth, normalize=self.normalize)

    def channels(self, depth: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """The three channels before the ImageNet normalisation."""
        return rgb_minmax(depth, normalize=False)

    def normalize_channels(self, x: torch.Tensor) -> torch.Tensor:
        return apply_mean_std(x, (IMAGENET_MEAN, IMAGENET_STD)) if self.normalize else x

    def to_json(self) -> dict[str, Any]:
        return {"preset": RGB_PRESET, "normalize": self.normalize,
                "mean": list(IMAGENET_MEAN) if self.normalize else None,
                "std": list(IMAGENET_STD) if self.normalize else None}

    def __repr__(self) -> str:
        return f"RgbMinMaxTransform({self.to_json()})"
