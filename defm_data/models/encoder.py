"""The one encoder type: a ViT or CNN network with what is needed to feed it and read its features.

:class:`Encoder` wraps an ``nn.Module`` and knows its ``kind`` (``vit`` / ``cnn``), its input ``preset`` (the
transform the weights expect: ``defm`` for the released weights), its native ``input_size``, its ``input_order``
(``release`` for released checkpoints, ``metres`` for models trained here; see :mod:`defm_data.data.transforms`)
and its input multiple (the ViT's patch size, 32 for a CNN student).

* ``encoder(x)``: the global feature (B, D): the ViT's normalised cls token, the CNN's LayerNorm'd pooled C5;
* ``encoder.features(x)``: ``(global (B, D), dense (B, h, w, C))`` from one forward pass; dense is the ViT's
  normalised patch tokens on their grid, the CNN's F/16 BiFPN map ``p4``, channels last;
* ``encoder.prepare(depths)``: metric depth frames → the input batch, in the encoder's order.

``kind="auto"`` recognises a ViT by ``forward_features`` + ``patch_size`` (it must return ``x_norm_clstoken`` and
``x_norm_patchtokens``); anything else is treated as a CNN whose ``forward`` returns
``{"global": (B, D), "dense": {"p4": (B, C, h, w)}}``. :func:`as_encoder` turns a module, an encoder, or an object
holding one (``.module`` / ``.model`` / ``.backbone``, with an optional ``.preset``) into an :class:`Encoder`.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ..data.transforms import INPUT_ORDERS, PRESETS, Log1p3Transform, prepare_input
from .bifpn import INPUT_MULTIPLE as CNN_INPUT_MULTIPLE
from ..format.bounded import short_repr
from .exports import EncoderLoadError
from .measure import state_digest
from .students import CNNStudent
from .vit import DinoVisionTransformer

DEFAULT_PRESET = "defm"
CNN_DEFAULT_INPUT = 256  # the CNN students' distillation crop (16x16 F/16 map)
KINDS = ("vit", "cnn", "auto")


def model_kind(model: nn.Module) -> str:
    """``vit`` or ``cnn`` for our two encoder networks; TypeError for anything else."""
    if isinstance(model, CNNStudent):
        return "cnn"
    if isinstance(model, DinoVisionTransformer):
        return "vit"
    raise TypeError(f"not an encoder (CNNStudent or DinoVisionTransformer): {type(model).__name__}")


def detect_kind(model: nn.Module) -> str:
    if callable(getattr(model, "forward_features", None)) and hasattr(model, "patch_size"):
        return "vit"
    return "cnn"


def make_transform(preset: Any) -> Any:
    """A log1p3 preset name or config dict → its :class:`Log1p3Transform`; a transform object passes through."""
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; expected one of {PRESETS}")
        return Log1p3Transform(preset)
    if isinstance(preset, dict):
        return Log1p3Transform.from_dict(preset)
    if callable(preset):
        return preset
    raise TypeError(f"preset must be a name, a config dict or a callable, got {type(preset).__name__}")


#: the largest input side an encoder accepts (from an export's JSON or an option): a 4096² batch of one is already
#: 200 MB of input and, for a ViT/14, 85 000 tokens
MAX_INPUT_SIZE = 4096


def check_input_size(value: Any, multiple: int, where: str) -> int:
    """``value`` as an input side: an integer in ``[multiple, MAX_INPUT_SIZE]`` divisible by ``multiple``, checked
    before anything is sized from it."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
        raise EncoderLoadError(f"{where}: input size {short_repr(value)} is not an integer")
    size = int(value)
    if not multiple <= size <= MAX_INPUT_SIZE:
        raise EncoderLoadError(f"{where}: input size {size} is outside [{multiple}, {MAX_INPUT_SIZE}]")
    if size % multiple:
        raise EncoderLoadError(f"{where}: input size {size} is not a multiple of {multiple}")
    return size


