"""The model registry (timm / torchvision style): a name maps to a constructor.

    create_model("vit_small14")                       # a ViT arch, random init
    create_model("resnet18", width_mult=0.25)         # a distillation student
    create_model("defm_vit_l14")                      # a released DeFM architecture (its weights load strictly)
    list_models(student=True)                         # the names ``defm-data distill --students`` accepts

Every family registers its own names where it is defined (:mod:`.vit`: the ViT archs; :mod:`.students`: the CNN
and ViT students; :mod:`.release`: the released DeFM models); importing :mod:`defm_data.models` imports them all.
This module imports none of them, so nothing in the package depends on it in a circle.
"""
from __future__ import annotations

import fnmatch
from dataclasses import dataclass
from typing import Any, Callable

from torch import nn

from ..errors import DefmError

KINDS = ("vit", "cnn")


class UnknownModelError(DefmError, KeyError):
    """A name no family registered; the message lists the known ones."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class ModelEntry:
    """One registered name: its constructor (random init, never downloads) and what it is."""

    name: str
    constructor: Callable[..., nn.Module]
    kind: str  # "vit" | "cnn"
    student: bool = False  # a distillation student (``students:`` in a distillation config)
    release: bool = False  # a released DeFM architecture: full size, the release's input order by default


_MODELS: dict[str, ModelEntry] = {}


def register_model(name: str, constructor: Callable[..., nn.Module], *, kind: str, student: bool = False,
                   release: bool = False) -> ModelEntry:
    if kind not in KINDS:
        raise ValueError(f"model {name!r}: kind must be one of {KINDS}, got {kind!r}")
    if name in _MODELS:
        raise ValueError(f"model {name!r} is already registered")
    entry = ModelEntry(name, constructor, kind, student, release)
    _MODELS[name] = entry
    return entry


def list_models(pattern: str = "*", *, kind: str | None = None, student: bool | None = None,
                release: bool | None = None) -> list[str]:
    """Sorted registered names matching a shell ``pattern`` and the given properties."""
    return sorted(e.name for e in _MODELS.values() if fnmatch.fnmatchcase(e.name, pattern)
                  and (kind is None or e.kind == kind) and (student is None or e.student == student)
                  and (release is None or e.release == release))


def get_model(name: str) -> ModelEntry:
    try:
        return _MODELS[name]
    except KeyError:
        raise UnknownModelError(f"unknown model {name!r}; known: {', '.join(list_models())}") from None


def is_model(name: str) -> bool:
    return name in _MODELS


def create_model(name: str, **kwargs: Any) -> nn.Module:
    """Build the registered model ``name`` with random init; ``kwargs`` go to its constructor."""
    return get_model(name).constructor(**kwargs)
