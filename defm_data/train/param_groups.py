"""AdamW parameter groups for the student: layer-wise lr decay, no weight decay on bias/norm/gamma, patch-embed
lr multiplier, and the heads' last layer in groups of its own (it follows the frozen-start lr schedule).

Layer ids (DINOv2): ``pos_embed``, ``patch_embed``, ``mask_token``, ``cls_token``, ``register_tokens`` → 0;
``blocks.i`` → i + 1; everything else (final norm, heads) → L + 1. lr multiplier = decay^(L + 1 − id).
"""
from __future__ import annotations

from typing import Any, Iterable

import torch
from torch import nn

_EMBED_NAMES = ("pos_embed", "patch_embed", "mask_token", "cls_token", "register_tokens")


def layer_id(name: str, num_layers: int) -> int:
    """Layer id of a student parameter ``backbone.<...>`` / ``dino_head.<...>`` (names without a wrapper)."""
    if name.startswith("backbone."):
        rest = name[len("backbone."):]
        if rest.split(".")[0] in _EMBED_NAMES:
            return 0
        if rest.startswith("blocks."):
            return int(rest.split(".")[1]) + 1
    return num_layers + 1


def lr_multiplier(name: str, num_layers: int, layerwise_decay: float, patch_embed_lr_mult: float) -> float:
    mult = layerwise_decay ** (num_layers + 1 - layer_id(name, num_layers))
    if "patch_embed" in name:
        mult *= patch_embed_lr_mult
    return mult


def wd_multiplier(name: str) -> float:
    return 0.0 if name.endswith(".bias") or "norm" in name or "gamma" in name else 1.0


def is_last_layer(name: str) -> bool:
    return "last_layer" in name


def param_groups(named_params: Iterable[tuple[str, nn.Parameter]], *, num_layers: int, layerwise_decay: float,
                 patch_embed_lr_mult: float, decay_1d: bool = True) -> list[dict[str, Any]]:
    """Trainable parameters grouped by (lr multiplier, wd multiplier, last layer), in first-seen order.

    Each group carries ``lr_multiplier``, ``wd_multiplier`` and ``is_last_layer``; :func:`apply_schedules`
    turns them into ``lr`` / ``weight_decay`` every step. ``decay_1d=False`` also exempts every 1-D tensor from
    weight decay (the CNN students' norms are named ``bn*``, their fusion weights ``weights``).
    """
    groups: dict[tuple[float, float, bool], dict[str, Any]] = {}
    for name, p in named_params:
        if not p.requires_grad:
            continue
        wd = 0.0 if not decay_1d and p.ndim <= 1 else wd_multiplier(name)
        key = (lr_multiplier(name, num_layers, layerwise_decay, patch_embed_lr_mult), wd, is_last_layer(name))
        g = groups.setdefault(key, {"params": [], "lr_multiplier": key[0], "wd_multiplier": key[1],
                                    "is_last_layer": key[2]})
        g["params"].append(p)
    return list(groups.values())


def apply_schedules(optimizer: torch.optim.Optimizer, lr: float, wd: float, last_layer_lr: float) -> None:
    for g in optimizer.param_groups:
        g["lr"] = (last_layer_lr if g["is_last_layer"] else lr) * g["lr_multiplier"]
        g["weight_decay"] = wd * g["wd_multiplier"]
