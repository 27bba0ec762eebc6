"""The process side of a training run: ranks and devices, the strategy, mixed precision, cross-rank means.

Runs single-process or under torchrun (``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK``; gloo on CPU, nccl on CUDA), or
inside an already-initialised process group (which is then left alone).
"""
from __future__ import annotations

import contextlib
import os
import warnings
from dataclasses import dataclass
from typing import Any, Iterator, Mapping

import torch
import torch.distributed as dist

PRECISIONS = ("fp32", "bf16", "fp16")


@dataclass
class DistContext:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    owns_group: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world_size > 1:
            if self.device.type == "cuda":
                dist.barrier(device_ids=[self.device.index])
            else:
                dist.barrier()


def setup_distributed(cfg: Mapping[str, Any]) -> DistContext:
    want = cfg["compute"]["device"]
    use_cuda = torch.cuda.is_available() if want == "auto" else want == "cuda"
    if want == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("compute.device=cuda but CUDA is not available")
    local = int(os.environ.get("LOCAL_RANK", "0"))
    owns = False
    if dist.is_available() and dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
    else:
        rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
        if world > 1:
            if use_cuda:
                torch.cuda.set_device(local)
            dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://")
            owns = True
    if use_cuda:
        n = torch.cuda.device_count()
        dev = torch.device("cuda", local % n)
        torch.cuda.set_device(dev)
    else:
        dev = torch.device("cpu")
    return DistContext(rank, world, local, dev, owns)


@contextlib.contextmanager
def distributed(cfg: Mapping[str, Any]) -> Iterator[DistContext]:
    """:func:`setup_distributed`, and the process group torn down afterwards when this call created it."""
    ctx = setup_distributed(cfg)
    try:
        yield ctx
    finally:
        if ctx.owns_group:
            dist.destroy_process_group()


def resolve_strategy(strategy: str, world: int) -> str:
    if strategy == "auto":
        return "ddp" if world > 1 else "none"
    if strategy in ("ddp", "fsdp") and world == 1:
        return "none"  # nothing to distribute
    return strategy


def resolve_precision(precision: str, device: torch.device) -> str:
    """The precision a run uses: fp16 autocast and its grad scaler need CUDA, so fp16 on CPU runs fp32 (with a
    warning); bf16 and fp32 run anywhere."""
    if precision not in PRECISIONS:
        raise ValueError(f"compute.precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "fp16" and device.type == "cpu":
        warnings.warn("compute.precision=fp16 on CPU: running in fp32")
        return "fp32"
    return precision


def autocast_context(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    if precision == "fp32":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


def make_scaler(precision: str, device: torch.device, strategy: str) -> Any:
    """A grad scaler for fp16 (FSDP's sharded one under FSDP: every rank skips a step together), else None."""
    if precision != "fp16":
        return None
    if strategy == "fsdp":
        from torch.distributed.fsdp.sharded_grad_scaler import ShardedGradScaler

        return ShardedGradScaler(device=device.type)
    return torch.amp.GradScaler(device.type)


def reduce_mean(values: Mapping[str, torch.Tensor], ctx: DistContext) -> dict[str, float]:
    """Each scalar averaged over the ranks (one all-reduce for all of them), as Python floats."""
    keys = sorted(values)
    t = torch.stack([values[k].detach().float().reshape(()) for k in keys]).to(ctx.device)
    if ctx.world_size > 1:
        dist.all_reduce(t)
        t /= ctx.world_size
    return {k: float(v) for k, v in zip(keys, t.cpu().tolist())}
