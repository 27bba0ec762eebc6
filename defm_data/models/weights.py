"""Checkpoint files and their key layouts, in one place: reading weights safely, and every remap from a saved
layout (the release's, DINOv2's, a training wrapper's) to our module names.

Reading never unpickles code: ``.safetensors`` through safetensors, ``.pth``/``.pt`` with
``torch.load(weights_only=True)``. :func:`safetensors_shapes` reads only a safetensors file's JSON header (every
tensor's dtype and shape), bounded by the file's size, so an export's config can be checked against its weights
before anything is allocated.

Remaps:

* :func:`unwrap_state_dict` — the flat ``{key: tensor}`` inside ``{"model" | "teacher" | "state_dict": ...}``;
* :data:`KEY_RENAMES` / :func:`rename_keys` — training wrappers (DDP ``module.``, ``torch.compile`` ``_orig_mod.``);
* :func:`split_heads` — a full SSL state into the backbone and its DINO / iBOT heads (DINOv2's old weight-norm
  names ``weight_g`` / ``weight_v`` renamed to the parametrization's);
* :func:`remap_release_state_dict` — a released / DINOv2 ViT to :class:`~defm_data.models.vit.DinoVisionTransformer`
  keys (``backbone.`` / ``teacher.`` prefixes, chunked ``blocks.<chunk>.<i>.*``).
"""
from __future__ import annotations

import os
import re
import struct
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch
from torch import Tensor

from ..errors import DefmError
from ..format.bounded import parse_json

#: (regex on a checkpoint key, replacement), applied in order before matching a CNN student's keys
KEY_RENAMES: tuple[tuple[str, str], ...] = (
    (r"^module\.", ""),      # saved from a DistributedDataParallel wrapper
    (r"^_orig_mod\.", ""),   # saved from a torch.compile'd module
)
_WRAPPERS = ("model", "teacher", "state_dict")
_HEADS = ("dino_head", "ibot_head")
_WN_RENAMES = (("last_layer.weight_g", "last_layer.parametrizations.weight.original0"),
               ("last_layer.weight_v", "last_layer.parametrizations.weight.original1"))
_CHUNKED = re.compile(r"^blocks\.(\d+)\.(\d+)\.(.+)$")
#: a safetensors header larger than this is refused (the format itself caps it at 100 MB)
MAX_HEADER_BYTES = 100 * 1024 * 1024


class WeightsError(DefmError, ValueError):
    """A weights file that cannot be read or is not a state dict; the message names the file."""


# ---------------------------------------------------------------------------------------------------------
# reading

