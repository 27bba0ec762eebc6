"""The iBOT masked-patch loss: the student predicts, at masked positions, the teacher's view of the visible patch.

``L = -(1/n_images) Σ_{masked patches m} w_m Σ_k t_mk log softmax(s_m/τ)_k`` with ``w_m = 1 / (masked patches in
m's image)``: each masked image contributes the mean CE over its masked patches, and ``n_images`` counts every
global crop of the batch (masked or not), as in DINOv2.
"""
from __future__ import annotations

import torch
from torch import nn

from .dino import soft_cross_entropy


class iBOTPatchLoss(nn.Module):
    def __init__(self, student_temp: float = 0.1):
        super().__init__()
        self.student_temp = student_temp

    def forward(self, student_logits: torch.Tensor, teacher_probs: torch.Tensor, masks_weight: torch.Tensor,
                n_images: int) -> torch.Tensor:
        """student_logits / teacher_probs: (M, K) at the M masked patches; masks_weight: (M,)."""
        if student_logits.shape[0] != masks_weight.shape[0] or teacher_probs.shape != student_logits.shape:
            raise ValueError(f"iBOT loss: {tuple(student_logits.shape)} student, {tuple(teacher_probs.shape)} "
                             f"teacher and {tuple(masks_weight.shape)} weights do not match")
        ce = soft_cross_entropy(student_logits, teacher_probs, self.student_temp)
        return (ce * masks_weight.float()).sum() / max(int(n_images), 1)
