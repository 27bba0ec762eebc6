"""The end of an optimiser step, shared by both loops (DINOv2's order): drop the last layers' gradients while they
are frozen, unscale (fp16), clip each part on its own, step the optimiser (through the grad scaler for fp16)."""
from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import nn


def drop_last_layer_gradients(module: nn.Module) -> None:
    """While the heads' last layer is frozen its gradients are dropped (AdamW then skips it entirely)."""
    for name, p in module.named_parameters():
        if "last_layer" in name:
            p.grad = None


def clip_parts(parts: Mapping[str, nn.Module], max_norm: float) -> dict[str, torch.Tensor]:
    """Clip each part's gradients separately; returns the pre-clip norms as ``grad_norm_<part>``."""
    norms = {}
    for name, part in parts.items():
        params = [p for p in part.parameters() if p.grad is not None]
        if params:
            n = torch.nn.utils.clip_grad_norm_(params, max_norm)
            norms[f"grad_norm_{name}"] = n.full_tensor() if hasattr(n, "full_tensor") else n  # FSDP: a DTensor
    return norms


def finish_step(opt: torch.optim.Optimizer, scaler: Any, *, frozen: nn.Module | None, parts: Mapping[str, nn.Module],
                clip: float) -> dict[str, torch.Tensor]:
    """After ``backward``: the rest of the step (see the module docstring). ``frozen``: the module whose last
    layers are frozen this step, or None. Returns the gradient norms (empty when ``clip`` is 0)."""
    if frozen is not None:
        drop_last_layer_gradients(frozen)
    if scaler is not None:
        scaler.unscale_(opt)
    norms = clip_parts(parts, clip) if clip > 0 else {}
    if scaler is not None:
        scaler.step(opt)
        scaler.update()
    else:
        opt.step()
    return norms
