"""Sinkhorn-Knopp teacher centering (SwAV / DINOv2): turn teacher logits into balanced soft assignments.

With ``Q = exp(logits / T)ᵀ`` (K prototypes × B samples) normalised to sum 1, each iteration rescales the rows so
every prototype holds mass 1/K, then the columns so every sample holds mass 1/B; the result is multiplied by B,
so each returned row (one sample) is a probability distribution over the prototypes. Under torch.distributed the
sums are all-reduced and B is the *global* sample count, so all ranks compute one joint assignment.
"""
from __future__ import annotations

import torch
import torch.distributed as dist


def dist_world_size() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def all_reduce_(t: torch.Tensor, op: str = "sum") -> torch.Tensor:
    """In-place all-reduce when a process group exists; a no-op in a single process."""
    if dist_world_size() > 1:
        dist.all_reduce(t, op=dist.ReduceOp.SUM if op == "sum" else dist.ReduceOp.MAX)
    return t


@torch.no_grad()
def sinkhorn_knopp(logits: torch.Tensor, temp: float, n_iterations: int = 3,
                   n_samples: int | torch.Tensor | None = None) -> torch.Tensor:
    """(B, K) teacher logits → (B, K) assignments (fp32).

    ``n_samples`` is the global number of rows (default: B × world size). iBOT passes the all-reduced number of
    masked patches, which differs between ranks. The logits are shifted by their global maximum first: the
    shift cancels in the first normalisation (exactly, in real arithmetic) and keeps exp() finite at T = 0.04.
    """
    t = logits.float()
    if t.ndim != 2:
        raise ValueError(f"sinkhorn_knopp expects (B, K) logits, got shape {tuple(t.shape)}")
    peak = t.max().reshape(1) if t.numel() else torch.full((1,), float("-inf"), device=t.device)
    all_reduce_(peak, op="max")
    q = torch.exp((t - peak) / temp).t()  # K × B
    k = q.shape[0]
    if n_samples is None:
        b = float(q.shape[1] * dist_world_size())
    else:
        b = float(n_samples.item() if isinstance(n_samples, torch.Tensor) else n_samples)
    if b <= 0:
        return q.t()  # nothing anywhere (e.g. no masked patch on any rank)
    total = all_reduce_(q.sum().reshape(1))
    q = q / total
    for _ in range(n_iterations):
        rows = all_reduce_(q.sum(dim=1, keepdim=True))
        q = q / rows / k
        q = q / q.sum(dim=0, keepdim=True) / b  # columns are local: each sample lives on one rank
    return (q * b).t()
