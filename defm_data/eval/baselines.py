"""The RGB-style baseline input, and the same probes run once per input preset.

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

from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
RGB_PRESET = "rgb_minmax"

if TYPE_CHECKING:  # features imports this module at run time
    from .features import SetPaths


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
        mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        x = x.sub(mean).div_(std)
    x = x[0] if single else x
    return x.numpy() if is_numpy else x


class RgbMinMaxTransform:
    """Picklable callable for the ``rgb_minmax`` preset (same calling convention as ``Log1p3Transform``)."""

    preset = RGB_PRESET

    def __init__(self, *, normalize: bool = True) -> None:
        self.normalize = bool(normalize)

    def __call__(self, depth: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        return rgb_minmax(depth, normalize=self.normalize)

    def to_json(self) -> dict[str, Any]:
        return {"preset": RGB_PRESET, "normalize": self.normalize,
                "mean": list(IMAGENET_MEAN) if self.normalize else None,
                "std": list(IMAGENET_STD) if self.normalize else None}

    def __repr__(self) -> str:
        return f"RgbMinMaxTransform({self.to_json()})"


def compare_presets(model: Any, train_set: SetPaths, val_set: SetPaths, *,
                    presets: Sequence[str] = ("defm", RGB_PRESET), probes: Sequence[str] = ("knn", "linear"),
                    name: str = "model", **kwargs: Any) -> list[dict[str, Any]]:
    """One row per preset: :func:`defm_data.eval.evaluate_encoder` with that input preset, everything else equal.

    ``kwargs`` go to :func:`~defm_data.eval.evaluate_encoder` (size, k, T, cache_dir, seg_train/seg_val, ...).
    """
    from . import evaluate_encoder  # the package front door imports this module: import late, no cycle

    if not presets:
        raise ValueError("compare_presets: give at least one preset")
    return [evaluate_encoder(model, train_set, val_set, preset=p, probes=probes, name=f"{name} [{p}]", **kwargs)
            for p in presets]
