"""What a model holds: its parameter count and a digest of its weights."""
from __future__ import annotations

import hashlib
from typing import Mapping

import torch
from torch import nn


def count_parameters(model: nn.Module) -> int:
    """Number of parameters the model holds; a tensor shared by two modules (tied weights) counts once."""
    return sum(p.numel() for p in {id(p): p for p in model.parameters()}.values())


def state_digest(state: nn.Module | Mapping[str, torch.Tensor], extra: str = "") -> str:
    """sha256 hex digest of ``extra`` and every tensor of a state dict (name, dtype, shape, bytes; names sorted).

    Equal digests mean the same weights bit for bit, dtype included; non-tensor entries are ignored. A module is
    digested through its ``state_dict()``.
    """
    sd = state.state_dict() if isinstance(state, nn.Module) else state
    h = hashlib.sha256(extra.encode())
    for name in sorted(sd):
        t = sd[name]
        if not isinstance(t, torch.Tensor):
            continue
        t = t.detach().to("cpu").contiguous()
        h.update(f"|{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()
