"""Model and optimiser state that works for plain, DDP and FSDP2 modules alike (full state dicts keyed by parameter
name, gathered to CPU), and the weights-only check every checkpointed loader state must pass."""
from __future__ import annotations

import io
from typing import Any, Mapping

import torch


def _sd_options(cpu_offload: bool = True, strict: bool = True):
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    return StateDictOptions(full_state_dict=True, cpu_offload=cpu_offload, strict=strict)


def model_state(model: torch.nn.Module, *, cpu_offload: bool = True) -> dict[str, torch.Tensor]:
    """The full state dict (collective under FSDP: every rank calls it)."""
    from torch.distributed.checkpoint.state_dict import get_model_state_dict

    return get_model_state_dict(model, options=_sd_options(cpu_offload))


def load_model_state(model: torch.nn.Module, sd: Mapping[str, torch.Tensor]) -> None:
    from torch.distributed.checkpoint.state_dict import set_model_state_dict

    set_model_state_dict(model, dict(sd), options=_sd_options(False))


def optimizer_state(model: torch.nn.Module, opt: torch.optim.Optimizer) -> dict[str, Any]:
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    return get_optimizer_state_dict(model, opt, options=_sd_options(True))


def load_optimizer_state(model: torch.nn.Module, opt: torch.optim.Optimizer, sd: Mapping[str, Any]) -> None:
    from torch.distributed.checkpoint.state_dict import set_optimizer_state_dict

    # not strict: parameters that never had a gradient yet (the last layer while frozen) have no AdamW state,
    # in the checkpoint or in an uninterrupted run; the model load above is strict about names and shapes
    set_optimizer_state_dict(model, opt, dict(sd), options=_sd_options(False, strict=False))


def check_weights_only(obj: Any) -> None:
    """Fail before writing a checkpoint that ``torch.load(weights_only=True)`` could not read back."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    buf.seek(0)
    try:
        torch.load(buf, weights_only=True)
    except Exception as e:
        raise TypeError("the loader's state_dict() must hold only tensors, numbers, strings, lists and dicts "
                        f"(it goes into a weights_only checkpoint): {type(e).__name__}: {e}") from e
