"""DeFM's simple BiFPN over the F/8, F/16, F/32 backbone taps (reference §1 "BiFPN", §3).

Compared with EfficientDet's BiFPN (P3-P7, 3-input bottom-up nodes, separable conv + BN per node, eps 1e-4) this one
has 3 levels, one cell, 2-input nodes everywhere, fusion eps 1e-6 and one plain 3x3 conv (with bias) per output level:

    f[i]   = proj[i](c[i])                                  1x1 conv with bias to width W
    td[n-1] = f[n-1];  td[i] = fuse_td[i](f[i], nearest_up(td[i+1]))          top-down
    out[0] = td[0];    out[i] = fuse_bu[i-1](td[i], maxpool2(out[i-1]))       bottom-up
    P[i]   = convs[i](out[i])
    fuse(a, b) = (w0 a + w1 b) / (w0 + w1 + 1e-6),  w = relu(learned weights, initialised to 1)

Module names (``proj``, ``blocks.k.fuse_topdown``/``fuse_bottomup``/``convs``, parameter ``weights``) and the
indexing of the fusion nodes (top-down node of level i is ``fuse_topdown[i]``, bottom-up node of level i is
``fuse_bottomup[i-1]``) follow the released checkpoints, so their BiFPN weights load without renaming.

Level sizes must halve exactly (2x2 max pooling floors odd sizes), i.e. the network input must be a multiple of 32:
use :func:`pad_to_multiple`.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..data.transforms import pad_to_multiple as _pad_to_multiple

FUSION_EPS = 1e-6
#: the input side must be a multiple of this (the deepest tap's stride)
INPUT_MULTIPLE = 32


def pad_to_multiple(x: Tensor, multiple: int = INPUT_MULTIPLE, value: float = 0.0) -> Tensor:
    """Pad a (..., H, W) tensor on the right and bottom with ``value`` (zeros, as the release does after input
    normalisation) so that H and W become multiples of ``multiple`` (32: the BiFPN's input multiple)."""
    return _pad_to_multiple(x, multiple, value)


class WeightedFusion(nn.Module):
    """Fast normalised fusion of equally shaped maps: sum_i relu(w_i) x_i / (sum_j relu(w_j) + eps)."""

    def __init__(self, n_inputs: int, eps: float = FUSION_EPS):
        super().__init__()
        self.eps = eps
        self.weights = nn.Parameter(torch.ones(n_inputs))

    def forward(self, inputs: Sequence[Tensor]) -> Tensor:
        if len(inputs) != self.weights.numel():
            raise ValueError(
                f"defm_data/models/bifpn.py: fusion node expects {self.weights.numel()} inputs, got {len(inputs)}"
            )
        w = F.relu(self.weights)
        w = w / (w.sum() + self.eps)
        out = w[0] * inputs[0]
        for i in range(1, len(inputs)):
            out = out + w[i] * inputs[i]
        return out


class BiFPNLayer(nn.Module):
    """One top-down + bottom-up cell over ``n_levels`` maps of width ``width`` (finest first)."""

    def __init__(self, width: int, n_levels: int):
        super().__init__()
        if n_levels < 2:
            raise ValueError(f"defm_data/models/bifpn.py: a BiFPN needs at least 2 levels, got {n_levels}")
        self.n_levels = n_levels
        self.fuse_topdown = nn.ModuleList(WeightedFusion(2) for _ in range(n_levels - 1))
        self.fuse_bottomup = nn.ModuleList(WeightedFusion(2) for _ in range(n_levels - 1))
        self.convs = nn.ModuleList(nn.Conv2d(width, width, 3, padding=1, bias=True) for _ in range(n_levels))

    def forward(self, feats: Sequence[Tensor]) -> list[Tensor]:
        n = self.n_levels
        td: list[Tensor] = [feats[-1]] * n
        for i in range(n - 2, -1, -1):
            up = F.interpolate(td[i + 1], size=feats[i].shape[-2:], mode="nearest")
            td[i] = self.fuse_topdown[i]([feats[i], up])
        out: list[Tensor] = [td[0]] * n
        for i in range(1, n):
            down = F.max_pool2d(out[i - 1], kernel_size=2, stride=2)
            out[i] = self.fuse_bottomup[i - 1]([td[i], down])
        return [conv(f) for conv, f in zip(self.convs, out)]


class BiFPN(nn.Module):
    """1x1 projections of the taps to ``width``, then ``n_blocks`` BiFPN cells (DeFM uses 1)."""

    def __init__(self, in_channels: Sequence[int], width: int, n_blocks: int = 1):
        super().__init__()
        self.in_channels = tuple(int(c) for c in in_channels)
        self.width = int(width)
        self.proj = nn.ModuleList(nn.Conv2d(c, width, 1, bias=True) for c in self.in_channels)
        self.blocks = nn.ModuleList(BiFPNLayer(width, len(self.in_channels)) for _ in range(n_blocks))

    def _check(self, feats: Sequence[Tensor]) -> None:
        if len(feats) != len(self.proj):
            raise ValueError(f"defm_data/models/bifpn.py: expected {len(self.proj)} feature maps, got {len(feats)}")
        for i, (f, c) in enumerate(zip(feats, self.in_channels)):
            if f.ndim != 4 or f.shape[1] != c:
                raise ValueError(f"defm_data/models/bifpn.py: level {i} must be (B, {c}, H, W), got {tuple(f.shape)}")
        for i in range(1, len(feats)):
            (h0, w0), (h1, w1) = feats[i - 1].shape[-2:], feats[i].shape[-2:]
            if (h0 // 2, w0 // 2) != (h1, w1):
                raise ValueError(
                    f"defm_data/models/bifpn.py: level {i} is {h1}x{w1} but level {i - 1} is {h0}x{w0}; each level "
                    f"must be exactly half the previous one - pad the input to a multiple of {INPUT_MULTIPLE} "
                    "(pad_to_multiple)"
                )

    def forward(self, feats: Sequence[Tensor]) -> list[Tensor]:
        """``feats`` finest first (F/8, F/16, F/32); returns the fused maps in the same order, each ``width`` wide."""
        self._check(feats)
        out = [proj(f) for proj, f in zip(self.proj, feats)]
        for block in self.blocks:
            out = block(out)
        return out