def read_weights(path: str | os.PathLike) -> dict[str, Any]:
    """A ``.safetensors`` file, or a ``.pth``/``.pt`` read with ``torch.load(weights_only=True)``; the loaded mapping
    as it is (wrappers included)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no checkpoint file")
    if p.suffix == ".safetensors":
        from safetensors.torch import load_file

        safetensors_shapes(p)  # a malformed header is refused with the file's name
        return dict(load_file(str(p)))
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # the unpickler's message does not name the file
        raise WeightsError(f"{p}: cannot read as a weights-only checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(obj, Mapping):
        raise WeightsError(f"{p}: holds a {type(obj).__name__}, not a state dict")
    return dict(obj)


def safetensors_shapes(path: str | os.PathLike) -> dict[str, tuple[str, tuple[int, ...]]]:
    """``{name: (dtype, shape)}`` from a safetensors file's header alone (8-byte length + JSON), checked against
    the file size; nothing but the header is read."""
    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise WeightsError(f"{p}: not a safetensors file ({size} bytes, no header length)")
        (n,) = struct.unpack("<Q", head)
        if n > min(MAX_HEADER_BYTES, size - 8):
            raise WeightsError(f"{p}: safetensors header claims {n} bytes in a {size}-byte file")
        raw = f.read(n)
    header = parse_json(raw, f"{p}: the safetensors header", max_bytes=MAX_HEADER_BYTES, what="safetensors header",
                        error=WeightsError)
    if not isinstance(header, dict):
        raise WeightsError(f"{p}: the safetensors header is not a JSON object")
    out: dict[str, tuple[str, tuple[int, ...]]] = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        shape = info.get("shape") if isinstance(info, dict) else None
        if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
            raise WeightsError(f"{p}: tensor {name!r} has no valid shape in the header")
        out[name] = (str(info.get("dtype")), tuple(shape))
    return out


# ---------------------------------------------------------------------------------------------------------
# remaps

def unwrap_state_dict(obj: Any, source: str = "checkpoint") -> dict[str, Tensor]:
    """The flat {key: tensor} dict inside a loaded checkpoint (``{"model": sd}`` or ``sd`` itself)."""
    if isinstance(obj, Mapping) and "model" in obj and isinstance(obj["model"], Mapping):
        obj = obj["model"]
    if not isinstance(obj, Mapping):
        raise WeightsError(f"{source}: holds a {type(obj).__name__}, not a state dict")
    bad = [str(k) for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, Tensor)]
    if bad:
        raise WeightsError(f"{source}: has non-tensor entries: {bad[:10]}")
    return dict(obj)


def rename_keys(sd: Mapping[str, Tensor], renames: Sequence[tuple[str, str]] = KEY_RENAMES) -> dict[str, Tensor]:
    """Apply every (regex, replacement) of ``renames`` in order to each key; two keys may not collide."""
    out: dict[str, Tensor] = {}
    for key, value in sd.items():
        new = key
        for pattern, repl in renames:
            new = re.sub(pattern, repl, new)
        if new in out:
            raise WeightsError(f"checkpoint keys collide after renaming: {key!r} -> {new!r}")
        out[new] = value
    return out


def _unwrap(sd: Mapping[str, Any]) -> Mapping[str, Any]:
    for wrapper in _WRAPPERS:
        if wrapper in sd and isinstance(sd[wrapper], Mapping):
            sd = sd[wrapper]
    return sd


def split_heads(sd: Mapping[str, Any]) -> tuple[dict[str, Tensor], dict[str, dict[str, Tensor]]]:
    """(backbone state dict, {"dino_head": sd, "ibot_head": sd}) from a release / DINOv2 / our trainer's state.

    Unwraps ``{"model"|"teacher"|"state_dict": ...}``, strips ``module.``; a full SSL checkpoint holding both
    ``student.*`` and ``teacher.*`` keys gives its teacher. Head keys are split off with the old weight-norm names
    renamed; everything else is left to :func:`remap_release_state_dict`.
    """
    out = dict(_unwrap(sd))
    if any(k.startswith("teacher.") for k in out):
        out = {k[len("teacher."):]: v for k, v in out.items() if k.startswith("teacher.")}
    if out and all(k.startswith("module.") for k in out):
        out = {k[len("module."):]: v for k, v in out.items()}
    heads: dict[str, dict[str, Tensor]] = {}
    backbone: dict[str, Tensor] = {}
    for k, v in out.items():
        head = k.split(".", 1)[0]
        if head in _HEADS:
            rest = k[len(head) + 1:]
            for old, new in _WN_RENAMES:
                if rest == old:
                    rest = new
            heads.setdefault(head, {})[rest] = v
        else:
            backbone[k] = v
    return backbone, heads


def remap_release_state_dict(sd: Mapping[str, Any]) -> dict[str, Tensor]:
    """A release / DINOv2 ViT checkpoint → :class:`~defm_data.models.vit.DinoVisionTransformer` keys.

    Unwraps ``{"model": ...}`` / ``{"teacher": ...}``, strips ``module.`` / ``teacher.`` / ``backbone.`` prefixes
    (keeping only the backbone when heads are present) and turns chunked ``blocks.<chunk>.<i>.*`` (DINOv2's
    ``block_chunks``; ``i`` is already the global block index) into ``blocks.<i>.*``.
    """
    out: dict[str, Tensor] = dict(_unwrap(sd))
    for prefix in ("module.", "teacher.", "backbone."):
        if out and any(k.startswith(prefix) for k in out):
            if prefix == "backbone.":  # a full student/teacher: keep the backbone, drop dino_head / ibot_head
                out = {k[len(prefix):]: v for k, v in out.items() if k.startswith(prefix)}
            elif all(k.startswith(prefix) for k in out):
                out = {k[len(prefix):]: v for k, v in out.items()}
    remapped: dict[str, Tensor] = {}
    for k, v in out.items():
        m = _CHUNKED.match(k)
        nk = f"blocks.{m.group(2)}.{m.group(3)}" if m else k
        if nk in remapped:
            raise WeightsError(f"checkpoint key {k!r} collides with another key after remapping to {nk!r}")
        remapped[nk] = v
    return remapped


def shape_report(expected: Mapping[str, Sequence[int]], got: Mapping[str, Sequence[int]]) -> dict[str, list[str]]:
    """Missing / unexpected / shape-mismatched keys of ``got`` against ``expected`` (both {key: shape})."""
    return {"missing": sorted(set(expected) - set(got)), "unexpected": sorted(set(got) - set(expected)),
            "shape_mismatch": sorted(f"{k}: checkpoint {tuple(got[k])} vs model {tuple(expected[k])}"
                                     for k in set(expected) & set(got) if tuple(got[k]) != tuple(expected[k]))}


def format_report(source: str, report: Mapping[str, list[str]], limit: int = 20) -> str:
    lines = [f"{source}: state dict does not match the model"]
    for name, items in report.items():
        if items:
            shown = items[:limit] + ([f"... and {len(items) - limit} more"] if len(items) > limit else [])
            lines.append(f"  {name} ({len(items)}): " + ", ".join(shown))
    return "\n".join(lines)
