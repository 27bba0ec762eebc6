"""Block-wise patch masking for the iBOT loss, with DINOv2's semantics (reimplemented from its description).

A mask is built by placing random axis-aligned rectangles of patches until the requested number of patches is
masked: each rectangle has a uniformly drawn area in ``[min_num_patches, remaining budget]`` (budget capped by
``max_num_patches``) and a log-uniform aspect ratio in ``[min_aspect, max_aspect]``; a placement is accepted only if
it masks at least one new patch and no more new patches than the remaining budget, with up to 10 tries per
rectangle. When a rectangle cannot be placed in 10 tries the mask is returned as it is, so the count can fall
short of the target but never exceeds it.
"""
from __future__ import annotations

import math

import numpy as np


class MaskingGenerator:
    def __init__(
        self,
        input_size: int | tuple[int, int] = (16, 16),
        num_masking_patches: int | None = None,
        min_num_patches: int = 4,
        max_num_patches: int | None = None,
        min_aspect: float = 0.3,
        max_aspect: float | None = None,
    ) -> None:
        if isinstance(input_size, int):
            input_size = (input_size, input_size)
        self.height, self.width = (int(v) for v in input_size)
        if self.height < 1 or self.width < 1:
            raise ValueError(f"MaskingGenerator: input_size must be positive, got {input_size}")
        self.num_patches = self.height * self.width
        self.num_masking_patches = num_masking_patches  # default target when called without one
        self.min_num_patches = int(min_num_patches)
        self.max_num_patches = int(0.5 * self.num_patches) if max_num_patches is None else int(max_num_patches)
        if self.min_num_patches < 1 or self.max_num_patches < 1:
            raise ValueError("MaskingGenerator: min_num_patches and max_num_patches must be >= 1")
        max_aspect = 1.0 / min_aspect if max_aspect is None else max_aspect
        if not 0 < min_aspect <= max_aspect:
            raise ValueError(f"MaskingGenerator: need 0 < min_aspect <= max_aspect, got {min_aspect}, {max_aspect}")
        self.log_aspect = (math.log(min_aspect), math.log(max_aspect))

    def __repr__(self) -> str:
        return (f"MaskingGenerator({self.height}x{self.width}, min={self.min_num_patches}, "
                f"max={self.max_num_patches}, aspect=({math.exp(self.log_aspect[0]):.3f}, "
                f"{math.exp(self.log_aspect[1]):.3f}))")

    def get_shape(self) -> tuple[int, int]:
        return self.height, self.width

    def _place_block(self, mask: np.ndarray, budget: int, rng: np.random.Generator) -> int:
        """Try to add one rectangle masking 1..budget new patches; returns how many it added."""
        for _ in range(10):
            # budget may be below min_num_patches near the target; like random.uniform(a, b) with b < a,
            # the draw then lies in [budget, min_num_patches] (numpy's uniform refuses high < low).
            area = self.min_num_patches + (budget - self.min_num_patches) * rng.random()
            aspect = math.exp(rng.uniform(*self.log_aspect))
            h = int(round(math.sqrt(area * aspect)))
            w = int(round(math.sqrt(area / aspect)))
            if 0 < h < self.height and 0 < w < self.width:
                top = int(rng.integers(0, self.height - h + 1))
                left = int(rng.integers(0, self.width - w + 1))
                block = mask[top:top + h, left:left + w]
                new = h * w - int(block.sum())
                if 0 < new <= budget:
                    block[...] = True
                    return new
        return 0

    def __call__(self, num_masking_patches: int | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
        """Bool (H, W) mask with at most ``num_masking_patches`` patches set (default: the constructor's value)."""
        if rng is None or not isinstance(rng, np.random.Generator):
            raise TypeError("MaskingGenerator needs an explicit np.random.Generator (rng=...)")
        target = self.num_masking_patches if num_masking_patches is None else num_masking_patches
        target = int(target or 0)
        mask = np.zeros((self.height, self.width), dtype=bool)
        count = 0
        while count < target:
            budget = min(target - count, self.max_num_patches)
            added = self._place_block(mask, budget, rng)
            if added == 0:
                break
            count += added
        return mask