class Encoder(nn.Module):
    """See the module docstring."""

    def __init__(self, model: nn.Module, *, kind: str = "auto", name: str | None = None, preset: Any = None,
                 input_size: int | None = None, input_order: str = "metres", source: str = "",
                 info: dict[str, Any] | None = None, dense_key: str = "p4"):
        super().__init__()
        if not isinstance(model, nn.Module):
            raise TypeError(f"an Encoder needs an nn.Module, got {type(model).__name__}")
        if kind not in KINDS:
            raise ValueError(f"unknown encoder kind {kind!r}; expected one of {KINDS}")
        if input_order not in INPUT_ORDERS:
            raise ValueError(f"unknown input order {input_order!r}; expected one of {INPUT_ORDERS}")
        self.model = model
        self.kind = detect_kind(model) if kind == "auto" else kind
        self.name = name or type(model).__name__
        self.preset = preset
        self.input_order = input_order
        self.source = source
        self.info = dict(info or {})
        self.dense_key = dense_key
        if self.kind == "vit":
            self.input_multiple = int(model.patch_size)
            cfg = getattr(model, "cfg", None)
            default_size = int(cfg.img_size) if cfg is not None else 224
        else:
            self.input_multiple = int(getattr(model, "input_multiple", CNN_INPUT_MULTIPLE))
            default_size = CNN_DEFAULT_INPUT
        self.embed_dim = getattr(model, "embed_dim", None)
        self.dense_dim = getattr(model, "dense_dim", self.embed_dim)
        self.input_size = check_input_size(default_size if input_size is None else input_size, self.input_multiple,
                                           source or self.name)

    @property
    def transform(self) -> Any:
        if self.preset is None:
            raise ValueError(f"{self.name}: no input preset (pass preset=)")
        return make_transform(self.preset)

    def forward(self, x: Tensor) -> Tensor:
        """(B, 3, H, W) normalised input → (B, D) global feature."""
        return self.features(x)[0]

    def features(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(global (B, D), dense (B, h, w, C)) from one forward pass."""
        name = type(self.model).__name__
        if self.kind == "vit":
            out = self.model.forward_features(x)
            if not isinstance(out, dict) or "x_norm_clstoken" not in out or "x_norm_patchtokens" not in out:
                raise TypeError(f"{name}.forward_features must return a dict with 'x_norm_clstoken' and "
                                "'x_norm_patchtokens' (kind='vit')")
            tokens = out["x_norm_patchtokens"]
            p = int(self.model.patch_size)
            h, w = x.shape[-2] // p, x.shape[-1] // p
            if tokens.shape[1] != h * w:
                raise ValueError(f"{name}: {tokens.shape[1]} patch tokens for a {h}x{w} grid")
            return out["x_norm_clstoken"], tokens.reshape(tokens.shape[0], h, w, tokens.shape[-1])
        out = self.model(x)
        if not isinstance(out, dict) or "global" not in out or not isinstance(out.get("dense"), dict):
            raise TypeError(f"{name}.forward must return {{'global': (B,D), 'dense': {{'p4': (B,C,h,w), ...}}}} "
                            "(kind='cnn'); pass kind='vit' for a ViT")
        if self.dense_key not in out["dense"]:
            raise KeyError(f"{name}: no dense map {self.dense_key!r}; has {sorted(out['dense'])}")
        return out["global"], out["dense"][self.dense_key].permute(0, 2, 3, 1)

    def pad_multiple(self, order: str | None = None) -> int:
        """Padding of the input (the release pads a CNN's input to 32; nothing else is padded)."""
        return self.input_multiple if self.kind == "cnn" and (order or self.input_order) == "release" else 1

    @torch.no_grad()
    def prepare(self, depths: Any, size: int | None = None, mode: str = "resize", *, order: str | None = None,
                resample: str = "nearest") -> Tensor:
        """Metric depth (a list of (H, W) arrays or a (B, H, W) array, metres, 0 = hole) → the (B, 3, S, S) input
        on the encoder's device, in its input order (see :func:`defm_data.data.transforms.prepare_input`)."""
        use = order or self.input_order
        x = prepare_input(depths, size or self.input_size, self.transform, order=use, resample=resample, mode=mode,
                          pad_multiple=self.pad_multiple(use))
        return x.to(next(self.model.parameters()).device)

    def checksum(self) -> str:
        """sha256 of the kind, class and weights. Recomputed on every call (the weights may have changed since)."""
        cls = type(self.model)
        return state_digest(self.model, extra=f"{self.kind}:{self.dense_key}|{cls.__module__}.{cls.__qualname__}")

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "preset": self.preset, "input_size": self.input_size,
                "input_order": self.input_order, "embed_dim": self.embed_dim, "dense_dim": self.dense_dim,
                "source": self.source}

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.describe().items())


def as_encoder(obj: Any, preset: Any = None, kind: str = "auto") -> Encoder:
    """An :class:`Encoder` for a module, an encoder, or an object holding one (see the module docstring). An
    explicit ``preset`` or ``kind`` wins over the object's own; the object itself is never modified."""
    if isinstance(obj, Encoder):
        if preset is None and kind in ("auto", obj.kind):
            return obj
        return Encoder(obj.model, kind=obj.kind if kind == "auto" else kind, name=obj.name,
                       preset=obj.preset if preset is None else preset, input_size=obj.input_size,
                       input_order=obj.input_order, source=obj.source, info=obj.info, dense_key=obj.dense_key)
    if isinstance(obj, nn.Module):
        return Encoder(obj, kind=kind, preset=preset if preset is not None else getattr(obj, "preset", None))
    for attr in ("module", "model", "backbone"):
        inner = getattr(obj, attr, None)
        if isinstance(inner, nn.Module):
            own = getattr(obj, "preset", None) or getattr(obj, "transform", None)
            obj_kind = getattr(obj, "kind", None)
            k = kind if kind != "auto" or obj_kind not in KINDS else obj_kind
            return Encoder(inner, kind=k, preset=preset if preset is not None else own)
    raise TypeError(f"cannot use a {type(obj).__name__} as an encoder: expected an nn.Module or an object with a "
                    "'module', 'model' or 'backbone' attribute holding one")
