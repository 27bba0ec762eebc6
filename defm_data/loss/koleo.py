"""KoLeo regulariser (Sablayrolles et al. 2019, used by DINOv2): spread the batch's embeddings uniformly.

``KoLeo(x) = -(1/n) Σ_i log(min_{j≠i} ‖x̂_i − x̂_j‖ + ε)`` with ``x̂`` the L2-normalised rows, computed in fp32
with autocast off. DINOv2 applies it per rank (no all-gather) to the student's backbone cls token, per global crop.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def koleo_loss(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    if x.ndim != 2:
        raise ValueError(f"KoLeo expects (n, d) embeddings, got shape {tuple(x.shape)}")
    with torch.autocast(device_type=x.device.type, enabled=False):
        x = F.normalize(x.float(), p=2, dim=-1, eps=eps)
        n = x.shape[0]
        if n < 2:
            return x.sum() * 0.0  # no neighbour; keep the graph so DDP sees the parameters used
        with torch.no_grad():
            # nearest neighbour from exact differences: dot products (DINOv2's shortcut) cannot rank neighbours
            # once the embeddings are nearly collapsed (all dots round to 1 in fp32, e.g. at initialisation)
            d2 = torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist")
            d2.fill_diagonal_(float("inf"))  # never pick yourself
            nn_idx = d2.argmin(dim=1)
        # clamped before the sqrt so a duplicate (distance 0) gives a finite gradient, not 0/0
        dist = (x - x[nn_idx]).pow(2).sum(dim=-1).clamp_min(eps * eps).sqrt()
        return -torch.log(dist + eps).mean()


class KoLeoLoss(nn.Module):
    def __init__(self, eps: float = 1e-8):
        super().__init__()
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return koleo_loss(x, self.eps)
