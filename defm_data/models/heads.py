"""DINO / iBOT projection heads: MLP → bottleneck → L2-normalise → weight-normed prototypes.

``mlp``: Linear-GELU-(Linear-GELU)*(nlayers-2)-Linear to ``bottleneck_dim``, trunc-normal(0.02) weights, zero bias.
``last_layer``: a bias-free Linear(bottleneck → prototypes) under ``torch.nn.utils.parametrizations.weight_norm``
with the magnitude ``g`` fixed to 1, so each logit is a cosine similarity between the embedding and a prototype.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.parametrizations import weight_norm


def _mlp(in_dim: int, nlayers: int, hidden_dim: int, bottleneck_dim: int, bias: bool) -> nn.Sequential:
    if nlayers < 1:
        raise ValueError(f"a DINO head needs at least one layer, got nlayers={nlayers}")
    if nlayers == 1:
        return nn.Sequential(nn.Linear(in_dim, bottleneck_dim, bias=bias))
    layers: list[nn.Module] = [nn.Linear(in_dim, hidden_dim, bias=bias), nn.GELU()]
    for _ in range(nlayers - 2):
        layers += [nn.Linear(hidden_dim, hidden_dim, bias=bias), nn.GELU()]
    layers.append(nn.Linear(hidden_dim, bottleneck_dim, bias=bias))
    return nn.Sequential(*layers)


class DINOHead(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, *, nlayers: int = 3, hidden_dim: int = 2048,
                 bottleneck_dim: int = 256, mlp_bias: bool = True):
        super().__init__()
        self.out_dim = out_dim
        self.mlp = _mlp(in_dim, nlayers, hidden_dim, bottleneck_dim, mlp_bias)
        for m in self.mlp.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        # the prototypes keep PyTorch's default Linear init (as in DINOv2); only their directions matter
        self.last_layer = weight_norm(nn.Linear(bottleneck_dim, out_dim, bias=False), dim=0)
        g = self.last_layer.parametrizations.weight.original0
        with torch.no_grad():
            g.fill_(1.0)
        g.requires_grad_(False)  # fixed magnitude: logits are cosines

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.mlp(x)
        eps = 1e-6 if x.dtype == torch.float16 else 1e-12  # 1e-12 underflows in fp16
        x = F.normalize(x, dim=-1, p=2, eps=eps)
        return self.last_layer(x)
