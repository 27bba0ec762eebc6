"""Batch multi-crop samples for DINOv2-style training, with iBOT masks (DINOv2 collate semantics).

Crops are stacked crop-major: all images' global crop 0, then all images' global crop 1, ... (and likewise for
local crops), which is the order the DINO loss pairs teacher and student views in.

Of the ``n_global·B`` global crops, ``int(n_global·B·mask_probability)`` get a mask. The i-th of those ``n`` masks
targets ``int(N·u)`` patches, ``u ~ U(r_i, r_{i+1})`` with ``r = linspace(mask_ratio[0], mask_ratio[1], n + 1)``
(ratios stratified over the range), the remaining crops get empty masks, and the list of masks is shuffled.
``upperbound`` is ``Σ int(N·r_{i+1})``, the most patches that can be masked.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from .masking import MaskingGenerator


def _stack_crop_major(samples: Sequence[dict[str, Any]], kind: str, n: int) -> list[torch.Tensor]:
    out = []
    for c in range(n):
        for s in samples:
            out.append(s["crops"][kind][c])
    return out


def collate_crops(
    samples: Sequence[dict[str, Any]],
    *,
    mask_generator: MaskingGenerator,
    mask_probability: float = 0.5,
    mask_ratio: tuple[float, float] = (0.1, 0.5),
    patch_size: int = 14,
    rng: np.random.Generator,
    local_size: int = 98,
) -> dict[str, Any]:
    """Collate ``[{"crops": {"global": [...], "local": [...]}, "label": int, "source": str, "key": str}, ...]``.

    Returns ``global_crops`` (n_global·B, 3, G, G), ``local_crops`` (n_local·B, 3, L, L) (``(0, 3, local_size,
    local_size)`` when there are no local crops), ``masks`` bool (n_global·B, (G/patch)²), ``mask_indices`` int64 flat
    indices into ``masks.flatten()``, ``masks_weight`` float32 ``1/n_masked`` of each masked patch's image,
    ``n_masked_patches``, ``upperbound``, ``labels`` int64 (B,), ``sources``, ``keys``, ``n_global``, ``n_local``.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"collate_crops needs an np.random.Generator, got {type(rng).__name__}")
    if not samples:
        raise ValueError("collate_crops: empty batch")
    if not 0.0 <= mask_probability <= 1.0:
        raise ValueError(f"collate_crops: mask_probability must be in [0, 1], got {mask_probability}")
    lo, hi = (float(v) for v in mask_ratio)
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError(f"collate_crops: mask_ratio must satisfy 0 <= low <= high <= 1, got {mask_ratio}")
    n_global = len(samples[0]["crops"]["global"])
    n_local = len(samples[0]["crops"]["local"])
    for i, s in enumerate(samples):
        if len(s["crops"]["global"]) != n_global or len(s["crops"]["local"]) != n_local:
            raise ValueError(f"collate_crops: sample {i} ({s.get('key')!r}) has "
                             f"{len(s['crops']['global'])}+{len(s['crops']['local'])} crops, sample 0 has "
                             f"{n_global}+{n_local}")
    if n_global < 1:
        raise ValueError("collate_crops: samples need at least one global crop")
    b = len(samples)

    global_crops = torch.stack(_stack_crop_major(samples, "global", n_global)).to(torch.float32)
    if n_local:
        local_crops = torch.stack(_stack_crop_major(samples, "local", n_local)).to(torch.float32)
    else:
        local_crops = torch.zeros((0, 3, local_size, local_size), dtype=torch.float32)

    g = global_crops.shape[-1]
    if global_crops.shape[-2] != g or g % patch_size:
        raise ValueError(f"collate_crops: global crops must be square and a multiple of patch_size={patch_size}, "
                         f"got {tuple(global_crops.shape[-2:])}")
    grid = g // patch_size
    if mask_generator.get_shape() != (grid, grid):
        raise ValueError(f"collate_crops: mask generator grid {mask_generator.get_shape()} does not match "
                         f"{grid}x{grid} patches of {g}px crops at patch_size={patch_size}")
    n_patches = grid * grid

    n_crops = n_global * b
    n_masked = int(n_crops * mask_probability)
    ratios = np.linspace(lo, hi, n_masked + 1)
    masks: list[np.ndarray] = []
    upperbound = 0
    for i in range(n_masked):
        target = int(n_patches * rng.uniform(ratios[i], ratios[i + 1]))
        masks.append(mask_generator(target, rng).reshape(-1))
        upperbound += int(n_patches * ratios[i + 1])
    masks.extend(np.zeros(n_patches, dtype=bool) for _ in range(n_crops - n_masked))
    order = rng.permutation(n_crops)
    mask_arr = np.stack([masks[j] for j in order])

    collated = torch.from_numpy(mask_arr)
    mask_indices = collated.flatten().nonzero().flatten().to(torch.int64)
    per_image = collated.sum(dim=-1, keepdim=True).clamp(min=1).to(torch.float32)
    masks_weight = (1.0 / per_image).expand_as(collated)[collated].contiguous()

    labels = torch.tensor([int(s.get("label", -1)) for s in samples], dtype=torch.int64)
    return {
        "global_crops": global_crops,
        "local_crops": local_crops,
        "masks": collated,
        "mask_indices": mask_indices,
        "masks_weight": masks_weight,
        "n_masked_patches": int(mask_indices.numel()),
        "upperbound": int(upperbound),
        "labels": labels,
        "sources": [str(s.get("source", "")) for s in samples],
        "keys": [str(s.get("key", "")) for s in samples],
        "n_global": n_global,
        "n_local": n_local,
    }


class CropCollator:
    """Picklable ``collate_fn`` for a DataLoader: :func:`collate_crops` with fixed settings and its own generator.

    Each loader worker gets a copy; pass a distinct ``seed`` per worker/rank (e.g. via ``worker_init_fn``) if the
    masks must differ between workers.
    """

    def __init__(self, mask_generator: MaskingGenerator | None = None, *, mask_probability: float = 0.5,
                 mask_ratio: tuple[float, float] = (0.1, 0.5), patch_size: int = 14, global_size: int = 224,
                 local_size: int = 98, seed: int = 0) -> None:
        grid = global_size // patch_size
        self.mask_generator = mask_generator or MaskingGenerator((grid, grid), max_num_patches=int(0.5 * grid * grid))
        self.mask_probability, self.mask_ratio = mask_probability, tuple(mask_ratio)
        self.patch_size, self.local_size = patch_size, local_size
        self.rng = np.random.default_rng(seed)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
        return collate_crops(samples, mask_generator=self.mask_generator, mask_probability=self.mask_probability,
                             mask_ratio=self.mask_ratio, patch_size=self.patch_size, rng=self.rng,
                             local_size=self.local_size)
