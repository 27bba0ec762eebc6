"""The DINO cls-token loss and the softmax-with-momentum-centre teacher option.

``CE(s, t) = -Σ_k t_k · log softmax(s / τ_s)_k`` averaged over the batch, summed over (student crop, teacher
crop) pairs. The caller chooses the pairs and the normalisation (see :mod:`defm_data.train.meta_arch`).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .sinkhorn import all_reduce_, dist_world_size, sinkhorn_knopp


def soft_cross_entropy(student_logits: torch.Tensor, teacher_probs: torch.Tensor, student_temp: float) -> torch.Tensor:
    """Per-row ``-Σ_k t_k log softmax(s/τ)_k`` in fp32."""
    lsm = F.log_softmax(student_logits.float() / student_temp, dim=-1)
    return -(teacher_probs.float() * lsm).sum(dim=-1)


class TeacherCentering(nn.Module):
    """Turns teacher logits into targets: Sinkhorn-Knopp, or softmax after subtracting a momentum centre.

    The centre is a buffer (so it is checkpointed); it is updated with the all-reduced batch mean *after* the
    current targets are computed, i.e. targets at step t use the centre of steps < t (as in DINO / DINOv2).
    """

    def __init__(self, out_dim: int, mode: str = "sinkhorn_knopp", center_momentum: float = 0.9,
                 sinkhorn_iterations: int = 3):
        super().__init__()
        if mode not in ("sinkhorn_knopp", "centering"):
            raise ValueError(f"unknown teacher centering {mode!r}; expected 'sinkhorn_knopp' or 'centering'")
        self.mode = mode
        self.center_momentum = center_momentum
        self.sinkhorn_iterations = sinkhorn_iterations
        self.register_buffer("center", torch.zeros(1, out_dim))

    @torch.no_grad()
    def forward(self, teacher_logits: torch.Tensor, teacher_temp: float,
                n_samples: int | torch.Tensor | None = None) -> torch.Tensor:
        """(B, K) logits → (B, K) target distributions. ``n_samples``: global row count (default B × world)."""
        if self.mode == "sinkhorn_knopp":
            return sinkhorn_knopp(teacher_logits, teacher_temp, self.sinkhorn_iterations, n_samples=n_samples)
        t = teacher_logits.float()
        probs = F.softmax((t - self.center) / teacher_temp, dim=-1)
        self.update_center(t, n_samples)
        return probs

    @torch.no_grad()
    def update_center(self, t: torch.Tensor, n_samples: int | torch.Tensor | None = None) -> None:
        total = all_reduce_(t.sum(dim=0, keepdim=True))
        n = float(t.shape[0] * dist_world_size()) if n_samples is None else float(n_samples)
        if n > 0:
            self.center.mul_(self.center_momentum).add_(total / n, alpha=1.0 - self.center_momentum)


class DINOLoss(nn.Module):
    def __init__(self, student_temp: float = 0.1):
        super().__init__()
        self.student_temp = student_temp

    def forward(self, student_crops: Sequence[torch.Tensor], teacher_crops: Sequence[torch.Tensor],
                skip_same_crop: bool = False) -> torch.Tensor:
        """Σ over (i, j) pairs of mean-over-batch CE(student crop i, teacher crop j).

        ``skip_same_crop`` drops i == j (the global-crop loss: a view is never its own target).
        """
        total = student_crops[0].new_zeros((), dtype=torch.float32)
        for i, s in enumerate(student_crops):
            for j, t in enumerate(teacher_crops):
                if skip_same_crop and i == j:
                    continue
                total = total + soft_cross_entropy(s, t, self.student_temp).mean()
        return total
