"""Crop sizes of a distillation run (:func:`crop_plan`) and the per-step crop helpers.

The teacher and ViT students see global crops of the teacher's size ``T`` (``img_size`` of the teacher, 224 for
ViT-L/14: a 16×16 grid ``G``) and local crops of ``crops.local_size`` (98). CNN students see
``crops.cnn_global_size`` = ``16·G`` (256) so their F/16 map is G×G, and local crops of ``crops.cnn_local_size`` =
``local_size·16/patch`` rounded to the nearest multiple of 32 (the BiFPN needs /32 inputs; 98 → 112 → **128**,
since 112 = 3.5·32; halves round to even, i.e. up here). The loader delivers every crop once at the largest size
any consumer needs (``crops.loader_global_size`` / ``loader_local_size``, filled in before ``build_loader`` is
called) and each consumer gets a bilinear (antialiased when shrinking) resize of the normalised crop; the channel
math is per-pixel affine up to the min-max channel, so this is the release's order (channel math, then resize).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import torch
from torch import Tensor

from ...data.transforms import resize_channels
from ..config import ConfigError
from .teacher import FrozenTeacher

CNN_PATCH_STRIDE = 16  # the CNN map matched to the teacher's patch tokens is F/16
CNN_MULTIPLE = 32  # BiFPN input multiple (defm_data.models.bifpn.INPUT_MULTIPLE)


@dataclass(frozen=True)
class CropPlan:
    teacher_global: int
    teacher_grid: int
    vit_global: int
    vit_local: int
    cnn_global: int
    cnn_local: int
    loader_global: int
    loader_local: int

    def sizes(self, kind: str) -> tuple[int, int]:
        return (self.vit_global, self.vit_local) if kind == "vit" else (self.cnn_global, self.cnn_local)


def cnn_local_size(local_size: int, patch: int) -> int:
    """Local crop for CNN students: ``local·16/patch`` to the nearest multiple of 32 (ties to even), at least 32."""
    return max(CNN_MULTIPLE, int(round(local_size * CNN_PATCH_STRIDE / patch / CNN_MULTIPLE)) * CNN_MULTIPLE)


def crop_plan(cfg: Mapping[str, Any], teacher: FrozenTeacher, kinds: Sequence[str],
              vit_patches: Sequence[int] = ()) -> CropPlan:
    c = cfg["crops"]
    p = teacher.patch_size
    tg = int(c["global_size"]) or teacher.img_size
    if tg % p:
        raise ConfigError(f"crops.global_size={tg} is not a multiple of the teacher's patch size {p}")
    grid = tg // p
    loc = int(c["local_size"])
    for vp in vit_patches:
        if tg % vp or (c["n_local"] and loc % vp):
            raise ConfigError(f"ViT student patch {vp}: crops.global_size={tg} and crops.local_size={loc} must be "
                              "multiples of it")
    cg = int(c["cnn_global_size"]) or CNN_PATCH_STRIDE * grid
    cl = int(c["cnn_local_size"]) or cnn_local_size(loc, p)
    if "cnn" in kinds:
        for key, v in (("cnn_global_size", cg), ("cnn_local_size", cl)):
            if v % CNN_MULTIPLE:
                raise ConfigError(f"crops.{key}={v} is not a multiple of {CNN_MULTIPLE} (the BiFPN needs it); "
                                  f"teacher grid {grid}: set crops.{key} explicitly")
    gl = [tg] + ([cg] if "cnn" in kinds else [])
    ll = ([loc] if "vit" in kinds else []) + ([cl] if "cnn" in kinds else [])
    return CropPlan(tg, grid, tg, loc, cg, cl, max(gl), max(ll) if ll else loc)


def resize_crops(x: Tensor, size: int) -> Tensor:
    """Square (N, 3, s, s) crops to ``size``: bilinear, antialiased when shrinking; identity at the same size."""
    return resize_channels(x, size)


def sample_patches(n_images: int, n_patches: int, fraction: float, generator: torch.Generator) -> Tensor | None:
    """Sorted flat indices of ``max(1, round(fraction·P))`` random patches per image (None for fraction 1)."""
    if fraction >= 1.0:
        return None
    k = max(1, int(round(fraction * n_patches)))
    pick = torch.rand(n_images, n_patches, generator=generator).argsort(dim=1)[:, :k].sort(dim=1).values
    return (pick + torch.arange(n_images).unsqueeze(1) * n_patches).flatten()


def check_batch(g: Tensor, l: Tensor | None, plan: CropPlan, ng: int, nl: int) -> None:
    if tuple(g.shape[-2:]) != (plan.loader_global, plan.loader_global):
        raise ValueError(f"the loader's global crops are {tuple(g.shape[-2:])}, the crop plan needs "
                         f"{plan.loader_global}x{plan.loader_global} (crops.loader_global_size)")
    if g.shape[0] % ng:
        raise ValueError(f"batch: {g.shape[0]} global crops do not divide into {ng} per image")
    if nl:
        if l is None or tuple(l.shape[-2:]) != (plan.loader_local, plan.loader_local):
            raise ValueError(f"the loader's local crops are {None if l is None else tuple(l.shape[-2:])}, the crop "
                             f"plan needs {plan.loader_local}x{plan.loader_local} (crops.loader_local_size)")
        if l.shape[0] != nl * (g.shape[0] // ng):
            raise ValueError(f"batch: {l.shape[0]} local crops for {g.shape[0] // ng} images, expected {nl} each")
